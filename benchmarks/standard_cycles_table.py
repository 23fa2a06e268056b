"""The README's results table: every strategy given on every standard cycle, from SOC 0.6.

.venv/bin/python benchmarks/standard_cycles_table.py [--strategies rule ecms]
"""

from __future__ import annotations

import argparse

from hevmpc.cycles.standard import STANDARD_CYCLE_NAMES, standard_cycle
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategies", nargs="+", default=["rule", "ecms"])
    args = parser.parse_args()
    vehicle = Vehicle.default()
    print("| cycle | strategy | fuel L/100 km | SOC-corrected fuel kg | final SOC | decision median us |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in STANDARD_CYCLE_NAMES:
        cycle = standard_cycle(name)
        for strategy in args.strategies:
            options = {"cycle": cycle} if strategy == "dp" else {}
            s = simulate(cycle, make_policy(strategy, vehicle, **options)).summary()
            print(
                f"| {name} | {strategy} | {s['fuel_l_per_100km']:.2f} | {s['fuel_kg_soc_corrected']:.4f} "
                f"| {s['soc_final']:.3f} | {s['compute_us']['median']:.1f} |"
            )


if __name__ == "__main__":
    main()
