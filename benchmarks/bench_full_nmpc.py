"""Full-hybrid operation: the NMPC's decision time and fuel by solver and horizon (issue 16).

Runs the NMPC on the ``full`` vehicle (engine-state schedules, ``hevmpc.policies.nmpc_full``)
through ``simulate`` on a cycle (default UDDS) from SOC 0.6 for each solver and horizon and
reports the per-step decision time the simulator measures (``compute_us``: the schedules'
screening, their NLPs and the policy's own work): median over all steps and over traction steps,
p99, and the fuel's gap to the full DP held to the run's own final SOC, starts, J1711 NEC and
fallbacks. ``--variants`` names engine-state searches (``VARIANTS``: the screened default, the
exact enumeration, two switches, bonmin's mixed-integer NLP, its relaxation with sum-up rounding;
docs/nmpc.md, "Full operation"); each runs at every solver and horizon. With ``--policy DIR`` (a
full-operation DNN-MPC policy folder) the DNN runs too, and its median is given as a ratio to the
NMPC's. The goal (issue 16): median at most 2 ms at N = 10.
Timings depend on the machine's load: the load average is printed with the table.

    .venv/bin/python benchmarks/bench_full_nmpc.py [--cycle udds] [--solvers sqp sqp-c]
        [--horizons 1 10] [--variants screened exact bonmin] [--policy DIR]
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.reference import dp_reference
from hevmpc.dp.study import vehicle_lambda
from hevmpc.policies import make_policy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import default_nmpc_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.registry import resolve_vehicle

VARIANTS: dict[str, dict[str, object]] = {
    "screened": {},
    "exact": {"candidates": 0},
    "screened-2": {"switches": 2},
    "exact-2": {"candidates": 0, "switches": 2},
    "bonmin": {"search": "bonmin"},
    "relaxed": {"search": "relaxed"},
}
"""``[full]`` settings of each named search (on the defaults)."""


def run(cycle, policy, vehicle) -> dict[str, float]:
    t = simulate(cycle, policy, soc0=0.6)
    s = t.summary()
    us = np.asarray(t["compute_us"], dtype=float)
    traction = (t["demand_torque_nm"] > 0) & (t["speed_mps"] > 0)
    ref = dp_reference(vehicle, cycle, t.soc_initial, t.soc_final)
    return {
        "median_us": float(np.median(us)),
        "traction_median_us": float(np.median(us[traction])),
        "p99_us": float(np.percentile(us, 99)),
        "gap_pct": float("nan") if ref is None else 100.0 * (t.fuel_kg / ref.fuel_kg - 1.0),
        "starts": s["engine_starts"],
        "nec_pct": s["nec_pct"],
        "fallbacks": s["fallbacks"],
        "violations": s["constraint_violations"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", default="udds")
    ap.add_argument("--solvers", nargs="+", default=["sqp", "sqp-c"])
    ap.add_argument("--horizons", nargs="+", type=int, default=[1, 10])
    ap.add_argument("--variants", nargs="+", default=["screened"], choices=sorted(VARIANTS))
    ap.add_argument("--policy", help="a full-operation DNN-MPC policy folder")
    args = ap.parse_args()
    vehicle = resolve_vehicle("full")
    lam = vehicle_lambda(vehicle)
    cycle = resolve_cycle(args.cycle)
    base = default_nmpc_settings()
    rows: list[tuple[str, dict[str, float]]] = []
    for n in args.horizons:
        for solver in args.solvers:
            for variant in args.variants:
                settings = base.model_copy(update={"full": base.full.model_copy(update=VARIANTS[variant])})
                policy = NmpcPolicy(vehicle, n, equivalence_factor=lam, solver=solver, settings=settings)
                label = f"nmpc N={n} {policy.solver.solver_name}"
                label += "" if variant == "screened" else f" {variant}"
                rows.append((label, run(cycle, policy, vehicle)))
                rescues = getattr(policy._search, "rescues", None)
                rescued = f"rescues {dict(rescues)}" if rescues is not None else ""
                print(label, rows[-1][1], rescued, flush=True)
    if args.policy:
        rows.append(("dnn", run(cycle, make_policy("dnn", vehicle, policy_dir=args.policy), vehicle)))
    print(f"\n{args.cycle}, full operation, SOC0 0.6; load average {os.getloadavg()}")
    print("| controller | median us | traction median us | p99 us | gap to DP | starts | NEC % | fallbacks |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for label, r in rows:
        print(
            f"| {label} | {r['median_us']:.0f} | {r['traction_median_us']:.0f} | {r['p99_us']:.0f} | "
            f"{r['gap_pct']:+.2f} % | {r['starts']} | {r['nec_pct']:+.2f} | {r['fallbacks']} |"
        )
    nmpc10 = [r for label, r in rows if label.startswith("nmpc N=10")]
    dnn = [r for label, r in rows if label == "dnn"]
    if nmpc10 and dnn:
        ratio = min(r["traction_median_us"] for r in nmpc10) / dnn[0]["traction_median_us"]
        print(f"NMPC (N = 10, fastest solver) / DNN, traction-step medians: {ratio:.0f}x")


if __name__ == "__main__":
    main()
