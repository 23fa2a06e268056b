"""Figures and a short report beside a sweep's results.

- ``fuel_vs_<parameter>.png`` for every swept parameter: SOC-corrected fuel (top) and, with the DP
  reference, the gap to the DP at equal final SOC (bottom) against the parameter, one panel per
  cycle, one line per strategy (and operation mode, when it is swept); the other swept
  parameters held at the base vehicle's value (or the nearest swept one).
- ``pareto_fuel_battery.png``: fuel summed over the cycles against battery energy (kWh), every
  variant a point, the Pareto front (no other variant has less fuel with no more energy) drawn.
- ``report.md``: the sweep's size, the best variant of each strategy and the figures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hevmpc.sweep.config import SCALE_PREFIX

FUEL = "fuel_kg_soc_corrected"
GAP = "vs_dp_eq_pct"
ENERGY = "vehicle.battery_energy_kwh"
MODE = "operation.mode"


def _numeric(frame: pd.DataFrame, column: str) -> bool:
    return bool(pd.api.types.is_numeric_dtype(frame[column]))


def swept(frame: pd.DataFrame, parameters: list[str]) -> list[str]:
    """The parameters that take more than one value."""
    return [p for p in parameters if frame[p].nunique() > 1]


def _base_slice(frame: pd.DataFrame, keep: str, parameters: list[str], base: dict[str, Any]) -> pd.DataFrame:
    """Rows whose other numeric parameters sit at the base value (or the swept value nearest it)."""
    rows = frame
    for p in parameters:
        if p in (keep, MODE) or not _numeric(frame, p):
            continue
        values = np.unique(rows[p].to_numpy(dtype=float))
        target = 1.0 if p.startswith(SCALE_PREFIX) else float(base.get(p, values[0]))
        nearest = values[np.argmin(np.abs(values - target))]
        rows = rows[np.isclose(rows[p].to_numpy(dtype=float), nearest)]
    return rows


def pareto_front(energy: np.ndarray, fuel: np.ndarray) -> np.ndarray:
    """Indices of the points no other point beats on both (less or equal energy and fuel, one
    strictly), by increasing energy."""
    order = np.lexsort((fuel, energy))
    front, best = [], np.inf
    for i in order:
        if fuel[i] < best:
            front.append(i)
            best = fuel[i]
    return np.asarray(front, dtype=int)


def write_figures(
    frame: pd.DataFrame, parameters: list[str], base: dict[str, Any], folder: Path
) -> list[str]:
    """Draw the sweep's figures into ``folder``; their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    cycles = list(dict.fromkeys(frame["cycle"]))
    strategies = list(dict.fromkeys(frame["strategy"]))
    modes = list(dict.fromkeys(frame[MODE])) if MODE in frame else [None]
    has_gap = GAP in frame and frame[GAP].notna().any()
    for p in swept(frame, parameters):
        if p == MODE or not _numeric(frame, p):
            continue
        rows = _base_slice(frame, p, parameters, base)
        n_rows = 2 if has_gap else 1
        fig, axes = plt.subplots(
            n_rows, len(cycles), figsize=(4.2 * len(cycles), 3.2 * n_rows), squeeze=False
        )
        for j, cycle in enumerate(cycles):
            for s in strategies:
                for m, style in zip(modes, ("-", "--", ":", "-."), strict=False):
                    sel = rows[(rows["cycle"] == cycle) & (rows["strategy"] == s)]
                    if m is not None:
                        sel = sel[sel[MODE] == m]
                    sel = sel.sort_values(p)
                    if sel.empty:
                        continue
                    label = s if len(modes) == 1 else f"{s} ({m})"
                    axes[0, j].plot(sel[p], sel[FUEL], style, marker="o", label=label)
                    if has_gap and s != "dp":
                        axes[1, j].plot(sel[p], sel[GAP], style, marker="o", label=label)
            axes[0, j].set_title(cycle)
            axes[0, j].set_ylabel("SOC-corrected fuel (kg)")
            axes[-1, j].set_xlabel(p)
            if has_gap:
                axes[1, j].set_ylabel("vs DP at equal final SOC (%)")
                axes[1, j].axhline(0.0, color="0.6", lw=0.8)
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        name = f"fuel_vs_{p.replace('.', '_')}.png"
        fig.savefig(folder / name, dpi=110)
        plt.close(fig)
        names.append(name)
    if ENERGY in frame:
        totals = frame.groupby(["variant", "strategy"], sort=False).agg(
            energy=(ENERGY, "first"),
            fuel=(FUEL, "sum"),
            **({"mode": (MODE, "first")} if MODE in frame else {}),
        )
        counts = frame.groupby(["variant", "strategy"], sort=False)["cycle"].nunique().to_numpy()
        totals = totals[counts == len(cycles)].reset_index()  # sums over every cycle only
        fig, axes = plt.subplots(1, len(strategies), figsize=(4.2 * len(strategies), 3.4), squeeze=False)
        for j, s in enumerate(strategies):
            ax = axes[0, j]
            for m, marker in zip(modes, ("o", "s", "^", "v"), strict=False):
                sel = totals[totals["strategy"] == s]
                if m is not None:
                    sel = sel[sel["mode"] == m]
                if sel.empty:
                    continue
                energy, fuel = sel["energy"].to_numpy(float), sel["fuel"].to_numpy(float)
                front = pareto_front(energy, fuel)
                label = "" if m is None else f" ({m})"
                ax.scatter(energy, fuel, marker=marker, alpha=0.5, label=f"variants{label}")
                ax.plot(energy[front], fuel[front], "-", marker=marker, label=f"Pareto front{label}")
            ax.set_title(s)
            ax.set_xlabel("battery energy (kWh)")
            ax.set_ylabel(f"SOC-corrected fuel, {len(cycles)} cycle(s) (kg)")
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(folder / "pareto_fuel_battery.png", dpi=110)
        plt.close(fig)
        names.append("pareto_fuel_battery.png")
    return names


