"""Figures like the paper's Fig. 3: the cost-to-go over SOC and time, and lambda_avg with its fits.

Drawn on a bare ``matplotlib.figure.Figure`` with the Agg canvas: no pyplot, no global backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from hevmpc.dp.lambda_fit import LambdaFit, LambdaProfile
from hevmpc.dp.solver import DpResult

_DPI = 120


def _save(fig: Figure, path: str | Path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)


def plot_cost_to_go(result: DpResult, path: str | Path) -> None:
    """J(SOC, t) as a map (blank where infeasible), with the optimal SOC and the boundary line."""
    fig = Figure(figsize=(8.0, 4.5), layout="constrained")
    ax = fig.add_subplot()
    j = np.where(np.isfinite(result.cost_to_go_g), result.cost_to_go_g, np.nan)
    t = result.time_s
    s = result.soc_grid
    image = ax.imshow(
        j.T,
        origin="lower",
        aspect="auto",
        extent=(float(t[0]), float(t[-1]), float(s[0]), float(s[-1])),
        cmap="viridis",
        interpolation="nearest",
    )
    fig.colorbar(image, ax=ax, label="cost-to-go J (g fuel)")
    ax.plot(t, result.soc, color="white", lw=1.2, label="optimal SOC")
    ax.plot(
        t,
        np.clip(result.boundary_soc, s[0], s[-1]),
        color="red",
        lw=0.8,
        ls="--",
        label="lowest feasible SOC",
    )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("SOC")
    ax.set_title(f"DP cost-to-go, {result.cycle_name} ({result.settings.model} model)")
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, path)


def plot_lambda(
    profile: LambdaProfile, fits: dict[str, LambdaFit], default_form: str, path: str | Path
) -> None:
    """Time-averaged dJ/dSOC (Eq. 6) against SOC and the fitted forms (Eq. 7 and the richer one)."""
    fig = Figure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    ok = np.isfinite(profile.lambda_avg)
    ax.plot(profile.soc[ok], profile.lambda_avg[ok], ".", ms=3, color="black", label="DP, time average")
    soc = np.linspace(profile.soc[0], profile.soc[-1], 200)
    for form, fit in fits.items():
        f = fit.factor
        style = "-" if form == default_form else "--"
        label = f"{form} (rms {f.residual_rms:.3g})" + (" [default]" if form == default_form else "")
        ax.plot(soc, f(soc), style, lw=1.5, label=label)
    ax.axvline(next(iter(fits.values())).factor.soc_ref, color="grey", lw=0.6)
    ax.set_xlabel("SOC")
    ax.set_ylabel("lambda = dJ/dSOC (g per unit SOC)")
    ax.set_title("Equivalence factor from the DP cost-to-go")
    ax.legend(fontsize=8)
    _save(fig, path)
