"""How far each strategy's runs end from SAE J1711's +-1 % net energy change, from a study run folder.

    .venv/bin/python tools/j1711_spread.py runs/full_hybrid [--grid]

Prints, per strategy over the route drives (trained and untrained) of the evaluate stage: the
mean, standard deviation and range of ``nec_pct`` and the charge-sustaining count; for each
network, its correlation with the NMPC's NEC drive by drive and the spread of the difference (the
share of the spread the imitation adds to the expert's). With ``--grid`` (full operation), it also
rolls out every policy folder of the train stage on its DAgger drives at each point of the mode
thresholds' calibration grid, as the calibration does, and prints each point's NEC spread beside
its fuel gap: whether some thresholds would keep a margin inside J1711. With ``--mode-soc-gain K``
it rolls the study's policy out on every route drive with the mode network's SOC gain K
(``[training] mode_soc_gain``; its thresholds as calibrated without it) and prints the same figures
per drive set with the gap to the NMPC and the starts (docs/learn.md, session 9).
Read-only: nothing in the run folder changes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.sim.trajectory import J1711_NEC_TOLERANCE_PCT

ROUTE_SETS = ("trained", "untrained")


def nec_by_label(results: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """``nec_pct`` by strategy label and drive, the route drives only."""
    out: dict[str, dict[str, float]] = {}
    for r in results:
        if r["set"] in ROUTE_SETS and r.get("nec_pct") is not None:
            out.setdefault(r["label"], {})[r["cycle"]] = float(r["nec_pct"])
    return out


def spread_line(name: str, nec: np.ndarray) -> str:
    """One strategy's NEC figures."""
    inside = int((np.abs(nec) <= J1711_NEC_TOLERANCE_PCT).sum())
    sd = float(nec.std(ddof=1)) if nec.size > 1 else float("nan")
    return (
        f"{name:<18} runs {nec.size:2d}  NEC mean {nec.mean():+.2f}  sd {sd:.2f}  "
        f"{nec.min():+.2f} .. {nec.max():+.2f}  J1711 {inside}/{nec.size}"
    )


def evaluate_spread(run: Path) -> None:
    """The evaluate stage's NEC figures, per strategy, and each network's against the NMPC's."""
    results = json.loads((run / "stages" / "evaluate" / "results.json").read_text())
    nec = nec_by_label(results)
    print("route drives (evaluate stage):")
    for label in sorted(nec):
        print("  " + spread_line(label, np.array(list(nec[label].values()))))
    nmpc = nec.get("nmpc")
    if not nmpc:
        return
    for label in sorted(k for k in nec if k.startswith("dnn")):
        drives = sorted(set(nec[label]) & set(nmpc))
        a = np.array([nec[label][d] for d in drives])
        b = np.array([nmpc[d] for d in drives])
        print(
            f"  {label:<18} against the NMPC drive by drive: correlation {np.corrcoef(a, b)[0, 1]:.2f}, "
            f"sd of the difference {np.std(a - b, ddof=1):.2f}"
        )


def grid_spread(run: Path, workers: int) -> None:
    """Every train-stage policy at every calibration grid point, its rollouts' NEC and fuel gap."""
    from hevmpc.cycles.route.drives import DriveSet
    from hevmpc.learn.dagger import Rollout, run_rollouts
    from hevmpc.learn.dataset import load_dataset
    from hevmpc.learn.train import dagger_expert
    from hevmpc.policies.neural_full import MODE_THRESHOLDS_KEY, ModeThresholds

    stages = run / "stages"
    expert = dagger_expert(load_dataset(stages / "collect" / "dataset"), None, None)
    drives = {c.name: c for c in DriveSet.from_dir(stages / "drives" / "drives").trained}
    for folder in sorted(p for p in (stages / "train").iterdir() if (p / "policy.json").is_file()):
        meta = json.loads((folder / "policy.json").read_text())
        dagger, calibration = meta.get("dagger"), meta.get(MODE_THRESHOLDS_KEY)
        if not dagger or not calibration:
            print(f"{folder.name}: no DAgger calibration, skipped")
            continue
        print(
            f"{folder.name} (chosen: {calibration['start_at']:g} / {calibration['stop_below']:g} / "
            f"{calibration['braking_idle_share']:g}):"
        )
        for point in calibration["grid"]:
            thresholds = ModeThresholds(point["start_at"], point["stop_below"], point["braking_idle_share"])
            jobs = [
                Rollout(drives[d], s, str(folder), expert, dp_reference=True, mode_thresholds=thresholds)
                for d in dagger["drives"]
                for s in dagger["soc0"]
            ]
            runs = [r for r, _ in run_rollouts(jobs, workers)]  # dp_reference: as the calibration's
            nec = np.array([r["nec_pct"] for r in runs], dtype=float)
            gap = point.get("vs_dp_eq_gap_points", float("nan"))  # the calibration's own figure
            name = f"{thresholds.start_at:g} / {thresholds.stop_below:g} / {thresholds.braking_idle_share:g}"
            print(f"  {spread_line(name, nec)}  max |NEC| {np.abs(nec).max():.2f}  vs NMPC {gap:+.3f} points")


