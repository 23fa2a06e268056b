"""DP speed and memory: WLTC class 3 (1,800 s) on a 401 x 101 grid (SOC points x split points).

Goal: the whole solve (tables, backward pass with the boundary line, forward pass) in 3 s or
less on 2 cores. Reports the median wall time over repeats, split into table building, backward
and forward passes, and the memory peak: the largest traced allocation during one solve
(tracemalloc, which NumPy reports to) and the process's maximum resident set size.

``--convergence`` prints instead the grid study behind the defaults (docs/dp.md): the DP's fuel,
final SOC, its own estimate J_0(soc0) and the time against SOC and split grid sizes.

    .venv/bin/python benchmarks/bench_dp.py [--cycle wltc3] [--repeats 3] [--soc-points 401]
                                            [--split-points 101] [--convergence]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
import tracemalloc

import numpy as np

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.settings import default_dp_settings, with_overrides
from hevmpc.dp.solver import DpProblem
from hevmpc.vehicle.vehicle import Vehicle

GOAL_S = 3.0
MIB = 1024.0 * 1024.0


def timed_solve(vehicle, cycle, settings):
    t0 = time.perf_counter()
    problem = DpProblem(vehicle, cycle, settings)
    t1 = time.perf_counter()
    soc0 = vehicle.params.battery.soc_reference
    cost_to_go, boundary, boundary_cost, _ = problem.backward(soc0)
    t2 = time.perf_counter()
    problem.forward(soc0, cost_to_go, boundary, boundary_cost)
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2


def speed(vehicle, cycle, settings, repeats: int) -> None:
    timed_solve(vehicle, cycle, settings)  # warm-up: imports, caches
    runs = [timed_solve(vehicle, cycle, settings) for _ in range(repeats)]
    build, backward, forward = (statistics.median(r[i] for r in runs) for i in range(3))
    total = statistics.median(sum(r) for r in runs)
    tracemalloc.start()
    result = DpProblem(vehicle, cycle, settings).solve()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # ru_maxrss is in KiB on Linux
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(
        f"{cycle.name}: {cycle.n_steps} steps, {settings.soc_points} x {settings.split_points} grid, "
        f"median of {repeats}"
    )
    print(f"  tables {build:.3f} s, backward {backward:.3f} s, forward {forward:.3f} s")
    verdict = "meets" if total <= GOAL_S else "misses"
    print(f"  total {total:.3f} s ({verdict} the {GOAL_S:.0f} s goal)")
    print(f"  memory: traced peak {peak / MIB:.1f} MiB during one solve, process max RSS {rss:.0f} MiB")
    print(f"  fuel {result.fuel_kg:.5f} kg, SOC {result.soc0:.3f} -> {result.soc_final:.5f}")


def convergence(vehicle, cycle, base) -> None:
    print(f"{cycle.name}: grid study (final SOC method {base.final_soc_method})")
    columns = ("soc pts", "split pts", "fuel g", "SOC final", "J0 g", "J0-cost g", "s")
    widths = (7, 9, 10, 10, 10, 10, 6)
    print(" ".join(f"{c:>{w}}" for c, w in zip(columns, widths, strict=True)))
    for soc_points, split_points in (
        (101, 101),
        (201, 101),
        (401, 101),
        (801, 101),
        (1601, 101),
        (401, 21),
        (401, 51),
        (401, 201),
        (401, 401),
        (801, 201),
    ):
        s = base.model_copy(update={"soc_points": soc_points, "split_points": split_points})
        t0 = time.perf_counter()
        r = DpProblem(vehicle, cycle, s).solve()
        elapsed = time.perf_counter() - t0
        cost = float(np.sum(r.fuel_g)) + r.terminal_cost_g
        print(
            f"{soc_points:>7} {split_points:>9} {float(np.sum(r.fuel_g)):>10.3f} {r.soc_final:>10.5f} "
            f"{r.cost_to_go_start_g:>10.3f} {r.cost_to_go_start_g - cost:>10.3f} {elapsed:>6.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycle", default="wltc3")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--soc-points", type=int, default=401)
    parser.add_argument("--split-points", type=int, default=101)
    parser.add_argument("--convergence", action="store_true", help="grid study instead of the timing")
    args = parser.parse_args()
    vehicle = Vehicle.default()
    cycle = resolve_cycle(args.cycle)
    settings = with_overrides(
        default_dp_settings(), soc_points=args.soc_points, split_points=args.split_points
    )
    if args.convergence:
        convergence(vehicle, cycle, settings)
    else:
        speed(vehicle, cycle, settings, args.repeats)


if __name__ == "__main__":
    main()
