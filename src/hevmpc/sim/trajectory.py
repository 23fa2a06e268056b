"""The result of a simulation: a trajectory that saves, loads, summarises and tabulates itself.

``trace.csv`` has one row per step: a cycle of N samples has N - 1 steps, so N - 1 rows (row k is
the step from sample k to k+1, at ``time_s`` of sample k). ``speed_mps`` is the step's mean speed
(the mean of its two samples), ``accel_mps2`` the forward difference. ``soc`` is the value at the
start of the step, so row k+1 follows from row k by the plant's Eq. 3 with that row's
``battery_power_w``, ``battery_voc_v`` and ``battery_r_ohm``. ``engine_on`` (0 or 1) is whether
the engine ran during the step, ``engine_start`` whether it started in it (its start fuel is in
that row's ``fuel_rate_gps``); the summary counts them as ``engine_starts`` and ``engine_on_s``.
Numbers are written in the shortest
form that reads back as the same double (``238.7``, not ``238.69999999999999``), so the identities
can be checked from the file alone.

Two figures make strategies that end at different SOC comparable (SPEC ``summary.json``):

- ``fuel_kg_soc_corrected``: fuel plus the fuel that would restore the battery's chemical energy
  change, C x integral of Vc over [SOC_final, SOC_initial], at the engine-to-battery efficiency
  ``economics.soc_correction_efficiency`` and the fuel's lower heating value (a credit when the
  battery ends fuller).
- ``cost_usd``: the paper's cost as PARAMS.md reads its Table II: fuel price x fuel + electricity
  price x E x (1 - SOC_final), the grid cost of refilling the pack; E is this vehicle's pack energy.

Whether a run sustains charge is judged as SAE J1711 does (SPEC "Fair comparison"): ``nec_pct`` =
100 x (battery energy change, C x integral of Vc over [SOC_initial, SOC_final]) / (fuel_kg x LHV),
and ``charge_sustaining`` = ``|nec_pct| <= 1``. The fair fuel comparison itself is against the DP
held to the run's own final SOC (``hevmpc.dp.reference``), not the SOC correction.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.vehicle.vehicle import Vehicle

TRACE_COLUMNS = (
    "time_s",
    "speed_mps",
    "accel_mps2",
    "grade_pct",
    "gear",
    "demand_torque_nm",
    "u_request",
    "u",
    "engine_torque_nm",
    "engine_speed_radps",
    "motor_torque_nm",
    "motor_speed_radps",
    "brake_torque_nm",
    "fuel_rate_gps",
    "battery_power_w",
    "battery_voc_v",
    "battery_r_ohm",
    "soc",
    "soc_next",
    "compute_us",
    "fallback",
    "override",
    "shortfall_nm",
    "violation",
    "engine_on",
    "engine_start",
)
FLAG_COLUMNS = ("fallback", "override", "violation", "engine_on", "engine_start")
J_PER_KWH = 3.6e6
_PERCENTILE = 99
_VOC_QUADRATURE_POINTS = 65
"""Trapezoid points for the integral of Vc over SOC (Vc is piecewise linear on a few breakpoints)."""
J1711_NEC_TOLERANCE_PCT = 1.0
"""SAE J1711 (2010), charge-sustaining test: net energy change within 1 % of the fuel energy."""


def battery_energy_change_j(vehicle: Vehicle, soc_initial: float, soc_final: float) -> float:
    """Chemical energy stored between two SOCs, C x integral of Vc dSOC (positive when charged)."""
    b = vehicle.battery
    grid = np.linspace(soc_initial, soc_final, _VOC_QUADRATURE_POINTS)
    return float(np.trapezoid(b.voc(grid), grid)) * b.capacity_as


def soc_correction_fuel_kg(vehicle: Vehicle, soc_initial: float, soc_final: float) -> float:
    """Fuel that restores the battery's chemical energy from ``soc_final`` to ``soc_initial``."""
    energy_j = battery_energy_change_j(vehicle, soc_final, soc_initial)
    e = vehicle.params.economics
    return energy_j / (vehicle.params.engine.lower_heating_value_jpkg * e.soc_correction_efficiency)


