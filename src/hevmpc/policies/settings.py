"""Typed, validated strategy settings read from ``default_strategies.toml``."""

from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, model_validator

from hevmpc.settings_io import read_settings_text, validate_toml


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RuleSettings(_Frozen):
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


class EcmsSettings(_Frozen):
    equivalence_factor: float
    """s0: dimensionless weight of electrical energy against fuel energy."""
    soc_feedback_gain: float
    """kp in s = s0 + kp (SOC_ref - SOC)."""
    reference_cycle: str
    """Cycle on which s0 was tuned to be charge-sustaining."""
    split_grid_points: int
    """Number of candidate splits on [0, 1]."""
    model: Literal["maps", "polynomial"]
    """Which model the strategy minimises on: the component maps or the control-oriented fit."""


class AecmsSettings(_Frozen):
    """Adaptive ECMS: the ECMS minimisation with a clamped PI law on the SOC error."""

    equivalence_factor: float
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
    split_grid_points: int
    """Number of candidate splits on [0, 1] in the per-step minimisation."""
    model: Literal["maps", "polynomial"]
    """Which model the strategy minimises on: the component maps or the control-oriented fit."""

    @model_validator(mode="after")
    def _check(self) -> AecmsSettings:
        if not self.equivalence_factor_min < self.equivalence_factor_max:
            raise ValueError("equivalence_factor_min must be below equivalence_factor_max")
        if self.soc_integral_gain_per_s < 0 or self.soc_feedback_gain < 0:
            raise ValueError("soc_feedback_gain and soc_integral_gain_per_s must not be negative")
        return self


class StrategySettings(_Frozen):
    rule: RuleSettings
    ecms: EcmsSettings
    aecms: AecmsSettings


@functools.cache
def default_settings() -> StrategySettings:
    text = resources.files("hevmpc.policies").joinpath("default_strategies.toml").read_text()
    return validate_toml(StrategySettings, text, "default_strategies.toml")


def load_settings(path: str | Path) -> StrategySettings:
    return validate_toml(StrategySettings, read_settings_text(path, "strategy settings"), str(path))
