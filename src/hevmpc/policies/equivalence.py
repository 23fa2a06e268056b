"""The equivalence factor lambda(SOC) and its file, ``lambda.json`` (SPEC: ``hevmpc dp``).

Convention, as in the paper: lambda = dJ/dSOC, the slope of the DP cost-to-go in grams of fuel
per unit SOC. It is negative (more charge, less fuel to come), and the NMPC's stage cost is
fuel [g] + lambda * (SOC(k+1) - SOC(k)), so discharging costs fuel.

Forms (``form``):
- ``quadratic``: the paper's Eq. 7, lambda0 + ka (SOC - SOC_ref)^2;
- ``quadratic_linear``: lambda0 + kb (SOC - SOC_ref) + ka (SOC - SOC_ref)^2, which can value
  charge below SOC_ref differently from charge above it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from hevmpc.errors import InputError

LambdaForm = Literal["quadratic", "quadratic_linear"]
FORMS: tuple[str, ...] = ("quadratic", "quadratic_linear")


@dataclass(frozen=True)
class EquivalenceFactor:
    """lambda(SOC) in one of the two forms, in g of fuel per unit SOC, and where it comes from."""

    form: LambdaForm
    lambda0: float
    """g per unit SOC at SOC_ref (negative)."""
    ka: float
    """g per unit SOC^3: curvature."""
    soc_ref: float
    kb: float = 0.0
    """g per unit SOC^2: slope (``quadratic_linear`` only)."""
    residual_rms: float = 0.0
    """RMS residual of the fit against the time-averaged DP lambda, g per unit SOC."""
    source: dict[str, Any] = field(default_factory=dict)
    """Where the fit comes from: cycle, grid, code version."""

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"unknown lambda form {self.form!r} (known: {', '.join(FORMS)})")
        if self.form == "quadratic" and self.kb != 0.0:
            raise ValueError("the quadratic form has no linear term kb")

    def __call__(self, soc: Any) -> Any:
        """lambda(SOC); works on floats, NumPy arrays and CasADi symbols."""
        d = soc - self.soc_ref
        return self.lambda0 + self.kb * d + self.ka * d * d

    def to_json(self, path: str | Path) -> None:
        """Write this factor as a lambda file (``lambda.json``)."""
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def from_json(cls, path: str | Path) -> EquivalenceFactor:
        """Read a lambda file; a malformed one raises ``InputError`` naming the file and the key."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise InputError(f"{path}: cannot read lambda file ({exc.strerror})") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
        if not isinstance(data, dict):
            raise InputError(f"{path}: expected a JSON object")
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"{path}: unknown key {unknown[0]!r}")
        for key in ("form", "lambda0", "ka", "soc_ref"):
            if key not in data:
                raise InputError(f"{path}: missing key {key!r}")
        for key in ("lambda0", "ka", "kb", "soc_ref", "residual_rms"):
            if key in data and not isinstance(data[key], int | float):
                raise InputError(f"{path}: {key} must be a number")
        try:
            return cls(**data)
        except ValueError as exc:
            raise InputError(f"{path}: {exc}") from None
