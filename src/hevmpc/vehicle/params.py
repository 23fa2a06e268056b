"""Validated vehicle parameters.

The numbers live in one TOML file (``default_vehicle.toml`` beside this module) with units in
every key and the source of every figure beside it. This module only describes their shape and
checks it: an unknown or misspelt key, a missing one, a table of the wrong size or a value outside
its physical range is an error in one line that names the key and the value (for example
``chassis.mass_kg: must be positive, got -1500.0``). Every number must be finite; axes of maps and
tables are strictly increasing; a table has one entry per point of its axes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Strict,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from hevmpc.cycles.cycle import MIN_SAMPLE_TIME_S
from hevmpc.settings_io import read_settings_text, validate_toml

DEFAULT_VEHICLE_FILE = "default_vehicle.toml"
MIN_AXIS_POINTS = 2
"""A map's axis needs one interval to interpolate on (the plant's bilinear lookup and the engine's
extrapolated zero-torque row use the first two points)."""
MAX_POLY_DEGREE = 5
"""The paper fits cubics; above a quintic, least squares over a SOC window is ill-conditioned
(NumPy's RankWarning on narrow windows) and the polynomial oscillates between the table points."""
MIN_FIT_POINTS = 6
"""The control-oriented model fits the paper's Eq. 2 quadratics (six coefficients) to the map points
inside the torque limits: fewer points leave them undetermined."""
UG_PER_KG = 1e9
"""Micrograms per kilogram: brake-specific fuel use (ug/J) against the heating value (J/kg)."""


def _fail(kind: str, message: str) -> PydanticCustomError:
    """A validation error whose message is shown as is (a ValueError would gain "Value error, ")."""
    return PydanticCustomError(kind, message)


def _ranged(requirement: str, ok: Callable[[float], bool]) -> AfterValidator:
    """A finite number for which ``ok`` holds; the error names the requirement and the value."""

    def check(value: float) -> float:
        if not math.isfinite(value):
            raise _fail("not_finite", f"must be a finite number, got {value}")
        if not ok(value):
            raise _fail("out_of_range", f"must be {requirement}, got {value}")
        return value

    return AfterValidator(check)


# Strict: a boolean or a quoted string is not taken for a number (an int is)
Finite = Annotated[float, Strict(), _ranged("finite", lambda v: True)]
Positive = Annotated[float, Strict(), _ranged("positive", lambda v: v > 0)]
NonNegative = Annotated[float, Strict(), _ranged("non-negative", lambda v: v >= 0)]
Fraction = Annotated[float, Strict(), _ranged("in [0, 1]", lambda v: 0 <= v <= 1)]
Efficiency = Annotated[float, Strict(), _ranged("in (0, 1]", lambda v: 0 < v <= 1)]
EfficiencyPct = Annotated[float, Strict(), _ranged("in (0, 100] %", lambda v: 0 < v <= 100)]
AtLeastOne = Annotated[float, Strict(), _ranged("at least 1", lambda v: v >= 1)]
SampleTime = Annotated[
    float, Strict(), _ranged(f"at least {MIN_SAMPLE_TIME_S:g} s", lambda v: v >= MIN_SAMPLE_TIME_S)
]
PolyDegree = Annotated[int, Strict()]


def _increasing(values: list[float]) -> list[float]:
    for k, (a, b) in enumerate(itertools.pairwise(values), start=1):
        if b <= a:
            raise _fail("not_increasing", f"must be strictly increasing: {b} follows {a} at index {k}")
    return values


def _decreasing(values: list[float]) -> list[float]:
    for k, (a, b) in enumerate(itertools.pairwise(values), start=1):
        if b >= a:
            raise _fail("not_decreasing", f"must be strictly decreasing: {b} follows {a} at index {k}")
    return values


def _at_least(n: int) -> AfterValidator:
    def check(values: list[Any]) -> list[Any]:
        if len(values) < n:
            raise _fail("too_short", f"needs at least {n} entries, got {len(values)}")
        return values

    return AfterValidator(check)


PositiveAxis = Annotated[list[Positive], _at_least(MIN_AXIS_POINTS), AfterValidator(_increasing)]
NonNegativeAxis = Annotated[list[NonNegative], _at_least(MIN_AXIS_POINTS), AfterValidator(_increasing)]
FiniteAxis = Annotated[list[Finite], _at_least(MIN_AXIS_POINTS), AfterValidator(_increasing)]
FractionAxis = Annotated[list[Fraction], _at_least(MIN_AXIS_POINTS), AfterValidator(_increasing)]


def _one_per(values: list[Any], info: ValidationInfo, axis: str, what: str = "entries") -> None:
    """``values`` has one entry per point of the (already validated) field ``axis``."""
    points = info.data.get(axis)
    if points is not None and len(values) != len(points):
        raise _fail("shape", f"has {len(values)} {what}, expected {len(points)} (one per entry of {axis})")


def _table_shape(table: list[list[float]], info: ValidationInfo, rows: str, columns: str) -> None:
    """``table`` has a row per point of ``rows`` and in each row an entry per point of ``columns``."""
    _one_per(table, info, rows, "rows")
    points = info.data.get(columns)
    if points is None:
        return
    for k, row in enumerate(table):
        if len(row) != len(points):
            raise _fail(
                "shape",
                f"row index {k} has {len(row)} entries, expected {len(points)} (one per entry of {columns})",
            )


def _within_map(key: str, limits: list[float], most: float, what: str) -> None:
    """A torque limit curve stays inside its map's torque axis (``most`` in magnitude)."""
    for k, limit in enumerate(limits):
        if limit > most:
            raise _fail(
                "out_of_range",
                f"{key}[{k}] = {limit} is beyond {what}: the map must cover the torque limits",
            )


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Chassis(_Frozen):
    """Mass, road-load and wheel parameters."""

    mass_kg: Positive
    """Test mass of the vehicle with driver."""
    rotating_mass_factor: AtLeastOne
    """Factor on mass for the inertia of rotating parts during acceleration (1: none)."""
    drag_coefficient: NonNegative
    frontal_area_m2: Positive
    rolling_resistance_coefficient: NonNegative
    wheel_radius_m: Positive
    air_density_kgpm3: Positive
    gravity_mps2: Positive


class Driveline(_Frozen):
    """Gear ratios, upshift speeds and efficiency between the shaft and the wheels."""

    overall_gear_ratios: Annotated[list[Positive], _at_least(1), AfterValidator(_decreasing)]
    """Gearbox times final drive ratio, gear 1 (the largest reduction) first."""
    upshift_speeds_kph: Annotated[list[NonNegative], AfterValidator(_increasing)]
    """Gear k is engaged from ``upshift_speeds_kph[k-1]`` upward."""
    efficiency: Efficiency
    """Wheel-to-shaft efficiency, applied in the direction of the power flow."""

    @field_validator("upshift_speeds_kph")
    @classmethod
    def _one_per_gear(cls, values: list[float], info: ValidationInfo) -> list[float]:
        _one_per(values, info, "overall_gear_ratios")
        return values


class Engine(_Frozen):
    """The engine's fuel map, full-load torque and fuel properties."""

    idle_speed_rpm: Positive
    map_speed_rpm: PositiveAxis
    map_torque_nm: PositiveAxis
    """Positive: the plant adds a zero-torque row below the first, extrapolated from the first two."""
    fuel_map_ugpj: list[list[Positive]]
    """Brake-specific fuel use, rows by torque, columns by speed."""
    max_torque_nm: list[NonNegative]
    """Full-load torque at ``map_speed_rpm``."""
    fuel_density_kgpl: Positive
    lower_heating_value_jpkg: Positive

    @field_validator("fuel_map_ugpj")
    @classmethod
    def _fuel_map_shape(cls, table: list[list[float]], info: ValidationInfo) -> list[list[float]]:
        _table_shape(table, info, "map_torque_nm", "map_speed_rpm")
        return table

    @field_validator("max_torque_nm")
    @classmethod
    def _one_per_speed(cls, values: list[float], info: ValidationInfo) -> list[float]:
        _one_per(values, info, "map_speed_rpm")
        return values

    @model_validator(mode="after")
    def _check(self) -> Engine:
        if self.idle_speed_rpm >= self.map_speed_rpm[-1]:
            raise _fail(
                "out_of_range",
                f"idle_speed_rpm = {self.idle_speed_rpm} must be below the map's top speed "
                f"(map_speed_rpm ends at {self.map_speed_rpm[-1]})",
            )
        # above its top row the map is held at its edge: torque for no extra fuel
        top = self.map_torque_nm[-1]
        _within_map("max_torque_nm", self.max_torque_nm, top, f"the fuel map's top row ({top})")
        inside = sum(t <= limit for t in self.map_torque_nm for limit in self.max_torque_nm)
        if inside < MIN_FIT_POINTS:
            raise _fail(
                "too_few_points",
                f"fuel_map_ugpj points within max_torque_nm: {inside}, the control-oriented fit "
                f"(paper Eq. 2) needs at least {MIN_FIT_POINTS}",
            )
        # energy conservation: brake efficiency 1 / (BSFC x LHV) cannot exceed 1
        least_ugpj = UG_PER_KG / self.lower_heating_value_jpkg
        bsfc = np.asarray(self.fuel_map_ugpj)
        if np.any(bsfc < least_ugpj):
            i, j = np.unravel_index(int(np.argmin(bsfc)), bsfc.shape)
            raise _fail(
                "out_of_range",
                f"fuel_map_ugpj[{i}][{j}] = {bsfc[i, j]} ug/J is below {least_ugpj:.4g} ug/J, a brake "
                f"efficiency above 100 % at lower_heating_value_jpkg = {self.lower_heating_value_jpkg:g}",
            )
        return self


class Motor(_Frozen):
    """The motor's efficiency map and torque limits."""

    map_speed_rpm: NonNegativeAxis
    map_torque_nm: FiniteAxis
    """Negative (generating) to positive (motoring), through 0."""
    efficiency_map_pct: list[list[EfficiencyPct]]
    """Motor and inverter efficiency in percent, rows by speed, columns by torque."""
    max_motor_torque_nm: list[NonNegative]
    max_generator_torque_nm: list[NonNegative]
    """Magnitude of the generating torque limit at ``map_speed_rpm``."""

    @field_validator("map_torque_nm")
    @classmethod
    def _spans_zero(cls, values: list[float]) -> list[float]:
        # the plant gives the zero-torque column the losses of the next (motoring) one, and
        # regeneration needs the generating side
        if 0.0 not in values:
            raise _fail("no_zero", f"must contain 0, got {values[0]} ... {values[-1]} without it")
        if not values[0] < 0 < values[-1]:
            raise _fail(
                "out_of_range",
                f"must reach a negative (generating) and a positive (motoring) torque, "
                f"got {values[0]} ... {values[-1]}",
            )
        return values

    @field_validator("efficiency_map_pct")
    @classmethod
    def _efficiency_map_shape(cls, table: list[list[float]], info: ValidationInfo) -> list[list[float]]:
        _table_shape(table, info, "map_speed_rpm", "map_torque_nm")
        return table

    @field_validator("max_motor_torque_nm", "max_generator_torque_nm")
    @classmethod
    def _one_per_speed(cls, values: list[float], info: ValidationInfo) -> list[float]:
        _one_per(values, info, "map_speed_rpm")
        return values

    @model_validator(mode="after")
    def _check(self) -> Motor:
        # beyond its torque axis the map is held at its edge: torque for no extra power
        low, high = self.map_torque_nm[0], self.map_torque_nm[-1]
        _within_map("max_motor_torque_nm", self.max_motor_torque_nm, high, f"the map's top torque ({high})")
        _within_map(
            "max_generator_torque_nm", self.max_generator_torque_nm, -low, f"the map's lowest torque ({low})"
        )
        inside = sum(
            -gen <= t <= mot
            for mot, gen in zip(self.max_motor_torque_nm, self.max_generator_torque_nm, strict=True)
            for t in self.map_torque_nm
        )
        if inside < MIN_FIT_POINTS:
            raise _fail(
                "too_few_points",
                f"efficiency_map_pct points within max_motor_torque_nm and max_generator_torque_nm: "
                f"{inside}, the control-oriented fit (paper Eq. 2) needs at least {MIN_FIT_POINTS}",
            )
        return self


class Battery(_Frozen):
    """The pack's tables, capacity, power limit and SOC bounds."""

    soc_table: FractionAxis
    open_circuit_voltage_v: list[Positive]
    resistance_discharge_ohm: list[Positive]
    resistance_charge_ohm: list[Positive]
    capacity_as: Positive
    power_limit_w: Positive
    """Symmetric limit on battery terminal power, charging and discharging."""
    soc_lower: Fraction
    soc_upper: Fraction
    soc_reference: Fraction
    """Charge-sustaining target (paper: SOC_ref = initial SOC)."""

    @field_validator("open_circuit_voltage_v", "resistance_discharge_ohm", "resistance_charge_ohm")
    @classmethod
    def _one_per_soc(cls, values: list[float], info: ValidationInfo) -> list[float]:
        _one_per(values, info, "soc_table")
        return values

    @model_validator(mode="after")
    def _check(self) -> Battery:
        if not self.soc_lower < self.soc_reference < self.soc_upper:
            raise _fail(
                "out_of_order",
                f"needs soc_lower < soc_reference < soc_upper, got {self.soc_lower}, "
                f"{self.soc_reference}, {self.soc_upper}",
            )
        if not self.soc_table[0] <= self.soc_lower < self.soc_upper <= self.soc_table[-1]:
            raise _fail(
                "out_of_range",
                f"soc_table [{self.soc_table[0]}, {self.soc_table[-1]}] must cover soc_lower..soc_upper "
                f"[{self.soc_lower}, {self.soc_upper}]",
            )
        # an internal-resistance pack delivers at most Vc^2 / (4 R) (paper Eq. 3's square root)
        peak_w = max(
            v * v / (4.0 * r)
            for v, r in zip(self.open_circuit_voltage_v, self.resistance_discharge_ohm, strict=True)
        )
        if self.power_limit_w >= peak_w:
            raise _fail(
                "out_of_range",
                f"power_limit_w = {self.power_limit_w} W must be below the pack's peak power "
                f"Vc^2/(4 R_discharge), {peak_w:.6g} W at most on soc_table",
            )
        return self

    @property
    def energy_kwh(self) -> float:
        """Usable chemical energy of the full pack, integral of Vc over SOC times capacity."""
        soc = np.linspace(0.0, 1.0, 201)
        voc = np.interp(soc, self.soc_table, self.open_circuit_voltage_v)
        return float(np.trapezoid(voc, soc) * self.capacity_as / 3.6e6)


class ControlModelSettings(_Frozen):
    """Degrees and SOC range of the control model's polynomial fits."""

    open_circuit_voltage_poly_degree: PolyDegree
    resistance_poly_degree: PolyDegree
    fit_soc_range: tuple[Fraction, Fraction]

    @field_validator("open_circuit_voltage_poly_degree", "resistance_poly_degree")
    @classmethod
    def _degree(cls, value: int) -> int:
        if not 0 <= value <= MAX_POLY_DEGREE:
            raise _fail("out_of_range", f"must be 0 to {MAX_POLY_DEGREE}, got {value}")
        return value

    @field_validator("fit_soc_range")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not value[0] < value[1]:
            raise _fail("out_of_order", f"must be [low, high] with low < high, got [{value[0]}, {value[1]}]")
        return value


class Economics(_Frozen):
    """Prices and the efficiency of the SOC correction."""

    fuel_price_usd_per_kg: NonNegative
    electricity_price_usd_per_kwh: NonNegative
    soc_correction_efficiency: Efficiency
    """Engine-to-battery efficiency at which a SOC change is charged back as fuel."""


OperationMode = Literal["paper", "full"]
IDLE_FUEL_RESTART_S = 10.0
"""Argonne National Laboratory ("Idling reduction", Vehicle Technologies Office; Fact of the Week
"Which is greener: idle, or stop and restart?"): a warm restart uses about the fuel of 10 s of
idling."""
DEFAULT_ENGINE_START_FUEL_G = 1.44
"""10 s (``IDLE_FUEL_RESTART_S``) of the default engine's idle fuel, 0.1444 g/s (FC_SI95's
extrapolated zero-torque row at 800 rpm)."""
DEFAULT_MIN_ENGINE_ON_S = 5.0
"""FASTSim 3's calibrated hybrid example holds the engine on at least 5 s once started."""


class Operation(_Frozen):
    """How the powertrain is operated (SPEC "Vehicles: paper and full-hybrid operation").

    ``paper``: the paper's simplification, the engine runs whenever the car drives and
    u = Te/Td in [0, 1] (``engine_start_fuel_g`` and ``min_engine_on_s`` have no effect).
    ``full``: the engine is off when the motor drives alone, u = Te/Td may exceed 1 (the engine
    charges the battery), a start costs fuel and a started engine stays on at least
    ``min_engine_on_s`` while the car moves (docs/model.md, "Full operation")."""

    mode: OperationMode = "paper"
    engine_start_fuel_g: NonNegative = DEFAULT_ENGINE_START_FUEL_G
    """Fuel of one engine start (``full``), charged in the step the engine starts."""
    min_engine_on_s: NonNegative = DEFAULT_MIN_ENGINE_ON_S
    """Least time a started engine runs before it may stop again while the car moves (``full``)."""
    accessory_load_w: NonNegative = 0.0
    """Electrical accessory load on the battery, W, whenever the car is on (0: the paper's)."""

    @model_validator(mode="after")
    def _check(self) -> Operation:
        # the paper-mode plant and DP have no accessory path: a load there would be silently
        # ignored by the DP (its lower bound would no longer hold)
        if self.mode == "paper" and self.accessory_load_w != 0.0:
            raise _fail(
                "out_of_range",
                f'accessory_load_w = {self.accessory_load_w} W needs mode = "full" '
                "(the paper's operation has no accessory load)",
            )
        return self


PAPER_OPERATION = Operation()
"""The paper's operation with the defaults: left out of ``Vehicle.content_hash``, so a vehicle that
runs as the paper does hashes as it did before the section existed (its lambdas and policies
still match)."""


class VehicleParams(_Frozen):
    """All of one vehicle's parameters."""

    name: str
    description: str
    sample_time_s: SampleTime
    chassis: Chassis
    driveline: Driveline
    engine: Engine
    motor: Motor
    battery: Battery
    control_model: ControlModelSettings
    economics: Economics
    operation: Operation = PAPER_OPERATION
    """Paper or full-hybrid operation (optional section; default the paper's)."""

    @field_validator("name")
    @classmethod
    def _named(cls, value: str) -> str:
        if not value.strip():
            raise _fail("empty", "must not be empty")
        return value

    @field_validator("control_model")
    @classmethod
    def _fit_covers_soc_window(
        cls, value: ControlModelSettings, info: ValidationInfo
    ) -> ControlModelSettings:
        # the controllers evaluate the fitted Vc(SOC), R(SOC) between the SOC bounds
        battery = info.data.get("battery")
        low, high = value.fit_soc_range
        if battery is not None and not low <= battery.soc_lower < battery.soc_upper <= high:
            raise _fail(
                "out_of_range",
                f"fit_soc_range [{low}, {high}] must cover battery.soc_lower..soc_upper "
                f"[{battery.soc_lower}, {battery.soc_upper}]",
            )
        return value


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    """Read and validate a vehicle file; ``None`` gives the default vehicle."""
    if path is None:
        text = resources.files("hevmpc.vehicle").joinpath(DEFAULT_VEHICLE_FILE).read_text()
        return validate_toml(VehicleParams, text, DEFAULT_VEHICLE_FILE)
    return validate_toml(VehicleParams, read_settings_text(path, "vehicle file"), str(path))
