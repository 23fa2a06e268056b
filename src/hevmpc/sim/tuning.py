"""Calibration by closed-loop simulation: the ECMS equivalence factor s0 that sustains charge on a
reference cycle (a tuning tool above the policies, so it lives beside the simulator)."""

from __future__ import annotations

from hevmpc.cycles.cycle import Cycle
from hevmpc.policies.ecms import EcmsPolicy
from hevmpc.policies.settings import EcmsSettings, default_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle


def tune_equivalence_factor(
    vehicle: Vehicle,
    cycle: Cycle,
    settings: EcmsSettings | None = None,
    *,
    bracket: tuple[float, float] = (0.5, 6.0),
    tolerance: float = 1e-3,
) -> float:
    """s0 that ends ``cycle`` at the SOC it started from (SOC_ref), by bisection."""
    base = settings or default_settings().ecms
    soc_ref = vehicle.params.battery.soc_reference

    def final_soc_error(s0: float) -> float:
        policy = EcmsPolicy(vehicle, base.model_copy(update={"equivalence_factor": s0}))
        return simulate(cycle, policy, soc0=soc_ref).soc_final - soc_ref

    lo, hi = bracket
    # a larger s0 makes electricity dearer: the battery ends fuller
    while hi - lo > tolerance:
        mid = 0.5 * (lo + hi)
        if final_soc_error(mid) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
