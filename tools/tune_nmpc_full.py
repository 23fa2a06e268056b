"""Tune the full-operation NMPC's integral SOC feedback on lambda (docs/nmpc.md, "Charge sustaining").

    .venv/bin/python tools/tune_nmpc_full.py --gains 0 0.5 1 2 4        # on route-trained-01..06
    .venv/bin/python tools/tune_nmpc_full.py --gains 2 --drives route-untrained-01 udds

For each gain (``[full] lambda_integral_gain``, g per unit SOC per unit SOC x s) the NMPC (N = 10,
the packaged lambda of the full vehicle) drives each drive from SOC 0.6; printed per drive: fuel,
final SOC, SAE J1711 NEC and the gap to the full DP held to the run's own final SOC (the fair
reference, ``hevmpc.dp.reference``, cached on disk), and per gain the total gap and the largest
|NEC|. The gain is chosen on the trained drives only: the smallest that holds |NEC| <= 0.5 % on
each (half the J1711 tolerance, as the A-ECMS's tuning), then the fuel decides.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.reference import dp_references
from hevmpc.dp.study import vehicle_lambda
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import default_nmpc_settings
from hevmpc.sim.simulator import simulate
from hevmpc.sim.trajectory import net_energy_change_pct
from hevmpc.vehicle.registry import resolve_vehicle

SOC_START = 0.6
TRAINED = [f"route-trained-0{i}" for i in range(1, 7)]


def run(job: tuple[str, float, float]) -> tuple[str, float, float, float, float, float, int]:
    """(drive, gain, soc0) -> (drive, gain, fuel kg, SOC final, NEC %, gap %, starts)."""
    name, gain, soc0 = job
    vehicle = resolve_vehicle("full")
    base = default_nmpc_settings()
    full = base.full.model_copy(update={"lambda_integral_gain": gain})
    settings = base.model_copy(update={"full": full})
    cycle = resolve_cycle(name)
    nmpc = NmpcPolicy(vehicle, settings=settings, equivalence_factor=vehicle_lambda(vehicle))
    trajectory = simulate(cycle, nmpc, soc0=soc0)
    s = trajectory.summary()
    fuel, soc_f = float(s["fuel_kg"]), float(s["soc_final"])
    (reference,) = dp_references(vehicle, cycle, soc0, [soc_f])
    gap = float("nan") if reference is None else 100.0 * (fuel / reference.fuel_kg - 1.0)
    nec = net_energy_change_pct(vehicle, soc0, soc_f, fuel)
    return name, gain, fuel, soc_f, nec, gap, int(s["engine_starts"])


def main(argv: list[str] | None = None) -> None:
    """Print the table for each gain on the drives."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gains", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 4.0])
    parser.add_argument("--drives", nargs="+", default=TRAINED)
    parser.add_argument("--soc0", type=float, default=SOC_START)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    jobs = [(d, g, args.soc0) for g in args.gains for d in args.drives]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run, jobs))
    print("| gain | drive | fuel g | SOC_f | NEC % | vs DP eq. % | starts |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for name, gain, fuel, soc_f, nec, gap, starts in results:
        print(f"| {gain:g} | {name} | {1000 * fuel:.1f} | {soc_f:.4f} | {nec:+.2f} | {gap:+.2f} | {starts} |")
    for gain in args.gains:
        rows = [r for r in results if r[1] == gain]
        fuel = sum(r[2] for r in rows)
        dp = sum(r[2] / (1 + r[5] / 100) for r in rows)
        worst = max(abs(r[4]) for r in rows)
        gap = 100 * (fuel / dp - 1)
        print(f"gain {gain:g}: total {1000 * fuel:.1f} g, {gap:+.2f} % vs DP eq., max |NEC| {worst:.2f} %")


if __name__ == "__main__":
    main()
