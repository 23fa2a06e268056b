"""The powertrain as the DP sees it: per-step tables over the split grid, and the battery on SOC.

The DP's fuel is a lower bound for the simulated vehicle only if its step is the plant's step
(``hevmpc.vehicle.plant.Plant.step``) for every (SOC, u). This module restates that step in
arrays, rule for rule:

- Traction (Td > 0, moving): motor torque (1 - u) Td, engine torque Td - Tm, fuel and battery power
  from the same map rows the plant interpolates (same formula, so the same numbers). A split the
  plant would override (engine beyond full load, motor beyond its limit, battery power beyond its
  limit or Vc^2/4R, next SOC outside the bounds) is infeasible: the DP never needs the override.
  Fuel and battery power do not depend on SOC, so they are tabulated once per step and split.
- Braking (Td <= 0, moving): no fuel; the motor regenerates max(Td, -T_gen), the battery takes
  at most the plant's lower power bound (power limit and SOC upper bound, which depend on SOC);
  u has no effect.
- Standstill: no fuel, no battery power, SOC unchanged.
- Demand beyond engine plus motor (it does not occur on the standard cycles): the plant delivers
  both maxima whatever u is, and counts a violation; the DP takes the same forced step.

With ``model = "control"`` fuel and battery power come from the control-oriented polynomials
(paper Eq. 2) and Vc, R from their SOC polynomials; the rules are the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.settings import DpModel
from hevmpc.vehicle.equations import poly1
from hevmpc.vehicle.plant import TORQUE_TOLERANCE_NM, interp1
from hevmpc.vehicle.vehicle import Vehicle

FloatArray = NDArray[np.float64]

STANDSTILL = 0
BRAKING = 1
TRACTION = 2


def interp_held(x: FloatArray, xs: FloatArray, ys: FloatArray) -> FloatArray:
    """``plant.interp1`` on arrays: linear, held at the ends, the same formula term by term."""
    x = np.asarray(x, dtype=float)
    i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, len(xs) - 2)
    x0 = xs[i]
    y = ys[i] + (x - x0) / (xs[i + 1] - x0) * (ys[i + 1] - ys[i])
    return np.where(x <= xs[0], ys[0], np.where(x >= xs[-1], ys[-1], y))


def interp_rows(x: FloatArray, xs: FloatArray, rows: FloatArray) -> FloatArray:
    """Row-wise ``interp_held``: ``x`` (n, m) on the shared grid ``xs`` with values ``rows`` (n, g)."""
    i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, len(xs) - 2)
    x0 = xs[i]
    y0 = np.take_along_axis(rows, i, axis=1)
    y1 = np.take_along_axis(rows, i + 1, axis=1)
    y = y0 + (x - x0) / (xs[i + 1] - x0) * (y1 - y0)
    return np.where(x <= xs[0], rows[:, :1], np.where(x >= xs[-1], rows[:, -1:], y))


@dataclass(frozen=True)
class BatteryState:
    """Vc and both resistances at some SOC values (arrays of one shape)."""

    soc: FloatArray
    voc_v: FloatArray
    r_discharge_ohm: FloatArray
    r_charge_ohm: FloatArray


@dataclass(frozen=True, eq=False)
class BatteryModel:
    """The pack as the plant steps it (paper Eq. 3), with Vc and R from tables or polynomials."""

    model: DpModel
    soc_table: FloatArray
    voc_table: FloatArray
    r_discharge_table: FloatArray
    r_charge_table: FloatArray
    voc_poly: tuple[float, ...]
    r_discharge_poly: tuple[float, ...]
    r_charge_poly: tuple[float, ...]
    capacity_as: float
    dt_s: float
    soc_lower: float
    soc_upper: float
    power_limit_w: float

    @classmethod
    def of(cls, vehicle: Vehicle, model: DpModel) -> BatteryModel:
        """The battery of ``vehicle`` as ``model`` steps it (``plant``: tables, ``control``: polynomials)."""
        b = vehicle.battery
        cm = vehicle.control_model if model == "control" else None
        return cls(
            model=model,
            soc_table=b.soc,
            voc_table=b.voc_v,
            r_discharge_table=b.r_discharge_ohm,
            r_charge_table=b.r_charge_ohm,
            voc_poly=cm.voc_poly if cm else (),
            r_discharge_poly=cm.r_discharge_poly if cm else (),
            r_charge_poly=cm.r_charge_poly if cm else (),
            capacity_as=float(b.capacity_as),
            dt_s=float(vehicle.sample_time_s),
            soc_lower=float(b.soc_lower),
            soc_upper=float(b.soc_upper),
            power_limit_w=float(b.power_limit_w),
        )

    def at(self, soc: FloatArray) -> BatteryState:
        """Vc and both resistances at ``soc`` (any shape)."""
        soc = np.asarray(soc, dtype=float)
        if soc.size == 1:
            return self._at_one(float(soc.reshape(-1)[0]), soc.shape)
        if self.model == "control":
            return BatteryState(
                soc,
                np.asarray(poly1(self.voc_poly, soc), dtype=float),
                np.asarray(poly1(self.r_discharge_poly, soc), dtype=float),
                np.asarray(poly1(self.r_charge_poly, soc), dtype=float),
            )
        return BatteryState(
            soc,
            interp_held(soc, self.soc_table, self.voc_table),
            interp_held(soc, self.soc_table, self.r_discharge_table),
            interp_held(soc, self.soc_table, self.r_charge_table),
        )

    def _at_one(self, soc: float, shape: tuple[int, ...]) -> BatteryState:
        """``at`` for one SOC in plain floats: the forward pass and the policy's hot path."""
        if self.model == "control":
            values = [poly1(c, soc) for c in (self.voc_poly, self.r_discharge_poly, self.r_charge_poly)]
        else:
            xs = self._soc_list
            values = [interp1(soc, xs, ys) for ys in self._table_lists]
        voc, r_dis, r_chg = (np.full(shape, v) for v in values)
        return BatteryState(np.full(shape, soc), voc, r_dis, r_chg)

    @cached_property
    def _soc_list(self) -> list[float]:
        return self.soc_table.tolist()

    @cached_property
    def _table_lists(self) -> list[list[float]]:
        return [t.tolist() for t in (self.voc_table, self.r_discharge_table, self.r_charge_table)]

    def soc_next(self, bat: BatteryState, power_w: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Next SOC for each battery state (column vector or same shape) and power; also whether
        the power is within the pack's maximum Vc^2/4R (else the plant would override)."""
        r = np.where(power_w > 0, bat.r_discharge_ohm, bat.r_charge_ohm)
        disc = bat.voc_v * bat.voc_v - 4.0 * r * power_w
        root = np.sqrt(np.maximum(disc, 0.0))
        current_a = (bat.voc_v - root) / (2.0 * r)
        return bat.soc - current_a * self.dt_s / self.capacity_as, disc >= 0.0

    def lower_power_bound_w(self, bat: BatteryState) -> FloatArray:
        """The plant's p_lo: most negative power that keeps SOC <= soc_upper, within the limit."""
        i_min = (bat.soc - self.soc_upper) * self.capacity_as / self.dt_s
        r = np.where(i_min < 0, bat.r_charge_ohm, bat.r_discharge_ohm)
        p_lo = bat.voc_v * i_min - r * i_min * i_min
        return np.maximum(p_lo, -self.power_limit_w)


def column(bat: BatteryState) -> BatteryState:
    """The same states as a column, to broadcast against a row of splits."""
    return BatteryState(
        bat.soc[:, None], bat.voc_v[:, None], bat.r_discharge_ohm[:, None], bat.r_charge_ohm[:, None]
    )


@dataclass(frozen=True)
class StepTables:
    """What does not depend on SOC, per step (n) and split (m)."""

    model: DpModel
    cycle_name: str
    kind: NDArray[np.int8]
    """STANDSTILL, BRAKING or TRACTION."""
    split: FloatArray
    """The split grid of each step, (n, m): m points spanning the splits the engine and motor
    torque limits allow (the whole [0, 1] where they do not bind), so a narrow window of
    feasible splits is never missed between grid points."""
    demand_torque_nm: FloatArray
    fuel_g: FloatArray
    """Fuel over the step for each split (traction), (n, m); 0 elsewhere."""
    battery_power_w: FloatArray
    """Battery power for each split (traction), (n, m); 0 elsewhere."""
    admissible: NDArray[np.bool_]
    """Traction splits the plant applies as requested (torque and power limits), (n, m)."""
    regen_power_w: FloatArray
    """Braking: battery power of the regeneration request, before the SOC-dependent bound, (n,)."""
    shortfall: NDArray[np.bool_]
    """Steps whose demand exceeds engine plus motor: forced, whatever the split."""

    @property
    def n_steps(self) -> int:
        """Steps of the cycle."""
        return len(self.kind)


def build_tables(vehicle: Vehicle, cycle: Cycle, model: DpModel, split_points: int) -> StepTables:
    """The per-step tables of ``vehicle`` on ``cycle``, ``split_points`` splits per step."""
    d = vehicle.demand(cycle)
    td = d.demand_torque_nm
    traction = d.moving & (td > 0)
    braking = d.moving & (td <= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u_lo = np.where(traction, np.clip(1.0 - d.motor_max_torque_nm / td, 0.0, 1.0), 0.0)
        u_hi = np.where(traction, np.clip(d.engine_max_torque_nm / td, 0.0, 1.0), 1.0)
    narrow = u_lo < u_hi
    u_lo, u_hi = np.where(narrow, u_lo, 0.0), np.where(narrow, u_hi, 1.0)
    unit = np.linspace(0.0, 1.0, split_points)
    split = u_lo[:, None] + (u_hi - u_lo)[:, None] * unit[None, :]

    # the plant's torque window for the motor, and its clip of the request (plant.Plant.step)
    tm_req = (1.0 - split) * td[:, None]
    lo = np.maximum(td - d.engine_max_torque_nm, -d.motor_max_generator_torque_nm)
    hi = np.minimum(td, d.motor_max_torque_nm)
    shortfall = traction & (lo > hi)
    lo = np.where(lo > hi, hi, lo)
    tm = np.minimum(np.maximum(tm_req, lo[:, None]), hi[:, None])
    te = np.minimum(td[:, None] - tm, d.engine_max_torque_nm[:, None])
    tm_regen = np.maximum(td, -d.motor_max_generator_torque_nm)
    limit = float(vehicle.battery.power_limit_w)

    if model == "control":
        cm = vehicle.control_model
        fuel_gps = np.asarray(cm.fuel_rate_gps(te, d.engine_speed_radps[:, None]), dtype=float)
        power_w = np.asarray(cm.battery_power_w(tm, d.motor_speed_radps[:, None]), dtype=float)
        regen_w = np.asarray(cm.battery_power_w(tm_regen, d.motor_speed_radps), dtype=float)
    else:
        fuel_rows = vehicle.engine.rows_at(d.engine_speed_radps)
        power_rows = vehicle.motor.rows_at(d.motor_speed_radps)
        fuel_gps = interp_rows(te, vehicle.engine.torque_nm, fuel_rows)
        power_w = interp_rows(tm, vehicle.motor.torque_nm, power_rows)
        regen_w = interp_rows(tm_regen[:, None], vehicle.motor.torque_nm, power_rows)[:, 0]

    admissible = (np.abs(tm - tm_req) <= TORQUE_TOLERANCE_NM) & (power_w <= limit) & (power_w >= -limit)
    # demand beyond engine plus motor: every split gives the same forced step
    admissible[shortfall] = (power_w[shortfall] <= limit) & (power_w[shortfall] >= -limit)
    admissible &= traction[:, None]

    kind = np.full(d.n_steps, STANDSTILL, dtype=np.int8)
    kind[braking] = BRAKING
    kind[traction] = TRACTION
    fuel_g = np.where(traction[:, None], fuel_gps * vehicle.sample_time_s, 0.0)
    return StepTables(
        model=model,
        cycle_name=cycle.name,
        kind=kind,
        split=split,
        demand_torque_nm=td,
        fuel_g=fuel_g,
        battery_power_w=np.where(traction[:, None], power_w, 0.0),
        admissible=admissible,
        regen_power_w=np.where(braking, regen_w, 0.0),
        shortfall=shortfall,
    )
