"""NMPC per-step decision time of each model and solver at several horizons, and the fuel.

For every prediction model (``polynomial``: the paper's Eq. 2; ``smooth``: B-splines of the
plant's maps), solver (IPOPT, fatrop, SQP) and horizon N, runs the NMPC through ``simulate`` on a
cycle (default WLTC class 3) and reports the per-step decision time the simulator measures
(``compute_us``: solve plus the policy's own work, the seed included): median, p99 and max, plus
the bare solver call's median, the SOC-corrected fuel, SQP steps the rescue solver answered,
fallbacks and constraint violations. Per model the fuel must agree across solvers (they solve the
same NLP to their tolerance); the script says so.

Goals: median below ~1 ms at N = 10 with the default model and solver (and, from the issue
before, below 0.5 ms with max below 5 ms at N = 20 on the polynomial model). The defaults in
``default_nmpc.toml`` are chosen from this table and the fuel against the DP (docs/nmpc.md).
Timings depend on what else runs on the machine: the load average is printed with the table.

    .venv/bin/python benchmarks/bench_nmpc.py [--cycle wltc3] [--models polynomial smooth]
        [--horizons 10 20 30] [--solvers ipopt fatrop sqp] [--repeats 1] [--jit] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

import numpy as np

from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import MODEL_NAMES, SOLVER_NAMES, default_nmpc_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

FUEL_AGREEMENT = 1e-4
"""Relative difference in SOC-corrected fuel up to which solvers count as agreeing."""


def run(
    vehicle: Vehicle, cycle_name: str, model: str, solver: str, horizon: int, repeats: int, jit: bool
) -> dict[str, Any]:
    settings = default_nmpc_settings().model_copy(update={"jit": jit, "model": model})
    cycle = standard_cycle(cycle_name)
    t0 = time.perf_counter()
    policy = NmpcPolicy(vehicle, horizon=horizon, settings=settings, solver=solver)  # type: ignore[arg-type]
    build_s = time.perf_counter() - t0
    solve_s: list[float] = []
    inner = policy.solver.solve

    def timed(*args: Any, **kwargs: Any) -> Any:
        solution = inner(*args, **kwargs)
        solve_s.append(solution.solve_time_s)
        return solution

    policy.solver.solve = timed  # type: ignore[method-assign]
    compute: list[np.ndarray] = []
    rescues = 0
    for _ in range(repeats):
        trajectory = simulate(cycle, policy, horizon=horizon)
        compute.append(np.asarray(trajectory["compute_us"]))
        rescues += sum(policy.solver.rescues.values())
    summary = trajectory.summary()
    us = np.concatenate(compute)
    return {
        "model": model,
        "solver": solver,
        "horizon": horizon,
        "steps": int(us.size),
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
        "solve_median_us": float(np.median(solve_s) * 1e6),
        "build_s": build_s,
        "fuel_kg_soc_corrected": summary["fuel_kg_soc_corrected"],
        "soc_final": summary["soc_final"],
        "rescues": rescues,
        "fallbacks": summary["fallbacks"],
        "constraint_violations": summary["constraint_violations"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycle", default="wltc3")
    parser.add_argument("--models", nargs="+", default=list(MODEL_NAMES), choices=MODEL_NAMES)
    parser.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 30])
    parser.add_argument("--solvers", nargs="+", default=list(SOLVER_NAMES), choices=SOLVER_NAMES)
    parser.add_argument("--repeats", type=int, default=1, help="closed-loop runs per configuration")
    parser.add_argument("--jit", action="store_true", help="compile the NLP to C (needs gcc)")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    vehicle = Vehicle.default()
    rows = [
        run(vehicle, args.cycle, model, solver, n, args.repeats, args.jit)
        for model in args.models
        for n in args.horizons
        for solver in args.solvers
    ]
    load = os.getloadavg()
    defaults = default_nmpc_settings()
    print(
        f"{args.cycle}, {os.cpu_count()} cores, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}, "
        f"jit={args.jit}, default model {defaults.model!r}, solver {defaults.solver!r}"
    )
    header = (
        f"| {'model':<10} | {'solver':<7} | {'N':>3} | {'median us':>9} | {'p99 us':>8} | {'max us':>8} | "
        f"{'solve med us':>12} | {'fuel kg (corr.)':>15} | {'rescues':>7} | {'fallbacks':>9} | "
        f"{'violations':>10} |"
    )
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for r in rows:
        print(
            f"| {r['model']:<10} | {r['solver']:<7} | {r['horizon']:>3} | {r['median_us']:>9.0f} | "
            f"{r['p99_us']:>8.0f} | {r['max_us']:>8.0f} | {r['solve_median_us']:>12.0f} | "
            f"{r['fuel_kg_soc_corrected']:>15.6f} | {r['rescues']:>7} | {r['fallbacks']:>9} | "
            f"{r['constraint_violations']:>10} |"
        )
    for model in args.models:
        for n in args.horizons:
            fuels = [r["fuel_kg_soc_corrected"] for r in rows if r["horizon"] == n and r["model"] == model]
            spread = (max(fuels) - min(fuels)) / statistics.mean(fuels)
            verdict = "agree" if spread <= FUEL_AGREEMENT else "DISAGREE"
            print(
                f"{model}, N = {n}: closed-loop fuel across solvers {verdict} (relative spread {spread:.1e})"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cycle": args.cycle, "load_average": load, "jit": args.jit, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
