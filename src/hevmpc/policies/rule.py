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

In full-hybrid operation (``operation.mode = "full"``, ``[rule.full]``) the rule is a parallel
assist of ADVISOR's kind (its ``PTC_PAR``), for positive demand while moving:

1. Engine off (the motor alone) while SOC is above ``soc_low`` and the motor and the battery can,
   below ``electric_launch_speed_kph`` (electric launch) or, below ``engine_on_speed_kph``, when the
   demand is below ``engine_off_torque_fraction`` of the engine's full-load torque or SOC is at
   or above ``soc_high`` (ADVISOR's launch speed that rises with SOC).
2. Otherwise engine on at Te = Td + Tc, and at least f Te_max + Tc while charging
   (f = ``min_torque_fraction``): the charge torque Tc = ``charge_torque_nm`` x (m - SOC) / h
   clamped to [-1, 1] x ``charge_torque_nm`` (m, h the middle and half width of
   [soc_low, soc_high]) grows as SOC falls and turns into motor assist above the middle (ADVISOR's
   ``cs_charge_trq``); the motor supplies the demand above the engine's full load. Te is kept
   within the plant's admissible range (the
   motor's generating limit and the battery's power bounds, ``FullCandidates``): the nearest
   admissible torque.
3. While ``Plant.may_stop`` forbids a stop (the minimum on-time), the engine stays on, in braking
   too (declutched, idling); otherwise it is off in braking and at standstill.
"""

from __future__ import annotations

import numpy as np

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.ecms import FullCandidates
from hevmpc.policies.settings import RuleSettings, default_settings
from hevmpc.vehicle.plant import interp1
from hevmpc.vehicle.vehicle import KPH_TO_MPS, Vehicle

_ENGINE_ONLY = Decision(1.0)
_ENGINE_OFF = Decision(0.0, engine_on=False)
FULL_ENGINE_TORQUE_POINTS = 101
"""Engine torques on which the full rule finds the admissible one nearest its target."""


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
        self.full = vehicle.params.operation.mode == "full"
        self._full: FullCandidates | None = None
        if self.full:
            f = self.settings.full
            self._full = FullCandidates(vehicle, FULL_ENGINE_TORQUE_POINTS)
            self._launch_mps = f.electric_launch_speed_kph * KPH_TO_MPS
            self._engine_on_mps = f.engine_on_speed_kph * KPH_TO_MPS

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
        if self._full is not None:
            return self._decide_full(obs, self._full)
        td = obs.demand_torque_nm
        if not obs.moving or td <= 0:
            return _ENGINE_ONLY
        return Decision(self._within_limits(self._split(obs), obs))

    def _decide_full(self, obs: Observation, c: FullCandidates) -> Decision:
        td = obs.demand_torque_nm
        if not obs.moving or td <= 0:
            return c.braking(obs)
        f = self.settings.full
        if obs.soc > f.soc_low and obs.speed_mps < self._engine_on_mps:
            electric = (
                obs.speed_mps < self._launch_mps
                or obs.soc >= f.soc_high
                or td < f.engine_off_torque_fraction * obs.engine_max_torque_nm
            )
            if electric and c.engine_off(obs)[0]:
                return _ENGINE_OFF
        # ADVISOR's charge torque: in proportion to the SOC's distance below the band's middle,
        # full at soc_low, a discharge (motor assist) of as much at soc_high
        half_band = 0.5 * (f.soc_high - f.soc_low)
        share = min(max((f.soc_low + half_band - obs.soc) / half_band, -1.0), 1.0)
        target = td + f.charge_torque_nm * share
        if share > 0.0:
            target = max(td, f.min_torque_fraction * obs.engine_max_torque_nm) + f.charge_torque_nm * share
        te, _, _, ok = c.engine_on(obs)
        if not ok.any():
            return Decision(1.0, fallback=True, engine_on=True)
        lo, hi = float(te[0]), float(te[-1])
        target = min(max(target, lo), hi)
        if ok.all():  # the common case: the whole range is admissible
            return Decision(target / td, engine_on=True)
        admissible = te[ok]
        return Decision(float(admissible[int(np.argmin(np.abs(admissible - target)))]) / td, engine_on=True)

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