def _table(frame: pd.DataFrame) -> str:
    lines = ["| " + " | ".join(frame.columns) + " |", "|" + " --- |" * len(frame.columns)]
    for _, r in frame.iterrows():
        cells = [f"{v:.6g}" if isinstance(v, float) else str(v) for v in r]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_text(frame: pd.DataFrame, parameters: list[str], figures: list[str], title: str) -> str:
    """A short markdown report of a sweep's results."""
    n_variants = frame["variant"].nunique()
    cycles = list(dict.fromkeys(frame["cycle"]))
    strategies = list(dict.fromkeys(frame["strategy"]))
    lines = [
        f"# Sweep: {title}",
        "",
        f"{n_variants} variants x {len(cycles)} cycles ({', '.join(cycles)}) x {len(strategies)} "
        f"strategies ({', '.join(strategies)}) = {len(frame)} runs. Fuel is SOC-corrected "
        f"(`{FUEL}`), summed over the cycles.",
        "",
    ]
    totals = frame.groupby(["variant", "strategy"], sort=False)[FUEL].sum().unstack("strategy")
    params = frame.groupby("variant", sort=False)[parameters].first() if parameters else None
    table = totals if params is None else params.join(totals)
    lines += ["## Fuel of every variant (kg)", "", _table(table.reset_index()), ""]
    lines += ["## Best variant of each strategy", ""]
    for s in strategies:
        best = totals[s].idxmin()
        described = (
            ", ".join(f"{p} = {params.loc[best, p]}" for p in parameters) if params is not None else ""
        )
        lines.append(f"- {s}: variant {best} ({described}): {totals.loc[best, s]:.4f} kg")
    if GAP in frame and frame[GAP].notna().any():
        gaps = (
            frame[frame["strategy"] != "dp"]
            .groupby("strategy", sort=False)[GAP]
            .agg(["min", "median", "max"])
        )
        lines += ["", "## Gap to the DP at equal final SOC (%)", "", _table(gaps.reset_index())]
    lines += ["", "## Figures", ""] + [f"![{f}](figures/{f})" for f in figures]
    return "\n".join(lines) + "\n"


def write_report(
    out: Path, frame: pd.DataFrame, parameters: list[str], base: dict[str, Any], title: str
) -> Path:
    """Figures into ``out/figures`` (replaced whole) and ``out/report.md``, both atomically."""
    from hevmpc.outputs import atomic_output_dir, write_text_atomic

    with atomic_output_dir(out / "figures", force=True) as tmp:
        figures = write_figures(frame, parameters, base, tmp)
    return write_text_atomic(out / "report.md", report_text(frame, parameters, figures, title))
