"""Rule-based strategy in the style of Autonomie's parallel-HEV controller.

Per step, for positive demand while moving:

1. Electric drive: below ``ev_speed_max_kph`` and a demand threshold, the motor takes all the
   torque (u = 0; the engine keeps running unloaded, as the paper's B = 1 requires). The
   threshold is ``ev_torque_max_nm`` at SOC_ref and scales linearly with the charge above
   ``ev_soc_min`` (zero there, twice as large at 2 SOC_ref - ev_soc_min), which is what
   keeps the rule charge-sustaining: surplus regenerated charge widens electric drive.
2. Assist: the engine is held at a target torque, its best-BSFC torque at the shaft speed raised
   as SOC falls below SOC_ref (``soc_gain``); the motor supplies the demand above the target
   while SOC is above ``assist_soc_min``.
3. Otherwise the engine supplies everything (u = 1).

The split always respects the engine's and the motor's torque limits.

Braking and standstill need no decision (the plant regenerates); the rule returns u = 1 there.
Thresholds live in ``default_strategies.toml``.
"""

from __future__ import annotations

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.settings import RuleSettings, default_settings
from hevmpc.vehicle.plant import interp1
from hevmpc.vehicle.vehicle import KPH_TO_MPS, Vehicle

_ENGINE_ONLY = Decision(1.0)


def _check_soc_window(settings: RuleSettings, vehicle: Vehicle) -> None:
    """The SOC thresholds must lie in [soc_lower, soc_reference) of the vehicle's battery: the
    electric-drive threshold divides by soc_reference - ev_soc_min (zero or negative inverts it),
    and a threshold below soc_lower never acts."""
    battery = vehicle.params.battery
    low, ref = battery.soc_lower, battery.soc_reference
    for key in ("ev_soc_min", "assist_soc_min"):
        value = getattr(settings, key)
        if not low <= value < ref:
            raise InputError(
                f"vehicle {vehicle.params.name!r}: the rule strategy (also the NMPC's and the "
                f"DNN's fallback) needs rule.{key} = {value} within [battery.soc_lower = {low}, "
                f"battery.soc_reference = {ref}); change the vehicle's SOC window or the rule's "
                "thresholds"
            )


class RulePolicy(Policy):
    """The rule-based baseline (``--strategy rule``): electric drive at low speed and torque,
    engine at its best-BSFC torque scaled by SOC, the motor assisting above it."""

    name = "rule"

    def __init__(self, vehicle: Vehicle, settings: RuleSettings | None = None) -> None:
        super().__init__(vehicle)
        self.settings = settings or default_settings().rule
        _check_soc_window(self.settings, vehicle)
        engine = vehicle.engine
        self._speed_grid = engine.speed_radps.tolist()
        self._best_torque = engine.best_efficiency_torque(engine.speed_radps).tolist()
        self._soc_ref = vehicle.params.battery.soc_reference
        self._ev_speed_mps = self.settings.ev_speed_max_kph * KPH_TO_MPS

    # -- calibration, as the split uses it (the C port prints these very doubles) ----------------

    @property
    def speed_grid_radps(self) -> tuple[float, ...]:
        """Engine speeds of the best-BSFC torque table (the engine map's speed axis)."""
        return tuple(self._speed_grid)

    @property
    def best_torque_nm(self) -> tuple[float, ...]:
        """The engine's best-BSFC torque at each of ``speed_grid_radps``: the assist's target at
        SOC_ref, interpolated linearly and held at the ends."""
        return tuple(self._best_torque)

    @property
    def soc_reference(self) -> float:
        """SOC_ref of the battery: the electric-drive threshold is ``ev_torque_max_nm`` there and
        the assist's target is raised in proportion to SOC_ref - SOC."""
        return self._soc_ref

    @property
    def ev_speed_max_mps(self) -> float:
        """``settings.ev_speed_max_kph`` in m/s: electric drive only below it."""
        return self._ev_speed_mps

    def decide(self, obs: Observation) -> Decision:
        """The rule's split within the machines' torque limits; engine only when braking or at standstill."""
        td = obs.demand_torque_nm
        if not obs.moving or td <= 0:
            return _ENGINE_ONLY
        return Decision(self._within_limits(self._split(obs), obs))

    def _split(self, obs: Observation) -> float:
        s = self.settings
        td = obs.demand_torque_nm
        soc = obs.soc
        ev_torque = s.ev_torque_max_nm * (soc - s.ev_soc_min) / (self._soc_ref - s.ev_soc_min)
        if obs.speed_mps < self._ev_speed_mps and td < ev_torque:
            return 0.0
        if soc <= s.assist_soc_min:
            return 1.0
        target = interp1(obs.engine_speed_radps, self._speed_grid, self._best_torque)
        target *= 1.0 + s.soc_gain * (self._soc_ref - soc)
        return 1.0 if td <= target else target / td

    @staticmethod
    def _within_limits(u: float, obs: Observation) -> float:
        """Within the motor's torque (u >= 1 - Tm_max / Td) and the engine's (u <= Te_max / Td)."""
        td = obs.demand_torque_nm
        u = max(u, 1.0 - obs.motor_max_torque_nm / td)
        return min(max(u, 0.0), 1.0, obs.engine_max_torque_nm / td)

    def describe(self) -> dict[str, object]:
        """The strategy's name and its rule settings."""
        return {"name": self.name, **self.settings.model_dump()}
