"""Every strategy given on every standard cycle, from SOC 0.6, against the DP held to each
run's own final SOC (``vs_dp_eq_pct``), with the SAE J1711 net energy change.

.venv/bin/python benchmarks/standard_cycles_table.py [--strategies rule ecms aecms nmpc dp]
"""

from __future__ import annotations

import argparse

from hevmpc.cycles.standard import STANDARD_CYCLE_NAMES, standard_cycle
from hevmpc.dp.reference import add_reference, dp_reference
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategies", nargs="+", default=["rule", "ecms", "aecms", "nmpc", "dp"])
    args = parser.parse_args()
    vehicle = Vehicle.default()
    print("| cycle | strategy | L/100 km | vs DP eq. % | SOC_f | NEC % | SOC-corr. fuel kg | median us |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in STANDARD_CYCLE_NAMES:
        cycle = standard_cycle(name)
        for strategy in args.strategies:
            options = {"cycle": cycle} if strategy == "dp" else {}
            t = simulate(cycle, make_policy(strategy, vehicle, **options))
            s = add_reference(t.summary(), dp_reference(vehicle, cycle, t.soc_initial, t.soc_final))
            gap = "-" if s["vs_dp_eq_pct"] is None else f"{s['vs_dp_eq_pct']:+.3f}"
            print(
                f"| {name} | {strategy} | {s['fuel_l_per_100km']:.2f} | {gap} | {s['soc_final']:.3f} "
                f"| {s['nec_pct']:+.2f} | {s['fuel_kg_soc_corrected']:.4f} "
                f"| {s['compute_us']['median']:.1f} |"
            )


if __name__ == "__main__":
    main()
