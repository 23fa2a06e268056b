"""The vehicle: parameters, component maps and the drive demand of a cycle.

The simulation is backward-facing, as in the paper: the cycle's speed is followed exactly, and
each step's demanded shaft torque and shaft speed follow from it. Choices the paper leaves open:

- A step k runs from sample k to k+1 at the mean speed of the two samples and the forward
  difference acceleration; distance is therefore the trapezoidal integral of the trace.
- The gear is chosen by speed (``driveline.upshift_speeds_kph``); engine and motor share the
  shaft (P2): shaft speed = wheel speed x overall ratio.
- Below idle speed the clutch slips: the engine turns at idle, the motor at shaft speed.
- At standstill (mean speed 0) the engine is off and the motor idle: no fuel, no battery power.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.vehicle.components import BatteryTables, EngineMap, FloatArray, MotorMap
from hevmpc.vehicle.equations import road_load_force_n, shaft_torque_nm
from hevmpc.vehicle.params import VehicleParams, load_vehicle

if TYPE_CHECKING:
    from hevmpc.vehicle.control_model import ControlModel

KPH_TO_MPS = 1.0 / 3.6


@dataclass(frozen=True)
class DriveDemand:
    """What a cycle asks of the powertrain, step by step (length ``n_steps``)."""

    cycle: Cycle
    speed_mps: FloatArray
    """Mean speed of the step."""
    accel_mps2: FloatArray
    grade_pct: FloatArray
    gear: NDArray[np.int_]
    """Engaged gear, 1-based; 0 at standstill."""
    demand_torque_nm: FloatArray
    """Shaft torque the driver demands; negative when braking."""
    motor_speed_radps: FloatArray
    engine_speed_radps: FloatArray
    """Shaft speed, held at idle while the clutch slips; 0 at standstill."""
    moving: NDArray[np.bool_]
    engine_max_torque_nm: FloatArray
    motor_max_torque_nm: FloatArray
    """The motor's torque limit, lowered where the battery power limit binds first."""
    motor_max_generator_torque_nm: FloatArray

    @property
    def n_steps(self) -> int:
        """Number of steps of the demand."""
        return len(self.speed_mps)


