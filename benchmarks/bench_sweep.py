"""Scaling of ``hevmpc sweep``: the example sweep's DP jobs on 1 and on 2 local workers.

The jobs of a sweep are independent, so K workers should run them about K times faster; the goal
(issue 19) is at least 1.8x on 2 workers. The DP jobs are the sweep's heavy ones (a DP solve each,
seconds, where a rule run takes a tenth of a second). This script takes the shipped example
(``src/hevmpc/sweep/examples/battery_motor.toml``), keeps its DP strategy, without the DP
reference (a DP job's own reference is the DP again), and by default the variants of the paper's
operation (``--mode all``: every variant; the full operation's DP is several times slower), runs
them into temporary folders with 1 and with 2 workers, checks that both give the same rows
(timing columns aside) and prints the wall times, the speed-up and the sum of the jobs' own times
(on a machine shared with other work a job takes longer with more workers: the sum tells a
busy machine from overhead of the sweep's).

    .venv/bin/python benchmarks/bench_sweep.py [--mode paper|full|all] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import pandas as pd

from hevmpc.sweep import load_sweep, run_sweep, timing_columns

EXAMPLE = (
    Path(__file__).resolve().parent.parent / "src" / "hevmpc" / "sweep" / "examples" / "battery_motor.toml"
)
GOAL_SPEEDUP = 1.8


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=["paper", "full", "all"], default="paper")
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--config", type=Path, default=EXAMPLE)
    args = parser.parse_args()
    sweep = load_sweep(args.config)
    variants = [
        v for v in sweep.variants if args.mode == "all" or v.vehicle.params.operation.mode == args.mode
    ]
    section = sweep.section.model_copy(update={"strategies": ["dp"], "dp_reference": False})
    jobs = dataclasses.replace(sweep, section=section, variants=variants)
    n_jobs = len(variants) * len(sweep.cycles)
    print(
        f"{args.config.name}: {n_jobs} DP jobs ({len(variants)} variants, mode {args.mode}, "
        f"cycles {', '.join(c.name for c in sweep.cycles)}); {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs"
    )
    seconds: dict[int, float] = {}
    frames: dict[int, pd.DataFrame] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for k in args.workers:
            start = time.perf_counter()
            frames[k] = run_sweep(jobs, Path(tmp) / f"w{k}", workers=k)
            seconds[k] = time.perf_counter() - start
            busy = float(frames[k]["job_s"].sum())
            # busy / wall is how many jobs ran at once: below k, the machine gave fewer cores
            print(
                f"  {k} worker(s): {seconds[k]:7.1f} s  ({n_jobs / seconds[k] * 60:.1f} jobs/min; "
                f"jobs' own times {busy:.1f} s, {busy / seconds[k]:.2f} at once)"
            )
    first = args.workers[0]
    for k in args.workers[1:]:
        a, b = frames[first], frames[k]
        pd.testing.assert_frame_equal(a.drop(columns=timing_columns(a)), b.drop(columns=timing_columns(b)))
        speedup = seconds[first] / seconds[k]
        verdict = "meets" if k != 2 or speedup >= GOAL_SPEEDUP else "misses"
        print(
            f"  speed-up {first} -> {k} workers: {speedup:.2f}x (same rows)"
            + (f"; {verdict} the goal of {GOAL_SPEEDUP}x" if k == 2 else "")
        )


if __name__ == "__main__":
    main()