def net_energy_change_pct(vehicle: Vehicle, soc_initial: float, soc_final: float, fuel_kg: float) -> float:
    """SAE J1711 net energy change: 100 x battery energy change / fuel energy (inf without fuel,
    unless the battery is unchanged too)."""
    change_j = battery_energy_change_j(vehicle, soc_initial, soc_final)
    fuel_j = fuel_kg * vehicle.params.engine.lower_heating_value_jpkg
    if fuel_j > 0:
        return 100.0 * change_j / fuel_j
    return 0.0 if change_j == 0 else float(np.copysign(np.inf, change_j))


def is_charge_sustaining(nec_pct: float) -> bool:
    """SAE J1711's tolerance on the net energy change."""
    return abs(nec_pct) <= J1711_NEC_TOLERANCE_PCT


def _shortest(x: float) -> str:
    """The shortest text that reads back as ``x`` exactly (``repr``), integers without ``.0``."""
    text = repr(x)
    return text[:-2] if text.endswith(".0") else text


def compute_stats_us(compute_us: NDArray[np.float64]) -> dict[str, float]:
    """Min, mean, median, p99 and max of per-step compute times, us (all 0 when empty)."""
    if compute_us.size == 0:
        return {"min": 0.0, "mean": 0.0, "median": 0.0, "p99": 0.0, "max": 0.0}
    return {
        "min": float(np.min(compute_us)),
        "mean": float(np.mean(compute_us)),
        "median": float(np.median(compute_us)),
        "p99": float(np.percentile(compute_us, _PERCENTILE)),
        "max": float(np.max(compute_us)),
    }


