"""Component maps of the plant: engine, motor, battery, built from the parameter file.

The plant evaluates these tables by linear interpolation. Choices the sources leave open:

- Engine fuel rate (g/s) = BSFC map (ug/J) x torque x speed / 1e6 on the map's grid. The map
  starts at 15.6 Nm; a zero-torque row (the fuel of a running, unloaded engine) is extrapolated
  linearly from the first two rows in g/s, floored at zero. Speeds outside the map are held at
  its edges.
- Motor: ADVISOR's conversion of the efficiency map to electrical input power: loss = (1/eta - 1)
  x shaft power when motoring, (eta - 1) x shaft power when generating; the zero-torque column
  takes the losses of the smallest positive torque, and the zero-speed row those of the next
  speed (ADVISOR MC_PM49 convention).
- Battery: Vc(SOC) and R(SOC) interpolated from the table, R by the sign of the power
  (discharge or charge).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.vehicle.params import Battery, Engine, Motor

RPM_TO_RADPS = 2.0 * np.pi / 60.0
UG_TO_G = 1e-6
_BISECTION_STEPS = 40

FloatArray = NDArray[np.float64]


def bilinear(x_grid: FloatArray, y_grid: FloatArray, table: FloatArray, x: Any, y: Any) -> FloatArray:
    """Bilinear interpolation of ``table[i, j]`` at (x, y), held at the grid's edges."""
    xa = np.clip(np.asarray(x, dtype=float), x_grid[0], x_grid[-1])
    ya = np.clip(np.asarray(y, dtype=float), y_grid[0], y_grid[-1])
    i = np.clip(np.searchsorted(x_grid, xa, side="right") - 1, 0, len(x_grid) - 2)
    j = np.clip(np.searchsorted(y_grid, ya, side="right") - 1, 0, len(y_grid) - 2)
    tx = (xa - x_grid[i]) / (x_grid[i + 1] - x_grid[i])
    ty = (ya - y_grid[j]) / (y_grid[j + 1] - y_grid[j])
    top = table[i, j] * (1 - ty) + table[i, j + 1] * ty
    bottom = table[i + 1, j] * (1 - ty) + table[i + 1, j + 1] * ty
    return np.asarray(top * (1 - tx) + bottom * tx, dtype=float)


@dataclass(frozen=True)
class EngineMap:
    """The engine's fuel rate on (torque, speed), its full-load curve and idle speed (module docstring)."""

    speed_radps: FloatArray
    torque_nm: FloatArray
    """Torque grid including the extrapolated zero-torque row."""
    fuel_rate_gps: FloatArray
    """Fuel rate on (torque, speed)."""
    max_torque_at_speed_nm: FloatArray
    idle_speed_radps: float
    # map points as given (inside the full-load curve), for the control-oriented fit
    source_torque_nm: FloatArray
    source_fuel_rate_gps: FloatArray

    @classmethod
    def from_params(cls, p: Engine) -> EngineMap:
        """The map of an engine's parameters: BSFC into g/s, rpm into rad/s, the zero-torque row added."""
        speed = np.asarray(p.map_speed_rpm, dtype=float) * RPM_TO_RADPS
        torque = np.asarray(p.map_torque_nm, dtype=float)
        bsfc = np.asarray(p.fuel_map_ugpj, dtype=float)
        rate = bsfc * torque[:, None] * speed[None, :] * UG_TO_G
        slope = (rate[1] - rate[0]) / (torque[1] - torque[0])
        zero_row = np.maximum(rate[0] - slope * torque[0], 0.0)
        return cls(
            speed_radps=speed,
            torque_nm=np.concatenate([[0.0], torque]),
            fuel_rate_gps=np.vstack([zero_row, rate]),
            max_torque_at_speed_nm=np.asarray(p.max_torque_nm, dtype=float),
            idle_speed_radps=p.idle_speed_rpm * RPM_TO_RADPS,
            source_torque_nm=torque,
            source_fuel_rate_gps=rate,
        )

    def fuel_rate(self, torque_nm: Any, speed_radps: Any) -> FloatArray:
        """Fuel rate in g/s at (torque Nm, speed rad/s), bilinear on the map and held at its edges."""
        return bilinear(self.torque_nm, self.speed_radps, self.fuel_rate_gps, torque_nm, speed_radps)

    def max_torque(self, speed_radps: Any) -> FloatArray:
        """Full-load torque in Nm at a speed in rad/s, linear and held at the map's ends."""
        return np.interp(speed_radps, self.speed_radps, self.max_torque_at_speed_nm)

    def rows_at(self, speed_radps: Any) -> FloatArray:
        """Fuel rate over the torque grid at each given speed: shape (len(speed), n_torque)."""
        s = np.atleast_1d(np.asarray(speed_radps, dtype=float))
        return np.stack([np.interp(s, self.speed_radps, row) for row in self.fuel_rate_gps], axis=1)

    def best_efficiency_torque(self, speed_radps: Any) -> FloatArray:
        """Torque of least specific fuel use at each speed (on the map's torque rows)."""
        bsfc = self.source_fuel_rate_gps / (self.source_torque_nm[:, None] * self.speed_radps[None, :])
        best = self.source_torque_nm[np.argmin(bsfc, axis=0)]
        return np.interp(speed_radps, self.speed_radps, best)


