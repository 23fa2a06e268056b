"""Typed, validated strategy settings read from ``default_strategies.toml``.

A settings file (``hevmpc simulate --strategies-config FILE``) holds only what it changes: its
tables are merged key by key over the defaults and the result validated as the defaults are, so
a misspelt key or an impossible value is an error naming the file and the key.
"""

from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from hevmpc.settings_io import merged_over, parse_toml, read_settings_text, validate_data

DEFAULT_FILE = "default_strategies.toml"
EquivalenceFactor = Annotated[float, Field(gt=0.0)]
"""s > 0: electrical energy has a price (s <= 0 would make discharging free or a gain)."""
SplitGridPoints = Annotated[int, Field(ge=2)]
"""At least both ends of [0, 1]."""


class _Frozen(BaseModel):
    # NaN and infinity are legal TOML floats; no calibration number may be one
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


EngineTorquePoints = Annotated[int, Field(ge=2)]
"""At least both ends of the engine-on torque range."""
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
StartFuelShare = Annotated[float, Field(gt=0.0, le=1.0)]
"""(0, 1]: some of a start's fuel is always counted, never more than all of it."""


class RuleFullSettings(_Frozen):
    """``[rule.full]``: the parallel-assist rule of full-hybrid operation (ADVISOR's ``PTC_PAR``
    kind): electric launch, engine off at low torque, engine on at speed, charge torque growing
    as SOC falls."""

    electric_launch_speed_kph: NonNegative
    """Engine off below this speed (the motor launches alone) while SOC is above ``soc_low``."""
    engine_on_speed_kph: NonNegative
    """Engine on at and above this speed whatever the demand."""
    engine_off_torque_fraction: Fraction
    """Between the two speeds, engine off below this fraction of the engine's full-load torque at
    the shaft speed (while SOC is above ``soc_low``)."""
    min_torque_fraction: Fraction
    """Engine on: it gives at least this fraction of its full-load torque (plus the charge torque)
    while SOC is below the band's middle (the motor charges with the surplus)."""
    charge_torque_nm: NonNegative
    """Engine on: the extra engine torque that charges the battery, full at ``soc_low``, zero at
    the middle of [soc_low, soc_high] and as much motor assist at ``soc_high``."""
    soc_low: float
    """At or below this SOC the engine runs in traction (no electric drive) and charges fully."""
    soc_high: float
    """At or above this SOC the charge torque is a full assist, and the engine is off below
    ``engine_on_speed_kph`` whenever the motor can drive alone."""

    @model_validator(mode="after")
    def _check(self) -> RuleFullSettings:
        if not self.soc_low < self.soc_high:
            raise ValueError("soc_low must be below soc_high")
        if self.electric_launch_speed_kph > self.engine_on_speed_kph:
            raise ValueError("electric_launch_speed_kph must not exceed engine_on_speed_kph")
        return self


class RuleSettings(_Frozen):
    """``[rule]``: the thresholds of electric drive and the engine's assist target."""

    ev_speed_max_kph: float
    """Electric drive (engine at zero torque) below this speed..."""
    ev_torque_max_nm: float
    """...and below this shaft torque demand..."""
    ev_soc_min: float
    """...while SOC is above this."""
    assist_soc_min: float
    """No motor assist at or below this SOC."""
    soc_gain: float
    """Relative rise of the engine's target torque per unit SOC below SOC_ref."""
    full: RuleFullSettings
    """The rule of full-hybrid operation (``operation.mode = "full"``); the keys above are the
    paper operation's."""


class EcmsFullSettings(_Frozen):
    """``[ecms.full]``: ECMS in full-hybrid operation (engine off or on, u > 1, start cost)."""

    equivalence_factor: EquivalenceFactor
    """s0 of full operation."""
    soc_feedback_gain: float
    """kp in s = s0 + kp (SOC_ref - SOC)."""
    reference_cycle: str
    """Cycle on which s0 was tuned to be charge-sustaining."""
    engine_torque_points: EngineTorquePoints
    """Candidate engine torques from max(0, Td - Tm_max) to min(Te_max, Td + T_gen)."""
    start_fuel_share: StartFuelShare
    """Share of a start's fuel that an engine-on candidate pays while the engine is off."""
    stop_restart_share: Fraction
    """Stop hysteresis: a running engine stops in traction only once what engine off would have
    saved against the best engine-on candidate, summed over consecutive traction steps in which
    it was the cheaper, reaches this share of a start's fuel (the restart a stop is likely to
    cause); 0 stops it whenever one step's cost favours engine off."""
    braking_idle_share: NonNegative
    """Share of the break-even idle (a start's fuel over the idle fuel rate, 10 s) a running
    engine idles through a braking phase before it stops; 0 stops it once the minimum on-time
    allows."""