@dataclass
class Trajectory:
    """One closed-loop run: the trace's columns (``TRACE_COLUMNS``), the vehicle, and what made it.
    ``summary()`` gives the ``summary.json`` keys; ``save``/``load`` the files; ``to_dataframe``."""

    strategy: str
    cycle: str
    columns: dict[str, NDArray[Any]]
    vehicle: Vehicle
    sample_time_s: float
    distance_km: float
    policy_settings: dict[str, object] = field(default_factory=dict)
    extra_summary: dict[str, Any] = field(default_factory=dict)
    """Keys added to ``summary()`` by the caller (the DP reference's ``dp_eq_fuel_kg``, ...)."""
    preview: str = "perfect"
    """The kind of preview the policy was given (SPEC "Preview")."""
    preview_rmse_mps: list[float] | None = None
    """For a forecast: the speed RMSE of each horizon element over the drive (element 0 is the
    current step, exact); None for the perfect preview."""

    @property
    def steps(self) -> int:
        """Steps in the trace."""
        return len(self.columns["time_s"])

    def __getitem__(self, name: str) -> NDArray[Any]:
        return self.columns[name]

    @property
    def soc_initial(self) -> float:
        """SOC at the start of the run."""
        return float(self.columns["soc"][0])

    @property
    def soc_final(self) -> float:
        """SOC at the end of the run."""
        return float(self.columns["soc_next"][-1])

    @property
    def fuel_kg(self) -> float:
        """Fuel over the run, kg."""
        return float(np.sum(self.columns["fuel_rate_gps"]) * self.sample_time_s / 1000.0)

    def summary(self) -> dict[str, Any]:
        """The run's figures, as keys for ``summary.json``."""
        p = self.vehicle.params
        fuel = self.fuel_kg
        soc_all = np.concatenate([self.columns["soc"], [self.soc_final]])
        fuel_l = fuel / p.engine.fuel_density_kgpl
        corrected = fuel + soc_correction_fuel_kg(self.vehicle, self.soc_initial, self.soc_final)
        nec = net_energy_change_pct(self.vehicle, self.soc_initial, self.soc_final, fuel)
        e = p.economics
        cost = e.fuel_price_usd_per_kg * fuel + e.electricity_price_usd_per_kwh * p.battery.energy_kwh * (
            1.0 - self.soc_final
        )
        summary = {
            "strategy": self.strategy,
            "cycle": self.cycle,
            "steps": self.steps,
            "duration_s": self.steps * self.sample_time_s,
            "distance_km": self.distance_km,
            "fuel_kg": fuel,
            "fuel_l_per_100km": fuel_l / self.distance_km * 100.0 if self.distance_km > 0 else 0.0,
            "soc_initial": self.soc_initial,
            "soc_final": self.soc_final,
            "soc_min": float(np.min(soc_all)),
            "soc_max": float(np.max(soc_all)),
            "fuel_kg_soc_corrected": corrected,
            "soc_correction": "fuel to restore C*int(Vc dSOC) at economics.soc_correction_efficiency",
            "nec_pct": nec if np.isfinite(nec) else None,
            "charge_sustaining": is_charge_sustaining(nec),
            "cost_usd": cost,
            "cost_method": "fuel_price*fuel_kg + electricity_price*E_kWh*(1 - soc_final)",
            "compute_us": compute_stats_us(self.columns["compute_us"]),
            "fallbacks": int(np.sum(self.columns["fallback"])),
            "constraint_violations": int(np.sum(self.columns["violation"])),
            "overrides": int(np.sum(self.columns["override"])),
            "preview": self.preview,
            **({"preview_rmse_mps": self.preview_rmse_mps} if self.preview_rmse_mps is not None else {}),
            **self._engine_summary(),
            "policy": self.policy_settings,
            "vehicle": {
                "name": p.name,
                "content_sha256": self.vehicle.content_hash,
                "mass_kg": p.chassis.mass_kg,
                "battery_capacity_as": p.battery.capacity_as,
                "battery_energy_kwh": p.battery.energy_kwh,
                "soc_lower": p.battery.soc_lower,
                "soc_upper": p.battery.soc_upper,
                "sample_time_s": p.sample_time_s,
            },
        }
        summary.update(self.extra_summary)
        return summary

    def _engine_summary(self) -> dict[str, Any]:
        """``engine_starts``, ``engine_on_s`` and the operation (SPEC "Vehicles"); a trace saved
        before the engine columns existed has neither figure (None)."""
        on, start = self.columns.get("engine_on"), self.columns.get("engine_start")
        km = self.distance_km
        starts = int(np.sum(start)) if start is not None else None
        return {
            "operation": self.vehicle.params.operation.mode,
            "engine_starts": starts,
            "engine_starts_per_km": starts / km if starts is not None and km > 0 else None,
            "engine_on_s": float(np.sum(on)) * self.sample_time_s if on is not None else None,
        }

    def to_dataframe(self):  # -> pandas.DataFrame
        """The trace's columns as a pandas DataFrame."""
        import pandas as pd

        return pd.DataFrame({name: self.columns[name] for name in TRACE_COLUMNS})

    def save(self, out_dir: str | Path) -> None:
        """Write ``trace.csv`` and ``summary.json`` into ``out_dir`` (created if missing)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "trace.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(TRACE_COLUMNS)
            cols = [self.columns[name] for name in TRACE_COLUMNS]
            for row in zip(*cols, strict=True):
                writer.writerow([_shortest(float(x)) for x in row])
        (out / "summary.json").write_text(json.dumps(self.summary(), indent=2) + "\n")

    @classmethod
    def load(cls, out_dir: str | Path, vehicle: Vehicle | None = None) -> Trajectory:
        """A run read back from ``save``'s files in ``out_dir`` (default vehicle if ``vehicle`` is None)."""
        out = Path(out_dir)
        summary = json.loads((out / "summary.json").read_text())
        with open(out / "trace.csv", newline="") as f:
            reader = csv.reader(f)
            header = next(reader)
            data = np.array([[float(x) for x in row] for row in reader])
        columns = {name: data[:, i] for i, name in enumerate(header)}
        for flag in FLAG_COLUMNS:
            if flag in columns:  # the engine columns are missing from older traces
                columns[flag] = columns[flag].astype(bool)
        return cls(
            strategy=summary["strategy"],
            cycle=summary["cycle"],
            columns=columns,
            vehicle=vehicle or Vehicle.default(),
            sample_time_s=summary["vehicle"]["sample_time_s"],
            distance_km=summary["distance_km"],
            policy_settings=summary.get("policy", {}),
            preview=summary.get("preview", "perfect"),
            preview_rmse_mps=summary.get("preview_rmse_mps"),
        )
