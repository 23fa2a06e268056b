"""The drive set's figure (paper Fig. 2): speed against distance, the trained mean with a
+-1.5 sigma band, and the untrained drives over it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hevmpc.cycles.route.statistics import BAND_SIGMA, distance_grid, speed_by_distance, trained_band

if TYPE_CHECKING:
    from hevmpc.cycles.route.drives import DriveSet

FIGURE_SIZE_IN = (9.0, 4.5)
FIGURE_DPI = 120


def plot_drives(drive_set: DriveSet, path: str | Path) -> Path:
    """Write the figure as a PNG (matplotlib's Agg back end, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trained, untrained = drive_set.trained, drive_set.untrained
    route = drive_set.route
    fig, ax = plt.subplots(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI)
    try:
        for pos in route.signal_positions_m:
            ax.axvline(pos / 1000.0, color="0.85", linewidth=0.8, zorder=0)
        if trained:
            length = float(np.mean([c.distance_km * 1000.0 for c in trained]))
            grid = distance_grid(length)
            mean, sd = trained_band(trained, grid, length)
            km = grid / 1000.0
            for c in trained:
                ax.plot(km, speed_by_distance(c, grid, length) * 3.6, color="0.6", linewidth=0.5, alpha=0.6)
            lower = np.maximum(mean - BAND_SIGMA * sd, 0.0) * 3.6
            ax.fill_between(
                km,
                lower,
                (mean + BAND_SIGMA * sd) * 3.6,
                color="tab:blue",
                alpha=0.25,
                linewidth=0,
                label=f"trained mean ±{BAND_SIGMA:g}σ ({len(trained)} drives)",
            )
            ax.plot(km, mean * 3.6, color="tab:blue", linewidth=1.5, label="trained mean")
        colors = ("tab:red", "tab:orange", "tab:green", "tab:purple", "tab:brown")
        for j, c in enumerate(untrained):
            s = np.linspace(0.0, c.distance_km * 1000.0, max(int(c.distance_km * 200), 2))
            scenario = c.metadata.get("scenario", "")
            ax.plot(
                s / 1000.0,
                speed_by_distance(c, s) * 3.6,
                color=colors[j % len(colors)],
                linewidth=1.0,
                label=f"untrained {j + 1} ({scenario})" if scenario else f"untrained {j + 1}",
            )
        ax.set_xlabel("distance (km)")
        ax.set_ylabel("speed (km/h)")
        ax.set_title(f"{route.name}: {len(drive_set.drives)} SUMO drives, seed {drive_set.seed}")
        ax.set_xlim(0.0, route.length_m / 1000.0)
        ax.set_ylim(bottom=0.0)
        ax.grid(True, axis="y", color="0.9")
        ax.legend(loc="upper left", fontsize=7, ncol=2, framealpha=0.9)
        fig.tight_layout()
        fig.savefig(path, format="png", metadata={"Software": None})
    finally:
        plt.close(fig)
    return Path(path)