class EcmsSettings(_Frozen):
    """``[ecms]``: the equivalence factor, its SOC feedback and the split grid."""

    equivalence_factor: EquivalenceFactor
    """s0: dimensionless weight of electrical energy against fuel energy."""
    soc_feedback_gain: float
    """kp in s = s0 + kp (SOC_ref - SOC)."""
    reference_cycle: str
    """Cycle on which s0 was tuned to be charge-sustaining."""
    split_grid_points: SplitGridPoints
    """Number of candidate splits on [0, 1]."""
    model: Literal["maps", "polynomial"]
    """Which model the strategy minimises on: the component maps or the control-oriented fit
    (paper operation; full operation minimises on the maps)."""
    full: EcmsFullSettings
    """ECMS in full-hybrid operation (``operation.mode = "full"``); the keys above are the paper
    operation's."""


class _PiLaw(_Frozen):
    """The A-ECMS law's numbers: s = clamp(s0 + kp e + ki I, s_min, s_max)."""

    equivalence_factor: EquivalenceFactor
    """s0: the factor at SOC_ref with an empty integrator."""
    soc_feedback_gain: float
    """kp in s = s0 + kp e + ki * integral of e dt, e = SOC_ref - SOC (per unit SOC)."""
    soc_integral_gain_per_s: float
    """ki in 1/(unit SOC x s): the weight of the integrated SOC error I = integral of e dt."""
    equivalence_factor_min: float
    """Lower clamp on s; the integrator holds while s sits here and e would push it lower."""
    equivalence_factor_max: float
    """Upper clamp on s; the integrator holds while s sits here and e would push it higher."""
    tuning_drives: tuple[str, ...]
    """Drives s0, kp and ki were tuned on (tools/tune_aecms.py), never the ones evaluated."""

    @model_validator(mode="after")
    def _check(self) -> _PiLaw:
        if not self.equivalence_factor_min < self.equivalence_factor_max:
            raise ValueError("equivalence_factor_min must be below equivalence_factor_max")
        if not self.equivalence_factor_min <= self.equivalence_factor <= self.equivalence_factor_max:
            raise ValueError(
                f"equivalence_factor {self.equivalence_factor} must lie within equivalence_factor_min "
                f"and equivalence_factor_max [{self.equivalence_factor_min}, "
                f"{self.equivalence_factor_max}]"
            )
        if self.soc_integral_gain_per_s < 0 or self.soc_feedback_gain < 0:
            raise ValueError("soc_feedback_gain and soc_integral_gain_per_s must not be negative")
        return self


class AecmsFullSettings(_PiLaw):
    """``[aecms.full]``: the A-ECMS law of full-hybrid operation, tuned for it."""

    engine_torque_points: EngineTorquePoints
    """Candidate engine torques from max(0, Td - Tm_max) to min(Te_max, Td + T_gen)."""
    start_fuel_share: StartFuelShare
    """Share of a start's fuel that an engine-on candidate pays while the engine is off."""
    stop_restart_share: Fraction
    """Stop hysteresis, as ``[ecms.full]``'s: the share of a start's fuel that engine off's
    summed savings over consecutive traction steps must reach before a running engine stops."""
    braking_idle_share: NonNegative
    """As ``[ecms.full]``'s: share of the break-even idle a running engine idles through a
    braking phase before it stops."""


class AecmsSettings(_PiLaw):
    """Adaptive ECMS: the ECMS minimisation with a clamped PI law on the SOC error."""

    split_grid_points: SplitGridPoints
    """Number of candidate splits on [0, 1] in the per-step minimisation."""
    model: Literal["maps", "polynomial"]
    """Which model the strategy minimises on: the component maps or the control-oriented fit
    (paper operation; full operation minimises on the maps)."""
    full: AecmsFullSettings
    """The law of full-hybrid operation (``operation.mode = "full"``); the keys above are the
    paper operation's."""


class StrategySettings(_Frozen):
    """Every strategy's calibration, one table each."""

    rule: RuleSettings
    ecms: EcmsSettings
    aecms: AecmsSettings

    def with_changes(self, changes: dict[str, dict[str, Any]], source: str) -> StrategySettings:
        """A copy with ``{table: {key: value}}`` changed, validated as a file is (errors name
        ``source``)."""
        return validate_data(StrategySettings, merged_over(self.model_dump(), changes), source)


def _default_data() -> dict[str, Any]:
    text = resources.files("hevmpc.policies").joinpath(DEFAULT_FILE).read_text()
    return parse_toml(text, DEFAULT_FILE)


@functools.cache
def default_settings() -> StrategySettings:
    """The shipped calibration (``default_strategies.toml``)."""
    return validate_data(StrategySettings, _default_data(), DEFAULT_FILE)


def load_settings(path: str | Path) -> StrategySettings:
    """A strategy settings file merged over the defaults: it holds only the tables and keys it
    changes (a complete file works too); a bad key or value is an InputError naming the file."""
    overrides = parse_toml(read_settings_text(path, "strategy settings"), str(path))
    return validate_data(StrategySettings, merged_over(_default_data(), overrides), str(path))
