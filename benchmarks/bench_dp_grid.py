"""The DP reference's grid error: fuel of the equal-final-SOC DP against SOC and split grid sizes.

The fair comparison (SPEC "Fair comparison", ``hevmpc.dp.reference``) holds the DP's final SOC
at each run's own final SOC. The DP on a finite grid is a feasible policy, not the exact optimum:
a finer grid finds less fuel. How much less, at the study's grid (401 SOC x 101 split points), is
the tolerance below which a strategy may legitimately beat the reference. This script solves the
hard-final-SOC DP on several cycles and final targets at 401, 801 and 1601 SOC points (and 101 and
201 split points) and prints the fuel of each relative to the finest grid.

    .venv/bin/python benchmarks/bench_dp_grid.py [--cycles udds wltc3 route-trained-01]
                                                 [--targets 0.6 0.63 0.66]
"""

from __future__ import annotations

import argparse
import time

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.reference import reference_settings
from hevmpc.dp.settings import with_overrides
from hevmpc.dp.solver import DpProblem
from hevmpc.vehicle.vehicle import Vehicle

GRIDS = ((401, 101), (801, 101), (1601, 101), (401, 201), (1601, 201))
SOC0 = 0.6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--cycles", nargs="+", default=["udds", "wltc3", "route-trained-01", "route-untrained-01"]
    )
    parser.add_argument("--targets", nargs="+", type=float, default=[0.6, 0.63, 0.66])
    args = parser.parse_args()
    vehicle = Vehicle.default()
    finest = GRIDS[-1]
    print(f"fuel relative to {finest[0]} x {finest[1]} (%), hard final SOC, from SOC {SOC0}")
    print(f"{'cycle':<20} {'target':>6} " + " ".join(f"{a}x{b:>4}" for a, b in GRIDS) + "   s(401x101)")
    worst = 0.0
    for name in args.cycles:
        cycle = resolve_cycle(name)
        problems = {
            g: DpProblem(
                vehicle, cycle, with_overrides(reference_settings(), soc_points=g[0], split_points=g[1])
            )
            for g in GRIDS
        }
        for target in args.targets:
            fuel = {}
            seconds = 0.0
            for g, problem in problems.items():
                t0 = time.perf_counter()
                fuel[g] = problem.solve(SOC0, soc_target=target).fuel_kg
                if g == GRIDS[0]:
                    seconds = time.perf_counter() - t0
            ref = fuel[finest]
            gaps = {g: 100.0 * (fuel[g] / ref - 1.0) for g in GRIDS}
            worst = max(worst, gaps[GRIDS[0]])
            print(
                f"{name:<20} {target:>6.2f} "
                + " ".join(f"{gaps[g]:>+8.3f}" for g in GRIDS)
                + f"   {seconds:.2f}"
            )
    print(f"largest excess of 401 x 101 over {finest[0]} x {finest[1]}: {worst:+.3f} %")


if __name__ == "__main__":
    main()