@dataclass(frozen=True)
class MotorMap:
    """The motor's electrical input power on (speed, torque) and its torque limits (module docstring)."""

    speed_radps: FloatArray
    torque_nm: FloatArray
    battery_power_w: FloatArray
    """Electrical input power on (speed, torque); negative when generating."""
    max_motor_torque_at_speed_nm: FloatArray
    max_generator_torque_at_speed_nm: FloatArray

    @classmethod
    def from_params(cls, p: Motor) -> MotorMap:
        """The map of a motor's parameters: its efficiency turned into electrical power, rpm into rad/s."""
        speed = np.asarray(p.map_speed_rpm, dtype=float) * RPM_TO_RADPS
        torque = np.asarray(p.map_torque_nm, dtype=float)
        eff = np.asarray(p.efficiency_map_pct, dtype=float) / 100.0
        shaft = torque[None, :] * speed[:, None]
        loss = np.where(torque[None, :] > 0, (1.0 / eff - 1.0) * shaft, (eff - 1.0) * shaft)
        zero_t = int(np.flatnonzero(torque == 0.0)[0])
        loss[:, zero_t] = loss[:, zero_t + 1]
        if speed[0] == 0.0:
            loss[0, :] = loss[1, :]
        return cls(
            speed_radps=speed,
            torque_nm=torque,
            battery_power_w=shaft + loss,
            max_motor_torque_at_speed_nm=np.asarray(p.max_motor_torque_nm, dtype=float),
            max_generator_torque_at_speed_nm=np.asarray(p.max_generator_torque_nm, dtype=float),
        )

    def power(self, torque_nm: Any, speed_radps: Any) -> FloatArray:
        """Electrical input power in W at (torque Nm, speed rad/s), negative when generating."""
        return bilinear(self.speed_radps, self.torque_nm, self.battery_power_w, speed_radps, torque_nm)

    def max_motor_torque(self, speed_radps: Any) -> FloatArray:
        """Motoring torque limit in Nm at a speed in rad/s, linear and held at the map's ends."""
        return np.interp(speed_radps, self.speed_radps, self.max_motor_torque_at_speed_nm)

    def max_generator_torque(self, speed_radps: Any) -> FloatArray:
        """Magnitude of the generating torque limit."""
        return np.interp(speed_radps, self.speed_radps, self.max_generator_torque_at_speed_nm)

    def rows_at(self, speed_radps: Any) -> FloatArray:
        """Battery power over the torque grid at each given speed: shape (len(speed), n_torque)."""
        s = np.atleast_1d(np.asarray(speed_radps, dtype=float))
        return np.stack([np.interp(s, self.speed_radps, col) for col in self.battery_power_w.T], axis=1)

    def max_torque_within_power(self, power_w: float, speed_radps: Any) -> FloatArray:
        """Largest motoring torque at each speed whose electrical power stays within ``power_w``
        (and within the torque limit), by bisection on the map (power rises with torque)."""
        s = np.asarray(speed_radps, dtype=float)
        hi = self.max_motor_torque(s)
        lo = np.zeros_like(hi)
        inside = self.power(hi, s) <= power_w
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            ok = self.power(mid, s) <= power_w
            lo = np.where(ok, mid, lo)
            hi = np.where(ok, hi, mid)
        return np.where(inside, self.max_motor_torque(s), lo)


@dataclass(frozen=True)
class BatteryTables:
    """The battery's Vc(SOC) and R(SOC) tables, its capacity and its power and SOC limits."""

    soc: FloatArray
    voc_v: FloatArray
    r_discharge_ohm: FloatArray
    r_charge_ohm: FloatArray
    capacity_as: float
    power_limit_w: float
    soc_lower: float
    soc_upper: float

    @classmethod
    def from_params(cls, p: Battery) -> BatteryTables:
        """The tables of a battery's parameters."""
        return cls(
            soc=np.asarray(p.soc_table, dtype=float),
            voc_v=np.asarray(p.open_circuit_voltage_v, dtype=float),
            r_discharge_ohm=np.asarray(p.resistance_discharge_ohm, dtype=float),
            r_charge_ohm=np.asarray(p.resistance_charge_ohm, dtype=float),
            capacity_as=p.capacity_as,
            power_limit_w=p.power_limit_w,
            soc_lower=p.soc_lower,
            soc_upper=p.soc_upper,
        )

    def voc(self, soc: Any) -> FloatArray:
        """Open-circuit voltage in V at a SOC, linear in the table and held at its ends."""
        return np.interp(soc, self.soc, self.voc_v)

    def resistance(self, soc: Any, power_w: Any) -> FloatArray:
        """Discharge resistance for positive power, charge resistance otherwise."""
        return np.where(
            np.asarray(power_w) > 0,
            np.interp(soc, self.soc, self.r_discharge_ohm),
            np.interp(soc, self.soc, self.r_charge_ohm),
        )
