"""RL baselines on the Gymnasium environment: train SAC, PPO or TD3 (Stable-Baselines3) on the
default route's trained drives, score on its untrained drives with ``hevmpc.envs.evaluate``
against the rule and the DP held to the same final SOC (issue 18, docs/envs.md "Baselines").

    .venv/bin/python benchmarks/rl_baselines.py --algo sac --steps 60000 --seed 0 --operation full \\
        --soc-price-g 392.2 --soc-restoring-g 1000 --gamma 0.9 --violation-penalty-g 5 \\
        --out runs/rl/sac-full-s0-g09

(the setup that beats the rule in full operation, docs/envs.md "Baselines"; the options' defaults
are SB3's settings and the environment's own reward).

Writes ``OUT/results.json`` (settings, wall times, steps, per-drive scores with their summaries),
``OUT/results.csv`` (one row per scored drive) and the model (``OUT/model/model.zip``,
``vecnormalize.pkl``), and prints one table. Torch runs on one thread (the machine is shared).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import sys
from pathlib import Path
from typing import Any

import torch

from hevmpc.envs.baselines import ALGORITHMS, BaselineResult, BaselineSettings, score_baseline, train_baseline


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def print_table(result: BaselineResult) -> None:
    s = result.settings
    print(
        f"{s.algo.upper()} in {s.vehicle} operation, {result.steps:,} steps ({result.episodes} episodes), "
        f"seed {s.seed}: trained in {result.train_wall_s:.0f} s, scored in {result.eval_wall_s:.0f} s"
    )
    head = ["drive", "fuel kg", "SOC_f", "vs DP eq. %", "rule vs DP eq. %", "DP saving captured %",
            "NEC %", "J1711 CS", "violations"]  # fmt: skip
    rows = [
        [
            c.cycle,
            f"{c.fuel_kg:.4f}",
            f"{c.soc_final:.3f}",
            _fmt(c.vs_dp_eq_pct, "+.2f"),
            _fmt(c.rule_vs_dp_eq_pct, "+.2f"),
            _fmt(c.dp_saving_captured_pct, ".1f"),
            _fmt(c.nec_pct, "+.2f"),
            "yes" if c.charge_sustaining else "no",
            str(c.violations),
        ]
        for c in result.scores
    ]

    def mean(values: list[float | None]) -> float | None:
        present = [v for v in values if v is not None]
        return statistics.fmean(present) if present else None

    sc = result.scores
    rows.append(
        [
            "mean",
            f"{statistics.fmean(c.fuel_kg for c in sc):.4f}",
            f"{statistics.fmean(c.soc_final for c in sc):.3f}",
            _fmt(mean([c.vs_dp_eq_pct for c in sc]), "+.2f"),
            _fmt(mean([c.rule_vs_dp_eq_pct for c in sc]), "+.2f"),
            _fmt(mean([c.dp_saving_captured_pct for c in sc]), ".1f"),
            "",
            f"{sum(c.charge_sustaining for c in sc)}/{len(sc)}",
            str(sum(c.violations for c in sc)),
        ]
    )
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    print(" | ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
    print("-+-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))


def _hyperparameters(args: argparse.Namespace) -> dict[str, Any]:
    """The algorithm's settings the command line overrides (the others: its defaults)."""
    params: dict[str, Any] = {}
    if args.gamma is not None:
        params["gamma"] = args.gamma
    if args.net_arch is not None:
        params["policy_kwargs"] = {"net_arch": [int(n) for n in args.net_arch.split(",")]}
    if args.ent_coef is not None:
        params["ent_coef"] = args.ent_coef if args.ent_coef.startswith("auto") else float(args.ent_coef)
    for key in ("learning_starts", "train_freq", "gradient_steps"):
        if getattr(args, key) is not None:
            params[key] = getattr(args, key)
    return params


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGORITHMS, default="sac")
    parser.add_argument("--steps", type=int, default=100_000, help="training budget, environment steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--operation", choices=("paper", "full"), default="full", help="the vehicle")
    parser.add_argument("--train-cycles", default="trained", help="drive set trained on")
    parser.add_argument("--eval-cycles", default="untrained", help="drive set scored on")
    parser.add_argument("--out", type=Path, required=True, help="folder for results.json/.csv and the model")
    parser.add_argument(
        "--soc-price-g", type=float, default=None, help="training reward's SOC price, g per unit SOC"
    )
    parser.add_argument(
        "--soc-restoring-g", type=float, default=0.0, help="training reward's SOC shaping, g per unit SOC^2"
    )
    parser.add_argument(
        "--violation-penalty-g", type=float, default=0.0, help="training penalty per plant override, g"
    )
    parser.add_argument(
        "--reward-scale", type=float, default=1.0, help="factor on the training reward the learner sees"
    )
    parser.add_argument("--gamma", type=float, default=None, help="discount (default: the algorithm's 0.99)")
    parser.add_argument("--net-arch", default=None, help="hidden layers, e.g. 256,256 (default: 64,64)")
    parser.add_argument("--ent-coef", default=None, help="SAC's entropy coefficient: auto, auto_0.1, 0.01")
    parser.add_argument("--learning-starts", type=int, default=None, help="random steps before learning")
    parser.add_argument("--train-freq", type=int, default=None, help="off-policy: steps between updates")
    parser.add_argument("--gradient-steps", type=int, help="off-policy: gradient steps per update")
    parser.add_argument("--verbose", action="store_true", help="SB3's training log on stdout")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    settings = BaselineSettings(
        algo=args.algo,
        steps=args.steps,
        seed=args.seed,
        vehicle=args.operation,
        train_cycles=args.train_cycles,
        soc_price_g=args.soc_price_g,
        soc_restoring_g=args.soc_restoring_g,
        violation_penalty_g=args.violation_penalty_g,
        reward_scale=args.reward_scale,
        hyperparameters=_hyperparameters(args),
    )
    trained = train_baseline(settings, verbose=1 if args.verbose else 0)
    result = score_baseline(trained, args.eval_cycles)

    args.out.mkdir(parents=True, exist_ok=True)
    trained.save(args.out / "model")
    machine = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg(),
        "processor": platform.processor() or platform.machine(),
    }
    from importlib.metadata import version

    machine["stable_baselines3"] = version("stable-baselines3")
    payload = {**result.to_dict(), "eval_cycles": args.eval_cycles, "machine": machine}
    (args.out / "results.json").write_text(json.dumps(payload, indent=2, default=str) + "\n")
    rows = result.rows()
    with (args.out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*rows[0], "train_wall_s", "steps"])
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "train_wall_s": f"{result.train_wall_s:.1f}", "steps": result.steps})
    print_table(result)
    print(f"load average at the end: {machine['load_average']}; written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