class Vehicle:
    """Parameters plus the component maps built from them, and the control-oriented model."""

    def __init__(self, params: VehicleParams | None = None) -> None:
        self.params = params if params is not None else load_vehicle()
        self.engine = EngineMap.from_params(self.params.engine)
        self.motor = MotorMap.from_params(self.params.motor)
        self.battery = BatteryTables.from_params(self.params.battery)

    @classmethod
    def default(cls) -> Vehicle:
        """The default vehicle (``default_vehicle.toml``), built once."""
        return _default_vehicle()

    @classmethod
    def from_file(cls, path: str | Path) -> Vehicle:
        """A vehicle from its TOML file (validated: a bad key or value is an InputError)."""
        return cls(load_vehicle(path))

    def with_params(self, changes: dict[str, Any]) -> Vehicle:
        """A copy with parameters changed by dotted key, e.g. ``{"battery.capacity_as": 25326.0}``,
        validated as a vehicle file is (an unknown key or impossible value is an InputError)."""
        from pydantic import ValidationError

        from hevmpc.errors import InputError
        from hevmpc.settings_io import describe_validation_error

        data = copy.deepcopy(self.params.model_dump(mode="python"))
        for key, value in changes.items():
            *tables, leaf = key.split(".")
            node = data
            for table in tables:
                if not isinstance(node.get(table), dict):
                    raise InputError(f"vehicle parameter {key!r}: no table {table!r}")
                node = node[table]
            if leaf not in node:
                raise InputError(f"vehicle parameter {key!r}: unknown key")
            node[leaf] = value
        try:
            return Vehicle(VehicleParams.model_validate(data))
        except ValidationError as exc:
            raise InputError(f"vehicle parameters: {describe_validation_error(exc)}") from None

    @cached_property
    def content_hash(self) -> str:
        """SHA-256 of the validated parameters (what a lambda, policy or dataset was made for)."""
        from hevmpc.vehicle.params import PAPER_OPERATION

        data = self.params.model_dump(mode="json")
        if self.params.operation == PAPER_OPERATION:  # as before the [operation] section existed
            data.pop("operation")
        text = json.dumps(data, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def sample_time_s(self) -> float:
        """The vehicle's sample time in s; a cycle it drives must have the same."""
        return self.params.sample_time_s

    @cached_property
    def control_model(self) -> ControlModel:
        """The control-oriented model (paper Eq. 2) fitted to this vehicle's maps, once."""
        from hevmpc.vehicle.control_model import fit_control_model  # it reads a Vehicle: imported late

        return fit_control_model(self)

    def gear_of_speed(self, speed_mps: FloatArray) -> NDArray[np.int_]:
        """Engaged gear (1-based) at each speed; 0 where the vehicle stands still."""
        thresholds = np.asarray(self.params.driveline.upshift_speeds_kph) * KPH_TO_MPS
        gear = np.searchsorted(thresholds, np.asarray(speed_mps), side="right")
        return np.where(np.asarray(speed_mps) > 0, np.maximum(gear, 1), 0)

    def demand(self, cycle: Cycle) -> DriveDemand:
        """Per-step demand of a cycle, vectorised over the whole trace."""
        if abs(cycle.sample_time_s - self.sample_time_s) > 1e-12:
            raise ValueError(
                f"cycle {cycle.name!r} has sample time {cycle.sample_time_s} s, "
                f"the vehicle {self.sample_time_s} s"
            )
        speed = cycle.mean_speed_mps
        accel = cycle.accel_mps2
        grade_pct = 0.5 * (cycle.grade_pct[1:] + cycle.grade_pct[:-1])
        return self.demand_from_speed(speed, accel, grade_pct, cycle)

    def demand_from_speed(
        self, speed: FloatArray, accel: FloatArray, grade_pct: FloatArray, cycle: Cycle
    ) -> DriveDemand:
        """Per-step demand from each step's mean speed (m/s), acceleration (m/s^2) and grade (%):
        road load, gear (with kick-down), shaft torque and speeds, the machines' torque limits."""
        c = self.params.chassis
        d = self.params.driveline
        moving = speed > 0
        force = road_load_force_n(
            speed,
            accel,
            np.arctan(grade_pct / 100.0),
            mass_kg=c.mass_kg,
            rotating_mass_factor=c.rotating_mass_factor,
            drag_coefficient=c.drag_coefficient,
            frontal_area_m2=c.frontal_area_m2,
            rolling_resistance_coefficient=c.rolling_resistance_coefficient,
            air_density_kgpm3=c.air_density_kgpm3,
            gravity_mps2=c.gravity_mps2,
        )
        wheel_torque = force * c.wheel_radius_m
        gear = self._kickdown(self.gear_of_speed(speed), speed, wheel_torque, moving)
        ratios = np.asarray(d.overall_gear_ratios)
        ratio = np.where(moving, ratios[np.maximum(gear, 1) - 1], ratios[0])
        demand = np.where(moving, shaft_torque_nm(wheel_torque, ratio, d.efficiency), 0.0)
        motor_speed = np.where(moving, speed / c.wheel_radius_m * ratio, 0.0)
        engine_speed = np.where(moving, np.maximum(motor_speed, self.engine.idle_speed_radps), 0.0)
        return DriveDemand(
            cycle=cycle,
            speed_mps=speed,
            accel_mps2=accel,
            grade_pct=grade_pct,
            gear=gear,
            demand_torque_nm=demand,
            motor_speed_radps=motor_speed,
            engine_speed_radps=engine_speed,
            moving=moving,
            engine_max_torque_nm=np.where(moving, self.engine.max_torque(engine_speed), 0.0),
            motor_max_torque_nm=np.where(
                moving,
                self.motor.max_torque_within_power(self.params.battery.power_limit_w, motor_speed),
                0.0,
            ),
            motor_max_generator_torque_nm=np.where(moving, self.motor.max_generator_torque(motor_speed), 0.0),
        )

    def _kickdown(
        self, gear: NDArray[np.int_], speed: FloatArray, wheel_torque: FloatArray, moving: NDArray[np.bool_]
    ) -> NDArray[np.int_]:
        """Downshift where the scheduled gear cannot deliver the demand, as an automatic
        transmission's kick-down does: the highest lower gear whose engine-plus-motor torque
        (the motor within the battery power limit) covers it and whose shaft speed stays within
        both maps; where none does, the gear with the largest capability."""
        c = self.params.chassis
        d = self.params.driveline
        ratios = np.asarray(d.overall_gear_ratios)
        max_speed = min(self.engine.speed_radps[-1], self.motor.speed_radps[-1])
        capability, required, fits = [], [], []
        for ratio in ratios:
            shaft = speed / c.wheel_radius_m * ratio
            engine = self.engine.max_torque(np.maximum(shaft, self.engine.idle_speed_radps))
            motor = self.motor.max_torque_within_power(self.params.battery.power_limit_w, shaft)
            capability.append(engine + motor)
            required.append(shaft_torque_nm(wheel_torque, ratio, d.efficiency))
            fits.append(shaft <= max_speed)
        cap, req, ok = np.array(capability), np.array(required), np.array(fits)
        short = moving & (wheel_torque > 0)
        scheduled = np.maximum(gear, 1) - 1
        k = np.arange(len(gear))
        short &= req[scheduled, k] > cap[scheduled, k]
        result = gear.copy()
        for step in np.flatnonzero(short):
            feasible = [
                g for g in range(scheduled[step], -1, -1) if ok[g, step] and req[g, step] <= cap[g, step]
            ]
            if feasible:
                result[step] = feasible[0] + 1
            else:
                allowed = [g for g in range(scheduled[step] + 1) if ok[g, step]] or [scheduled[step]]
                result[step] = max(allowed, key=lambda g: cap[g, step] - req[g, step]) + 1
        return result


@functools.cache
def _default_vehicle() -> Vehicle:
    return Vehicle()
