"""The equivalence factor from the DP cost-to-go (paper Eqs. 5-7).

lambda'_t(SOC) = dJ_t/dSOC is taken by central differences on the SOC grid at every step
t = 0 .. n-1 (the final cost is the penalty, not a cost-to-go, and is left out), and averaged
over time per SOC (Eq. 6), counting only the steps where J is finite at the point and its
neighbours. Where that is true on fewer than ``lambda_min_valid_fraction`` of the steps (next to
the lower feasibility boundary) the average is left out of the fit.

Two forms are fitted by least squares over ``lambda_fit_soc_range``:

- ``quadratic``: the paper's Eq. 7, lambda0 + ka (SOC - SOC_ref)^2, symmetric about SOC_ref;
- ``quadratic_linear``: lambda0 + kb (SOC - SOC_ref) + ka (SOC - SOC_ref)^2.

The sign convention is the paper's: lambda = dJ/dSOC in g of fuel per unit SOC, negative.

The paper's recipe (one DP on the route's averaged drive, the slope averaged over time and SOC)
does not give a charge-sustaining NMPC: the averaged drive brakes far less than the real ones, and
the fit misses its own profile at SOC_ref. ``costate_factor`` is the charge-sustaining source the
study uses by default: along each trained drive's DP optimum (final SOC held at SOC_ref) the
co-state dJ_k/dSOC at the optimal SOC is nearly constant (Pontryagin: it is the optimal
equivalence factor of that drive); lambda0 is its median over the trained drives, and a linear
restoring slope ``kb`` (``lambda_restoring_slope_g``) makes charge dearer below SOC_ref and cheaper
above it, which the short horizon needs to hold SOC_ref (docs/dp.md, "Equivalence factor").
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.dp.model import FloatArray
from hevmpc.dp.solver import DpResult
from hevmpc.policies.equivalence import FORMS, EquivalenceFactor, LambdaForm


@dataclass(frozen=True)
class LambdaProfile:
    """Time-averaged dJ/dSOC on the SOC grid (Eq. 6)."""

    soc: FloatArray
    lambda_avg: FloatArray
    """g per unit SOC; NaN where too few steps have a finite slope."""
    valid_fraction: FloatArray
    """Share of the steps with a finite slope at each SOC."""


@dataclass(frozen=True)
class LambdaFit:
    """One fitted form with its fit: largest absolute residual (g per unit SOC), R^2, SOC points used."""

    factor: EquivalenceFactor
    residual_max_abs: float
    r2: float
    points: int


def lambda_profile(result: DpResult, min_valid_fraction: float | None = None) -> LambdaProfile:
    """lambda'_t = dJ_t/dSOC (Eq. 5) averaged over t (Eq. 6)."""
    threshold = (
        result.settings.lambda_min_valid_fraction if min_valid_fraction is None else min_valid_fraction
    )
    j = result.cost_to_go_g[:-1]
    j = np.where(np.isfinite(j), j, np.nan)
    slope = np.gradient(j, result.soc_grid, axis=1)
    valid = np.isfinite(slope)
    count = valid.sum(axis=0)
    fraction = count / max(len(j), 1)
    total = np.where(valid, slope, 0.0).sum(axis=0)
    average = np.full(len(result.soc_grid), np.nan)
    enough = (fraction >= threshold) & (count > 0)
    average[enough] = total[enough] / count[enough]
    return LambdaProfile(result.soc_grid, average, fraction)


def costate_along(result: DpResult) -> FloatArray:
    """dJ_k/dSOC at the optimum's SOC of each step (NaN where J is not finite around it)."""
    j = np.where(np.isfinite(result.cost_to_go_g[:-1]), result.cost_to_go_g[:-1], np.nan)
    slope = np.gradient(j, result.soc_grid, axis=1)
    grid = result.soc_grid
    out = np.full(result.n_steps, np.nan)
    for k in range(result.n_steps):
        row = slope[k]
        finite = np.isfinite(row)
        if finite.sum() >= 2 and grid[finite][0] <= result.soc[k] <= grid[finite][-1]:
            out[k] = float(np.interp(result.soc[k], grid[finite], row[finite]))
    return out


