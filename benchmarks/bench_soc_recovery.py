"""Charge sustenance from off-reference starts: where each controller takes the SOC from 0.45,
0.60 and 0.75, and what that costs against the DP held to the run's own final SOC.

A charge-sustaining controller should move the SOC back towards SOC_ref (0.6) whatever it starts
from. In the paper's operation the engine cannot charge the battery (u <= 1), so from 0.45 only
braking and a less electric split bring it back: a drive of 10-20 minutes closes part of the gap.

    .venv/bin/python benchmarks/bench_soc_recovery.py [--cycles udds route-untrained-01]
                                                      [--strategies nmpc aecms] [--policy DIR]
"""

from __future__ import annotations

import argparse

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.reference import dp_reference
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

STARTS = (0.45, 0.6, 0.75)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", nargs="+", default=["udds", "route-untrained-01", "route-untrained-02"])
    parser.add_argument("--strategies", nargs="+", default=["nmpc", "aecms"])
    parser.add_argument("--policy", default=None, help="DNN policy folder (adds dnn)")
    args = parser.parse_args()
    vehicle = Vehicle.default()
    strategies = list(args.strategies) + (["dnn"] if args.policy else [])
    print("| cycle | strategy | SOC_0 | SOC_f | gap to 0.6 closed | NEC % | vs DP eq. % | fallbacks |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in args.cycles:
        cycle = resolve_cycle(name)
        for strategy in strategies:
            for soc0 in STARTS:
                options = {"policy_dir": args.policy} if strategy == "dnn" else {}
                t = simulate(cycle, make_policy(strategy, vehicle, **options), soc0=soc0)
                s = t.summary()
                ref = dp_reference(vehicle, cycle, soc0, t.soc_final)
                gap = "-" if ref is None else f"{100 * (t.fuel_kg / ref.fuel_kg - 1):+.3f}"
                closed = "-" if soc0 == 0.6 else f"{(t.soc_final - soc0) / (0.6 - soc0):.0%}"
                print(
                    f"| {name} | {strategy} | {soc0:.2f} | {t.soc_final:.3f} | {closed} "
                    f"| {s['nec_pct']:+.2f} | {gap} | {s['fallbacks']} |"
                )


if __name__ == "__main__":
    main()
