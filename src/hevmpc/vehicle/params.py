"""Validated vehicle parameters.

The numbers live in one TOML file (``default_vehicle.toml`` beside this module) with units in
every key and the source of every figure beside it. This module only describes their shape and
checks it: an unknown or misspelt key, a missing one, or a table of the wrong size is an error
that names the key.
"""

from __future__ import annotations

import itertools
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from hevmpc.settings_io import read_settings_text, validate_toml

DEFAULT_VEHICLE_FILE = "default_vehicle.toml"


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _increasing(name: str, values: list[float]) -> None:
    if any(b <= a for a, b in itertools.pairwise(values)):
        raise ValueError(f"{name} must be strictly increasing")


class Chassis(_Frozen):
    mass_kg: float
    """Test mass of the vehicle with driver."""
    rotating_mass_factor: float
    """Factor on mass for the inertia of rotating parts during acceleration."""
    drag_coefficient: float
    frontal_area_m2: float
    rolling_resistance_coefficient: float
    wheel_radius_m: float
    air_density_kgpm3: float
    gravity_mps2: float


class Driveline(_Frozen):
    overall_gear_ratios: list[float]
    """Gearbox times final drive ratio, gear 1 first."""
    upshift_speeds_kph: list[float]
    """Gear k is engaged from ``upshift_speeds_kph[k-1]`` upward."""
    efficiency: float
    """Wheel-to-shaft efficiency, applied in the direction of the power flow."""

    @model_validator(mode="after")
    def _check(self) -> Driveline:
        if len(self.upshift_speeds_kph) != len(self.overall_gear_ratios):
            raise ValueError("upshift_speeds_kph needs one entry per gear")
        _increasing("upshift_speeds_kph", self.upshift_speeds_kph)
        if not 0 < self.efficiency <= 1:
            raise ValueError("efficiency must be in (0, 1]")
        return self


class Engine(_Frozen):
    idle_speed_rpm: float
    map_speed_rpm: list[float]
    map_torque_nm: list[float]
    fuel_map_ugpj: list[list[float]]
    """Brake-specific fuel use, rows by torque, columns by speed."""
    max_torque_nm: list[float]
    """Full-load torque at ``map_speed_rpm``."""
    fuel_density_kgpl: float
    lower_heating_value_jpkg: float

    @model_validator(mode="after")
    def _check(self) -> Engine:
        _increasing("engine.map_speed_rpm", self.map_speed_rpm)
        _increasing("engine.map_torque_nm", self.map_torque_nm)
        shape = np.shape(self.fuel_map_ugpj)
        if shape != (len(self.map_torque_nm), len(self.map_speed_rpm)):
            raise ValueError(f"engine.fuel_map_ugpj has shape {shape}, expected (torques, speeds)")
        if len(self.max_torque_nm) != len(self.map_speed_rpm):
            raise ValueError("engine.max_torque_nm needs one entry per map speed")
        return self


class Motor(_Frozen):
    map_speed_rpm: list[float]
    map_torque_nm: list[float]
    efficiency_map_pct: list[list[float]]
    """Motor and inverter efficiency in percent, rows by speed, columns by torque."""
    max_motor_torque_nm: list[float]
    max_generator_torque_nm: list[float]
    """Magnitude of the generating torque limit at ``map_speed_rpm``."""

    @model_validator(mode="after")
    def _check(self) -> Motor:
        _increasing("motor.map_speed_rpm", self.map_speed_rpm)
        _increasing("motor.map_torque_nm", self.map_torque_nm)
        shape = np.shape(self.efficiency_map_pct)
        if shape != (len(self.map_speed_rpm), len(self.map_torque_nm)):
            raise ValueError(f"motor.efficiency_map_pct has shape {shape}, expected (speeds, torques)")
        if 0.0 not in self.map_torque_nm:
            raise ValueError("motor.map_torque_nm must contain 0")
        eff = np.asarray(self.efficiency_map_pct)
        if np.any(eff <= 0) or np.any(eff > 100):
            raise ValueError("motor.efficiency_map_pct values must be in (0, 100]")
        for key in ("max_motor_torque_nm", "max_generator_torque_nm"):
            if len(getattr(self, key)) != len(self.map_speed_rpm):
                raise ValueError(f"motor.{key} needs one entry per map speed")
        return self


class Battery(_Frozen):
    soc_table: list[float]
    open_circuit_voltage_v: list[float]
    resistance_discharge_ohm: list[float]
    resistance_charge_ohm: list[float]
    capacity_as: float
    power_limit_w: float
    """Symmetric limit on battery terminal power, charging and discharging."""
    soc_lower: float
    soc_upper: float
    soc_reference: float
    """Charge-sustaining target (paper: SOC_ref = initial SOC)."""

    @model_validator(mode="after")
    def _check(self) -> Battery:
        _increasing("battery.soc_table", self.soc_table)
        for key in ("open_circuit_voltage_v", "resistance_discharge_ohm", "resistance_charge_ohm"):
            if len(getattr(self, key)) != len(self.soc_table):
                raise ValueError(f"battery.{key} needs one entry per soc_table point")
        if not 0 <= self.soc_lower < self.soc_reference < self.soc_upper <= 1:
            raise ValueError("battery needs 0 <= soc_lower < soc_reference < soc_upper <= 1")
        return self

    @property
    def energy_kwh(self) -> float:
        """Usable chemical energy of the full pack, integral of Vc over SOC times capacity."""
        soc = np.linspace(0.0, 1.0, 201)
        voc = np.interp(soc, self.soc_table, self.open_circuit_voltage_v)
        return float(np.trapezoid(voc, soc) * self.capacity_as / 3.6e6)


class ControlModelSettings(_Frozen):
    open_circuit_voltage_poly_degree: int
    resistance_poly_degree: int
    fit_soc_range: tuple[float, float]


class Economics(_Frozen):
    fuel_price_usd_per_kg: float
    electricity_price_usd_per_kwh: float
    soc_correction_efficiency: float
    """Engine-to-battery efficiency at which a SOC change is charged back as fuel."""


class VehicleParams(_Frozen):
    name: str
    description: str
    sample_time_s: float
    chassis: Chassis
    driveline: Driveline
    engine: Engine
    motor: Motor
    battery: Battery
    control_model: ControlModelSettings
    economics: Economics

    @field_validator("sample_time_s")
    @classmethod
    def _positive(cls, value: float) -> float:
        if value <= 0:
            raise ValueError("must be positive")
        return value


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    """Read and validate a vehicle file; ``None`` gives the default vehicle."""
    if path is None:
        text = resources.files("hevmpc.vehicle").joinpath(DEFAULT_VEHICLE_FILE).read_text()
        return validate_toml(VehicleParams, text, DEFAULT_VEHICLE_FILE)
    return validate_toml(VehicleParams, read_settings_text(path, "vehicle file"), str(path))
