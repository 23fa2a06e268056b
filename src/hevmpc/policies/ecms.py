"""Equivalent consumption minimisation strategy (ECMS).

Per step the split minimises fuel plus the equivalent fuel of the battery's chemical energy
change,

    J(u) = mdot_f(u Td, we) dt - s * C * Vc(SOC) * (SOC_next(u) - SOC) / LHV,

over a grid of splits spanning what the engine and motor torque limits allow, that respect the
battery power limit and keep SOC_next
(by the model) within bounds. The model is the component maps (``model = "maps"``, the
default: what a production ECMS calibrates on) or the control-oriented polynomials
(``model = "polynomial"``, the NMPC's model). The equivalence factor has SOC feedback,
s = s0 + kp (SOC_ref - SOC); s0 is tuned once to be charge-sustaining on a reference cycle
(``hevmpc.sim.tuning.tune_equivalence_factor``), never on the cycle being evaluated. In the NMPC's
terms this is N = 1 with lambda = -s C Vc / LHV.
"""

from __future__ import annotations

import numpy as np

from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.settings import EcmsSettings, default_settings
from hevmpc.vehicle import equations as eq
from hevmpc.vehicle.vehicle import Vehicle

_ENGINE_ONLY = Decision(1.0)
G_PER_KG = 1000.0


class EcmsPolicy(Policy):
    """ECMS (``--strategy ecms``): per step, the split minimising fuel plus the equivalent fuel of
    the battery's energy change, with a proportional SOC feedback on the equivalence factor."""

    name = "ecms"

    def __init__(self, vehicle: Vehicle, settings: EcmsSettings | None = None) -> None:
        super().__init__(vehicle)
        self.settings = settings or default_settings().ecms
        self.model = vehicle.control_model
        self._u = np.linspace(0.0, 1.0, self.settings.split_grid_points)
        self._soc_ref = vehicle.params.battery.soc_reference
        self._lhv_jpg = vehicle.params.engine.lower_heating_value_jpkg / G_PER_KG
        self._dt = vehicle.sample_time_s
        battery = vehicle.params.battery
        self._capacity_as = battery.capacity_as
        self._power_limit_w = battery.power_limit_w
        self._soc_lower = battery.soc_lower

    def equivalence_factor(self, soc: float) -> float:
        return self.settings.equivalence_factor + self.settings.soc_feedback_gain * (self._soc_ref - soc)

    def decide(self, obs: Observation) -> Decision:
        td = obs.demand_torque_nm
        if not obs.moving or td <= 0:
            return _ENGINE_ONLY
        # candidates span the splits the engine and motor torque limits allow
        u_lo = max(0.0, 1.0 - obs.motor_max_torque_nm / td)
        u_hi = min(1.0, obs.engine_max_torque_nm / td)
        if u_lo >= u_hi:  # demand beyond engine plus motor: the most the engine can give
            return Decision(min(max(u_hi, 0.0), 1.0))
        u = u_lo + (u_hi - u_lo) * self._u
        te = u * td
        tm = td - te
        soc = np.full_like(u, obs.soc)
        if self.settings.model == "maps":
            v = self.vehicle
            fuel_gps = v.engine.fuel_rate(te, np.full_like(u, obs.engine_speed_radps))
            pb = v.motor.power(tm, np.full_like(u, obs.motor_speed_radps))
            b = v.battery
            voc = float(b.voc(obs.soc))
            soc_next = eq.soc_next(soc, voc, b.resistance(soc, pb), pb, b.capacity_as, self._dt)
        else:
            m = self.model
            fuel_gps = m.fuel_rate_gps(te, obs.engine_speed_radps)
            pb = m.battery_power_w(tm, obs.motor_speed_radps)
            voc = m.voc_v(obs.soc)
            soc_next = m.soc_next(soc, pb)
        s = self.equivalence_factor(obs.soc)
        cost = fuel_gps * self._dt - s * self._capacity_as * voc * (soc_next - obs.soc) / self._lhv_jpg
        feasible = (pb <= self._power_limit_w) & (soc_next >= self._soc_lower)
        if not feasible.any():
            return Decision(1.0, fallback=True)
        cost = np.where(feasible, cost, np.inf)
        return Decision(float(u[int(np.argmin(cost))]))

    def describe(self) -> dict[str, object]:
        return {"name": self.name, **self.settings.model_dump()}
