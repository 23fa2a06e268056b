"""The report's figures, after the paper's: one function a figure, each writing one PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hevmpc.vehicle.vehicle import Vehicle

STRATEGY_COLOURS = {
    "rule": "tab:gray",
    "ecms": "tab:green",
    "aecms": "tab:olive",
    "nmpc": "tab:blue",
    "dnn": "tab:red",
    "dp": "black",
}
_DPI = 110


def _colour(strategy: str) -> str:
    return STRATEGY_COLOURS.get(strategy, "tab:purple")


def drive_detail(traces: dict[str, pd.DataFrame], title: str, path: Path) -> None:
    """Paper Figs. 4 and 7: speed, SOC, cumulative fuel and split over time, strategies overlaid."""
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    first = next(iter(traces.values()))
    axes[0].plot(first["time_s"], first["speed_mps"] * 3.6, color="black", lw=0.8)
    axes[0].set_ylabel("speed (km/h)")
    for strategy, t in traces.items():
        c = _colour(strategy)
        soc = np.concatenate([t["soc"].to_numpy(), t["soc_next"].to_numpy()[-1:]])
        time = np.concatenate([t["time_s"].to_numpy(), t["time_s"].to_numpy()[-1:] + 1.0])
        axes[1].plot(time, soc, color=c, lw=1.0, label=strategy)
        axes[2].plot(t["time_s"], np.cumsum(t["fuel_rate_gps"]) / 1000.0, color=c, lw=1.0, label=strategy)
        drive = t["demand_torque_nm"] > 0
        axes[3].plot(t["time_s"][drive], t["u"][drive], ".", ms=1.5, color=c, label=strategy)
    axes[1].set_ylabel("SOC (-)")
    axes[2].set_ylabel("cumulative fuel (kg)")
    axes[3].set_ylabel("split u (-)")
    axes[3].set_xlabel("time (s)")
    axes[1].legend(loc="best", fontsize=8, ncol=len(traces))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)


def engine_operating_points(
    traces: dict[str, pd.DataFrame], vehicle: Vehicle, title: str, path: Path
) -> None:
    """Paper Figs. 5 and 8: engine operating points on the fuel-rate map."""
    engine = vehicle.engine
    speeds = np.linspace(engine.speed_radps[0], engine.speed_radps[-1], 80)
    torques = np.linspace(0, engine.max_torque_at_speed_nm.max(), 60)
    ss, tt = np.meshgrid(speeds, torques)
    rate = engine.fuel_rate(tt, ss)
    rate = np.where(tt <= engine.max_torque(ss), rate, np.nan)
    n = len(traces)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.8), sharey=True, squeeze=False)
    for ax, (strategy, t) in zip(axes[0], traces.items(), strict=True):
        cs = ax.contour(ss * 30 / np.pi, tt, rate, levels=12, cmap="viridis", linewidths=0.7)
        ax.clabel(cs, fontsize=6, fmt="%.1f")
        on = t["engine_torque_nm"] > 0
        ax.plot(
            t["engine_speed_radps"][on] * 30 / np.pi,
            t["engine_torque_nm"][on],
            ".",
            ms=2,
            color=_colour(strategy),
        )
        ax.plot(engine.speed_radps * 30 / np.pi, engine.max_torque_at_speed_nm, "k-", lw=1)
        ax.set_title(f"{strategy} (fuel rate contours, g/s)", fontsize=9)
        ax.set_xlabel("engine speed (rpm)")
    axes[0][0].set_ylabel("engine torque (Nm)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)


def fuel_rate_boxplot(rates: dict[tuple[str, str], np.ndarray], path: Path) -> None:
    """Paper Fig. 9: distribution of fuel-rate operating points per strategy and drive set."""
    keys = sorted(rates, key=lambda k: (k[0], k[1]))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(keys)), 4))
    ax.boxplot([rates[k] for k in keys], showfliers=False)
    ax.set_xticks(range(1, len(keys) + 1), [f"{s}\n{st}" for s, st in keys], fontsize=8)
    ax.set_ylabel("fuel rate while driving (g/s)")
    ax.set_title("Fuel-rate operating points by drive set and strategy")
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)


def fuel_vs_final_soc(
    front_soc: np.ndarray,
    front_fuel_kg: np.ndarray,
    runs: list[tuple[str, float, float]],
    title: str,
    path: Path,
) -> None:
    """Fuel against final SOC: the DP front (the optimum to each final SOC) as a line, every
    run as a labelled point. A point's height above the line at its own SOC is its fair gap."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(front_soc, front_fuel_kg * 1000.0, "k-", lw=1.2, label="DP front (final SOC held)")
    for label, soc_final, fuel_kg in runs:
        strategy = label.split(" ")[0]
        marker = "o" if label == strategy else "x"
        ax.plot(soc_final, fuel_kg * 1000.0, marker, color=_colour(strategy), ms=6)
        ax.annotate(
            label, (soc_final, fuel_kg * 1000.0), fontsize=7, xytext=(4, 3), textcoords="offset points"
        )
    ax.set_xlabel("final SOC (-)")
    ax.set_ylabel("fuel (g)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)


FORECAST_COLOURS = {
    "constant": "tab:gray",
    "decay": "tab:green",
    "markov": "tab:blue",
    "markov, sampled": "tab:cyan",
    "nn": "tab:red",
}


def forecast_rmse(rmse_mps: dict[str, dict[str, list[float]]], title: str, path: Path) -> None:
    """Forecast quality: speed RMSE by horizon step j, one panel a drive set (``rmse_mps[set][kind]``,
    element j of each list; j = 0 is exact and left out), one line a forecaster."""
    sets = list(rmse_mps)
    fig, axes = plt.subplots(1, len(sets), figsize=(4.2 * len(sets), 3.8), sharey=True, squeeze=False)
    for ax, drive_set in zip(axes[0], sets, strict=True):
        for kind, values in rmse_mps[drive_set].items():
            steps = np.arange(1, len(values))
            colour = FORECAST_COLOURS.get(kind, "tab:purple")
            ax.plot(steps, values[1:], "o-", ms=3, lw=1.2, color=colour, label=kind)
        ax.set_title(drive_set, fontsize=10)
        ax.set_xlabel("horizon step j (s ahead)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("speed RMSE (m/s)")
    axes[0][0].legend(loc="upper left", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
