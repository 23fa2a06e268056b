"""Typed, validated DP settings read from ``default_dp.toml`` (one field per number the DP uses)."""

from __future__ import annotations

import functools
import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hevmpc.errors import InputError
from hevmpc.policies.equivalence import LambdaForm

DpModel = Literal["plant", "control"]
LambdaMethod = Literal["costate", "average_drive"]
FinalSocMethod = Literal["penalty", "hard"]


class DpSettings(BaseModel):
    """Settings of the DP: model, grid, final-SOC condition and the lambda fit (``default_dp.toml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: DpModel = "plant"
    """``plant``: the component maps and the plant's rules (its fuel is a lower bound for the
    simulator); ``control``: the control-oriented polynomials (paper Eq. 2)."""
    soc_points: int = Field(401, ge=3, le=20001)
    """Number of SOC grid points over [soc_lower, soc_upper]."""
    split_points: int = Field(101, ge=2, le=10001)
    """Number of candidate splits u over [0, 1]."""
    final_soc_method: FinalSocMethod = "penalty"
    """How the final SOC is held at the target: ``penalty`` or ``hard`` (see ``penalty_factor``)."""
    penalty_factor: float = Field(2.0, gt=0.0)
    """Final-SOC deficit is charged at this multiple of the fuel that would restore it."""
    lambda_form: LambdaForm = "quadratic_linear"
    """Form of lambda(SOC) fitted to the averaged profile of one DP (Eqs. 6-7)."""
    lambda_method: LambdaMethod = "costate"
    """Where the study's ``lambda.json`` comes from: ``costate`` (median co-state along the trained
    drives' DP optima plus ``lambda_restoring_slope_g``) or ``average_drive`` (the paper's recipe:
    the averaged profile of the DP on the averaged drive, fitted in ``lambda_form``)."""
    lambda_restoring_slope_g: float = Field(1000.0, ge=0.0)
    """kb of the ``costate`` lambda, g per unit SOC^2: lambda(SOC) = lambda0 + kb (SOC - SOC_ref)."""
    lambda_fit_soc_range: tuple[float, float] = (0.4, 0.8)
    """SOC range over which the time-averaged lambda is fitted."""
    lambda_min_valid_fraction: float = Field(0.5, gt=0.0, le=1.0)
    """A SOC point enters the fit only where dJ/dSOC is finite on at least this share of steps."""

    @model_validator(mode="after")
    def _check(self) -> DpSettings:
        lo, hi = self.lambda_fit_soc_range
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError("lambda_fit_soc_range must be [lo, hi] with 0 <= lo < hi <= 1")
        return self


def _load(text: str, source: str) -> DpSettings:
    try:
        return DpSettings.model_validate(tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    except ValidationError as exc:
        raise InputError(f"{source}: {describe_error(exc)}") from None


def describe_error(exc: ValidationError) -> str:
    """The first problem of a settings validation, as ``key: message``."""
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "settings"
    msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
    return f"{where}: {msg}"


@functools.cache
def default_dp_settings() -> DpSettings:
    """The settings of the shipped ``default_dp.toml`` (read once)."""
    text = resources.files("hevmpc.dp").joinpath("default_dp.toml").read_text()
    return _load(text, "default_dp.toml")


def load_dp_settings(path: str | Path) -> DpSettings:
    """Settings from a TOML file; a bad file raises ``InputError`` naming the file and the key."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read DP settings ({exc.strerror})") from None
    return _load(text, str(path))


CLI_OPTIONS = {
    "model": "--model",
    "soc_points": "--soc-points",
    "split_points": "--split-points",
    "final_soc_method": "--final-soc",
}
"""The command-line option of each field ``hevmpc dp`` can set, for error messages."""


def with_overrides(settings: DpSettings, **changes: object) -> DpSettings:
    """A copy with the given fields changed (None: unchanged), validated like the file; a bad
    value raises InputError naming the option (``CLI_OPTIONS``) or the field."""
    data = settings.model_dump()
    data.update({k: v for k, v in changes.items() if v is not None})
    try:
        return DpSettings.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = str(first["loc"][0]) if first["loc"] else ""
        if key in CLI_OPTIONS:
            raise InputError(f"{CLI_OPTIONS[key]} {data[key]!r}: {first['msg']}") from None
        raise InputError(describe_error(exc)) from None
