"""Levenberg-Marquardt against Adam: validation error against wall-clock time.

Both optimisers train the same structures from the same seeds on the same split, single
threaded (the trainer's default), with their own early stopping (default_train.toml). Reported
per optimiser and structure: median over seeds of the best validation MSE, the seconds taken,
and the best validation MSE reached within common time budgets; the default optimiser is the
one with the lower validation error at equal time. Datasets (no NMPC needed):

- ``ecms``: the paper's features (SOC, 10 previewed accelerations) along ECMS runs of UDDS, HWFET
  and WLTC 3b from four initial SOCs (12 drives, ~9,000 samples, close to the paper's 7,500),
  labelled by the ECMS's decisions u(k..k+9) along its trajectory;
- ``smooth``: the same features on random drives labelled by a known smooth function.

    .venv/bin/python benchmarks/bench_train.py [--quick] [--seeds 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import numpy as np

from hevmpc.learn.config import default_train_config
from hevmpc.learn.dataset import load_dataset, split_by_drive, write_dataset
from hevmpc.learn.synthetic import ecms_dataset, smooth_dataset
from hevmpc.learn.training import Problem, torch_threads, train_one
from hevmpc.policies.network import minmax_normalisation

HORIZON = 10


def make_dataset(name: str, root: Path):
    if name == "ecms":
        frame, meta = ecms_dataset(["udds", "hwfet", "wltc3"], [0.5, 0.55, 0.6, 0.65], HORIZON)
    else:
        frame, meta = smooth_dataset(12, 700, HORIZON, np.random.default_rng(0))
    write_dataset(root / name, frame, meta)
    return load_dataset(root / name)


def problem_of(dataset, config):
    split = split_by_drive(
        dataset, config.split.validation_fraction, config.split.test_fraction, np.random.default_rng(0)
    )
    x, y = dataset.subset(split.train)
    xc, xg = minmax_normalisation(x)
    yc, yg = minmax_normalisation(y)

    def norm(rows):
        a, b = dataset.subset(rows)
        return (a - xc) * xg, (b - yc) * yg

    baseline = float(np.mean((dataset.targets[split.validation] - y.mean(axis=0)) ** 2))
    return Problem.from_numpy(norm(split.train), norm(split.validation), 1.0 / yg), split, baseline


def best_within(run, budget_s: float) -> float:
    values = [v for v, t in zip(run.curves["validation"], run.elapsed_s, strict=True) if t <= budget_s]
    return min(values) if values else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one seed, 60 epochs, small dataset only")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--datasets", default="ecms,smooth")
    parser.add_argument("--structures", default="5,5,3;10,10,6")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    config = default_train_config()
    epochs = 60 if args.quick else config.training.max_epochs
    seeds = 1 if args.quick else args.seeds
    structures = [tuple(int(n) for n in s.split(",")) for s in args.structures.split(";")]
    budgets = (1.0, 5.0, 20.0, 60.0)
    results = []
    with tempfile.TemporaryDirectory() as tmp, torch_threads(config.training.threads):
        for name in args.datasets.split(","):
            dataset = make_dataset(name, Path(tmp))
            problem, split, baseline = problem_of(dataset, config)
            print(
                f"\n{name}: {dataset.n_samples} samples, {len(dataset.drives)} drives, "
                f"train/val/test rows {split.train.size}/{split.validation.size}/{split.test.size}"
            )
            print(f"  validation MSE of the mean predictor: {baseline:.4g}")
            header = "  optimizer  hidden      val MSE   seconds  epochs  " + "  ".join(
                f"<= {b:g} s" for b in budgets
            )
            print(header)
            for hidden in structures:
                for optimizer in ("lm", "adam"):
                    runs = [
                        train_one(
                            optimizer,
                            [dataset.inputs.shape[1], *hidden, HORIZON],
                            problem,
                            config.training.lm,
                            config.training.adam,
                            epochs,
                            seed,
                        )
                        for seed in range(seeds)
                    ]
                    row = {
                        "dataset": name,
                        "samples": dataset.n_samples,
                        "optimizer": optimizer,
                        "hidden": list(hidden),
                        "validation_mse": statistics.median(r.validation_mse for r in runs),
                        "seconds": statistics.median(r.seconds for r in runs),
                        "epochs": statistics.median(r.epochs for r in runs),
                        "stop": [r.stop_reason for r in runs],
                        "best_within_s": {
                            str(b): statistics.median(best_within(r, b) for r in runs) for b in budgets
                        },
                    }
                    results.append(row)
                    within = "  ".join(f"{row['best_within_s'][str(b)]:8.4g}" for b in budgets)
                    print(
                        f"  {optimizer:<9}  {','.join(map(str, hidden)):<10} {row['validation_mse']:9.4g} "
                        f"{row['seconds']:9.2f} {row['epochs']:7.0f}  {within}"
                    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