def gain_spread(run: Path, gain: float, workers: int) -> None:
    """The study's policy with the mode network's SOC gain ``gain`` (a copy of its folder; its
    thresholds as calibrated) on every route drive, against the evaluate stage's NMPC there."""
    import shutil
    import tempfile

    from hevmpc.cycles.route.drives import DriveSet
    from hevmpc.learn.dagger import Rollout, run_rollouts
    from hevmpc.learn.dataset import load_dataset
    from hevmpc.learn.train import dagger_expert
    from hevmpc.policies.neural_full import MODE_SOC_GAIN_KEY

    stages = run / "stages"
    results = json.loads((stages / "evaluate" / "results.json").read_text())
    nmpc = {r["cycle"]: r for r in results if r["set"] in ROUTE_SETS and r["label"] == "nmpc"}
    expert = dagger_expert(load_dataset(stages / "collect" / "dataset"), None, None)
    drives = DriveSet.from_dir(stages / "drives" / "drives")
    sets = {
        c.name: name
        for name, cs in (("trained", drives.trained), ("untrained", drives.untrained))
        for c in cs
    }
    cycles = {c.name: c for c in [*drives.trained, *drives.untrained] if c.name in nmpc}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(shutil.copytree(stages / "train" / "policy", Path(tmp) / "policy"))
        meta = json.loads((folder / "policy.json").read_text())
        (folder / "policy.json").write_text(json.dumps({**meta, MODE_SOC_GAIN_KEY: gain}))
        jobs = [
            Rollout(c, nmpc[name]["soc_initial"], str(folder), expert, dp_reference=True)
            for name, c in sorted(cycles.items())
        ]
        runs = [r for r, _ in run_rollouts(jobs, workers)]
    print(f"the study's policy, mode SOC gain {gain:g}:")
    for which in ROUTE_SETS:
        mine = [r for r in runs if sets[r["drive"]] == which]
        if not mine:
            continue
        nec = np.array([r["nec_pct"] for r in mine], dtype=float)
        points = np.mean([r["vs_dp_eq_pct"] - nmpc[r["drive"]]["vs_dp_eq_pct"] for r in mine])
        starts = np.mean([r["engine_starts"] for r in mine]) / np.mean(
            [nmpc[r["drive"]]["engine_starts"] for r in mine]
        )
        print(
            f"  {spread_line(which, nec)}  max |NEC| {np.abs(nec).max():.2f}  vs NMPC {points:+.3f} points  "
            f"starts {100.0 * (starts - 1.0):+.0f} %  fallbacks {sum(r['fallbacks'] for r in mine)}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the --out folder of hevmpc run")
    parser.add_argument(
        "--grid", action="store_true", help="also roll out each policy on its calibration grid"
    )
    parser.add_argument(
        "--mode-soc-gain",
        type=float,
        action="append",
        default=[],
        metavar="K",
        help="also roll the study's policy out on the route drives with this SOC gain (repeatable)",
    )
    parser.add_argument("--workers", type=int, default=2, help="rollout processes (default 2)")
    args = parser.parse_args()
    if not (args.run / "stages" / "evaluate" / "results.json").is_file():
        parser.error(
            f"{args.run}: no evaluate stage (stages/evaluate/results.json): give a study's --out folder"
        )
    evaluate_spread(args.run)
    if args.grid:
        grid_spread(args.run, args.workers)
    for gain in args.mode_soc_gain:
        if not gain >= 0.0:
            parser.error(f"--mode-soc-gain {gain:g}: a number of at least 0")
        gain_spread(args.run, gain, args.workers)


if __name__ == "__main__":
    main()