def costate_factor(
    costates_by_drive: dict[str, float], restoring_slope: float, soc_ref: float, source: dict[str, Any]
) -> EquivalenceFactor:
    """lambda(SOC) = median co-state + ``restoring_slope`` (SOC - SOC_ref): ``quadratic_linear``
    with ka = 0; ``residual_rms`` is the co-states' spread about the median."""
    values = np.array(list(costates_by_drive.values()), dtype=float)
    if values.size == 0 or not np.isfinite(values).all():
        raise ValueError("no finite co-state: cannot make a charge-sustaining lambda")
    lambda0 = float(np.median(values))
    return EquivalenceFactor(
        form="quadratic_linear",
        lambda0=lambda0,
        ka=0.0,
        soc_ref=float(soc_ref),
        kb=float(restoring_slope),
        residual_rms=float(np.sqrt(np.mean((values - lambda0) ** 2))),
        source={
            "method": "costate",
            "costate_median_by_drive": {k: float(v) for k, v in costates_by_drive.items()},
            "restoring_slope_g": float(restoring_slope),
            **source,
        },
    )


def _design(d: FloatArray, form: LambdaForm) -> FloatArray:
    if form == "quadratic":
        return np.stack([np.ones_like(d), d * d], axis=1)
    return np.stack([np.ones_like(d), d, d * d], axis=1)


def fit_lambda(
    profile: LambdaProfile,
    form: LambdaForm,
    soc_ref: float,
    soc_range: tuple[float, float],
    source: dict[str, Any] | None = None,
) -> LambdaFit:
    """Least-squares fit of one form to the time-averaged lambda over ``soc_range``."""
    lo, hi = soc_range
    use = np.isfinite(profile.lambda_avg) & (profile.soc >= lo - 1e-12) & (profile.soc <= hi + 1e-12)
    points = int(use.sum())
    needed = 2 if form == "quadratic" else 3
    if points < needed:
        raise ValueError(f"only {points} SOC points with a finite lambda in [{lo}, {hi}]: cannot fit {form}")
    d = profile.soc[use] - soc_ref
    data = profile.lambda_avg[use]
    design = _design(d, form)
    coefficients, *_ = np.linalg.lstsq(design, data, rcond=None)
    residual = design @ coefficients - data
    ss_tot = float(np.sum((data - data.mean()) ** 2))
    factor = EquivalenceFactor(
        form=form,
        lambda0=float(coefficients[0]),
        ka=float(coefficients[-1]),
        soc_ref=float(soc_ref),
        kb=float(coefficients[1]) if form == "quadratic_linear" else 0.0,
        residual_rms=float(np.sqrt(np.mean(residual**2))),
        source=dict(source or {}),
    )
    return LambdaFit(
        factor=factor,
        residual_max_abs=float(np.max(np.abs(residual))),
        r2=1.0 - float(np.sum(residual**2)) / ss_tot if ss_tot > 0 else 1.0,
        points=points,
    )


def fit_all(
    profile: LambdaProfile, soc_ref: float, soc_range: tuple[float, float], source: dict[str, Any]
) -> dict[str, LambdaFit]:
    """Both forms, each with the residuals of both in its ``source`` (lambda.json is self-contained)."""
    fits = {form: fit_lambda(profile, form, soc_ref, soc_range) for form in FORMS}  # type: ignore[arg-type]
    residuals = {
        form: {"residual_rms": f.factor.residual_rms, "residual_max_abs": f.residual_max_abs, "r2": f.r2}
        for form, f in fits.items()
    }
    out = {}
    for form, f in fits.items():
        src = {**source, "fit_soc_range": list(soc_range), "fit_points": f.points, "fits": residuals}
        out[form] = LambdaFit(
            EquivalenceFactor(**{**asdict(f.factor), "source": src}), f.residual_max_abs, f.r2, f.points
        )
    return out


def write_fits_json(
    path: str | Path, fits: dict[str, LambdaFit], profile: LambdaProfile, default: str
) -> None:
    """``lambda_fits.json``: every form's coefficients and residuals, and the averaged profile."""
    data = {
        "default_form": default,
        "fits": {
            form: {
                "lambda0": f.factor.lambda0,
                "kb": f.factor.kb,
                "ka": f.factor.ka,
                "soc_ref": f.factor.soc_ref,
                "residual_rms": f.factor.residual_rms,
                "residual_max_abs": f.residual_max_abs,
                "r2": f.r2,
                "points": f.points,
            }
            for form, f in fits.items()
        },
        "profile": {
            "soc": profile.soc.tolist(),
            "lambda_avg": [None if not np.isfinite(x) else float(x) for x in profile.lambda_avg],
            "valid_fraction": profile.valid_fraction.tolist(),
        },
        "unit": "g fuel per unit SOC (lambda = dJ/dSOC)",
    }
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
