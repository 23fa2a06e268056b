"""The plant: one step of the powertrain on the component maps, protecting itself.

The torque split follows the paper's Eq. 1: for positive demand Td the engine gives u Td and the
motor (1 - u) Td, and the engine runs (B = 1) also at u = 0. The rest is what a real ECU and
battery management do, and the paper leaves open:

- Requests beyond a limit are overridden: engine full-load torque, motor motoring torque, the
  battery power limit, and the SOC bounds (the next SOC by Eq. 3 may not leave
  [soc_lower, soc_upper]). The applied split is then the nearest feasible one; where that needs
  the motor to generate under positive demand (SOC below its lower bound), the plant does so.
  Each such step is flagged ``overridden`` and counts as a constraint violation: a good strategy
  never needs it.
- Braking (Td <= 0 while moving): the engine cuts fuel; the motor regenerates down to its
  generating limit, the battery power limit and the SOC upper bound; friction brakes take the
  rest. The strategy's u has no effect and the applied u is recorded as 0.
- Standstill: engine off, motor idle, no fuel, no battery power.
- Demand beyond engine plus motor capability is not met: the shortfall is recorded and counts
  as a violation (it does not occur on the standard cycles).

In this (``paper``) operation the engine counts as on whenever the car moves (the paper's B = 1),
so ``engine_started`` marks each drive-away.

Full-hybrid operation (``[operation] mode = "full"``, ``Plant._step_full``) adds the engine state
to the request (``Decision.engine_on``) and what a real P2 hybrid does with it:

- Traction, engine off: the motor drives alone (Tm = Td, no fuel, no idle). If the motor or the
  battery cannot (torque above its limit, battery power beyond its bounds), the plant starts the
  engine (override).
- Traction, engine on: Te = u Td with u from max(0, 1 - Tm_max/Td) up to the engine's full load or
  the motor's generating and battery limits; u > 1 charges the battery (load-point shifting),
  u = 0 idles the engine on the shaft. Requests outside are clipped to the nearest feasible split.
- Braking: the engine is declutched (no drag on the shaft: regeneration as in ``paper``). Off, it
  burns nothing; on (asked for, or held by the minimum on-time), it idles at idle speed.
- Standstill: engine off whatever is asked (the minimum on-time does not hold the engine on at
  a stop), motor idle; the accessory load still drains the battery.
- A start costs ``engine_start_fuel_g``, added to the fuel rate of the step it starts in (so the
  trace's fuel still sums to the total). A stop before ``min_engine_on_s`` of running, while the
  car moves, is refused: the engine stays on (override) unless the request left it to the plant
  (``engine_on=None``).
- The accessory load adds to the motor's electrical power in every step, standstill included.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from hevmpc.vehicle.equations import battery_current_a, battery_power_for_current
from hevmpc.vehicle.vehicle import DriveDemand, Vehicle

SOC_TOLERANCE = 1e-9
"""Slack on the SOC bounds for floating-point rounding when a bound is met exactly."""
TORQUE_TOLERANCE_NM = 1e-6
TIME_TOLERANCE_S = 1e-9
"""Slack on the minimum on-time for the rounding of summed sample times."""
_BISECTION_STEPS = 40


def interp1(x: float, xs: list[float], ys: list[float]) -> float:
    """Linear interpolation on plain lists, held at the ends (the per-step hot path)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, x) - 1
    x0 = xs[i]
    return ys[i] + (x - x0) / (xs[i + 1] - x0) * (ys[i + 1] - ys[i])


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one plant step applied and produced."""

    u: float
    """Applied split Te / Td (0 while braking or at standstill)."""
    engine_torque_nm: float
    engine_speed_radps: float
    motor_torque_nm: float
    motor_speed_radps: float
    brake_torque_nm: float
    """Friction braking at the shaft (negative)."""
    fuel_rate_gps: float
    battery_power_w: float
    battery_voc_v: float
    battery_r_ohm: float
    soc_next: float
    overridden: bool
    shortfall_nm: float
    violation: bool
    engine_on: bool = False
    """The engine ran during the step (``paper``: whenever the car moves)."""
    engine_started: bool = False
    """The engine started in this step (it was off before); its start fuel is in ``fuel_rate_gps``."""


class PreparedDrive:
    """Per-step lookups of one cycle, prepared once so that a step costs microseconds."""

    def __init__(self, vehicle: Vehicle, demand: DriveDemand) -> None:
        self.demand = demand
        self.n_steps = demand.n_steps
        self.td = demand.demand_torque_nm.tolist()
        self.we = demand.engine_speed_radps.tolist()
        self.wm = demand.motor_speed_radps.tolist()
        self.moving = demand.moving.tolist()
        self.te_max = demand.engine_max_torque_nm.tolist()
        self.tm_max = demand.motor_max_torque_nm.tolist()
        self.tgen = demand.motor_max_generator_torque_nm.tolist()
        self.engine_torque_grid = vehicle.engine.torque_nm.tolist()
        self.fuel_rows = vehicle.engine.rows_at(demand.engine_speed_radps).tolist()
        self.motor_torque_grid = vehicle.motor.torque_nm.tolist()
        self.power_rows = vehicle.motor.rows_at(demand.motor_speed_radps).tolist()
        self.idle_speed_radps = float(vehicle.engine.idle_speed_radps)
        self.idle_fuel_gps = interp1(
            0.0,
            self.engine_torque_grid,
            vehicle.engine.rows_at(np.array([self.idle_speed_radps]))[0].tolist(),
        )


class Plant:
    """Steps the powertrain on its maps; ``step`` is the only place the state advances."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        b = vehicle.battery
        self._soc = b.soc.tolist()
        self._voc = b.voc_v.tolist()
        self._r_dis = b.r_discharge_ohm.tolist()
        self._r_chg = b.r_charge_ohm.tolist()
        self.capacity_as = float(b.capacity_as)
        self.power_limit_w = float(b.power_limit_w)
        self.soc_lower = float(b.soc_lower)
        self.soc_upper = float(b.soc_upper)
        self.dt_s = float(vehicle.sample_time_s)
        # Away from the SOC bounds by more than one step at the power limit can move, the bounds
        # cannot bind and the battery range is just the power limit (saves the hot path a lot).
        worst_current = max(
            float(battery_current_a(v, r, self.power_limit_w))
            for v, r in zip(self._voc, self._r_dis, strict=True)
            if v * v > 4 * r * self.power_limit_w
        )
        margin = 2.0 * max(worst_current, self.power_limit_w / min(self._voc)) * self.dt_s / self.capacity_as
        self._free_soc_range = (self.soc_lower + margin, self.soc_upper - margin)
        op = vehicle.params.operation
        self.full = op.mode == "full"
        self.accessory_w = float(op.accessory_load_w)
        self.start_fuel_g = float(op.engine_start_fuel_g)
        self.min_on_s = float(op.min_engine_on_s)

    def prepare(self, demand: DriveDemand) -> PreparedDrive:
        """The per-step lookups of ``demand`` for this vehicle."""
        return PreparedDrive(self.vehicle, demand)

    def power_bounds_w(self, soc: float) -> tuple[float, float]:
        """Battery power range that keeps the next SOC in bounds and respects the power limit."""
        voc = interp1(soc, self._soc, self._voc)
        i_max = (soc - self.soc_lower) * self.capacity_as / self.dt_s
        r_hi = interp1(soc, self._soc, self._r_dis if i_max > 0 else self._r_chg)
        p_hi = (
            voc * voc / (4 * r_hi)
            if i_max >= voc / (2 * r_hi)
            else battery_power_for_current(voc, r_hi, i_max)
        )
        i_min = (soc - self.soc_upper) * self.capacity_as / self.dt_s
        r_lo = interp1(soc, self._soc, self._r_chg if i_min < 0 else self._r_dis)
        p_lo = battery_power_for_current(voc, r_lo, i_min)
        return max(p_lo, -self.power_limit_w), min(p_hi, self.power_limit_w)

    def may_stop(self, engine_on_time_s: float) -> bool:
        """Whether an engine that has run ``engine_on_time_s`` (0: off) may be off in the next
        step of a moving car (``full``: the minimum on-time)."""
        return engine_on_time_s <= 0.0 or engine_on_time_s >= self.min_on_s - TIME_TOLERANCE_S

    def step(
        self,
        drive: PreparedDrive,
        k: int,
        soc: float,
        u: float,
        engine_on: bool | None = None,
        engine_on_time_s: float = 0.0,
    ) -> StepResult:
        """Advance one sample time from ``soc`` with requested split ``u`` (and, in ``full``
        operation, engine state ``engine_on``) at step ``k``; ``engine_on_time_s`` is how long
        the engine has run without a stop before this step (0: it is off)."""
        if self.full:
            return self._step_full(drive, k, soc, u, engine_on, engine_on_time_s)
        we = drive.we[k]
        wm = drive.wm[k]
        if not drive.moving[k]:
            voc = interp1(soc, self._soc, self._voc)
            r = interp1(soc, self._soc, self._r_dis)
            return StepResult(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, voc, r, soc, False, 0.0, False)

        td = drive.td[k]
        grid = drive.motor_torque_grid
        row = drive.power_rows[k]
        if self._free_soc_range[0] < soc < self._free_soc_range[1]:
            p_lo, p_hi = -self.power_limit_w, self.power_limit_w
        else:
            p_lo, p_hi = self.power_bounds_w(soc)
        overridden = False
        shortfall = 0.0
        if td > 0:
            u_req = u if u == u else 1.0  # NaN request: engine only, flagged below
            if u_req != u or u_req < 0.0 or u_req > 1.0:
                overridden = True
                u_req = min(max(u_req, 0.0), 1.0)
            tm, te, shortfall, moved = self._split(drive, k, td, u_req, p_lo, p_hi)
            overridden = overridden or moved
            brake = 0.0
            fuel = interp1(te, drive.engine_torque_grid, drive.fuel_rows[k])
            u_applied = te / td
        else:
            tm = max(td, -drive.tgen[k])
            if interp1(tm, grid, row) < p_lo:
                tm = self._torque_at_power(p_lo, 0.0, tm, grid, row, keep_low=False)
            te = 0.0
            brake = td - tm
            fuel = 0.0
            u_applied = 0.0
        pb = interp1(tm, grid, row)
        voc = interp1(soc, self._soc, self._voc)
        r = interp1(soc, self._soc, self._r_dis if pb > 0 else self._r_chg)
        soc_next = soc - battery_current_a(voc, r, pb) * self.dt_s / self.capacity_as
        violation = (
            overridden
            or shortfall > TORQUE_TOLERANCE_NM
            or soc_next < self.soc_lower - SOC_TOLERANCE
            or soc_next > self.soc_upper + SOC_TOLERANCE
        )
        return StepResult(
            u_applied,
            te,
            we,
            tm,
            wm,
            brake,
            fuel,
            pb,
            voc,
            r,
            soc_next,
            overridden,
            shortfall,
            violation,
            True,
            engine_on_time_s <= 0.0,
        )

    def _step_full(
        self,
        drive: PreparedDrive,
        k: int,
        soc: float,
        u: float,
        engine_on: bool | None,
        engine_on_time_s: float,
    ) -> StepResult:
        """``step`` in full-hybrid operation (module docstring)."""
        acc = self.accessory_w
        was_on = engine_on_time_s > 0.0
        may_stop = self.may_stop(engine_on_time_s)
        voc = interp1(soc, self._soc, self._voc)
        if not drive.moving[k]:
            r = interp1(soc, self._soc, self._r_dis if acc >= 0.0 else self._r_chg)
            soc_next = soc - battery_current_a(voc, r, acc) * self.dt_s / self.capacity_as
            violation = soc_next < self.soc_lower - SOC_TOLERANCE
            return StepResult(
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, acc, voc, r, soc_next, False, 0.0, violation, False, False
            )

        td = drive.td[k]
        grid = drive.motor_torque_grid
        row = drive.power_rows[k]
        if self._free_soc_range[0] < soc < self._free_soc_range[1]:
            p_lo, p_hi = -self.power_limit_w, self.power_limit_w
        else:
            p_lo, p_hi = self.power_bounds_w(soc)
        m_lo, m_hi = p_lo - acc, p_hi - acc  # the motor's share of the battery's power range
        overridden = False
        shortfall = 0.0
        brake = 0.0
        we = drive.we[k]
        if td > 0:
            on = True if engine_on is None else bool(engine_on)
            u_req = u
            if u_req != u_req:  # NaN request: engine only, flagged
                overridden, on, u_req = True, True, 1.0
            if not on:
                pm = interp1(td, grid, row)
                if not may_stop or td > drive.tm_max[k] + TORQUE_TOLERANCE_NM or not m_lo <= pm <= m_hi:
                    overridden, on, u_req = True, True, 0.0  # the least engine torque that works
            if on:
                if u_req < 0.0:
                    overridden, u_req = True, 0.0
                tm, te, shortfall, moved = self._split(drive, k, td, u_req, m_lo, m_hi)
                overridden = overridden or moved
                fuel = interp1(te, drive.engine_torque_grid, drive.fuel_rows[k])
                u_applied = te / td
            else:
                tm, te, fuel, u_applied, we = td, 0.0, 0.0, 0.0, 0.0
        else:
            # braking: the engine is declutched; on, it idles at idle speed
            if engine_on is None:
                on = not may_stop
            else:
                on = bool(engine_on)
                if not on and not may_stop:
                    overridden, on = True, True
            tm = max(td, -drive.tgen[k])
            if interp1(tm, grid, row) < m_lo:
                tm = self._torque_at_power(m_lo, 0.0, tm, grid, row, keep_low=False)
            te = 0.0
            brake = td - tm
            fuel = drive.idle_fuel_gps if on else 0.0
            we = drive.idle_speed_radps if on else 0.0
            u_applied = 0.0
        started = on and not was_on
        if started:
            fuel += self.start_fuel_g / self.dt_s
        pb = interp1(tm, grid, row) + acc
        r = interp1(soc, self._soc, self._r_dis if pb > 0 else self._r_chg)
        soc_next = soc - battery_current_a(voc, r, pb) * self.dt_s / self.capacity_as
        violation = (
            overridden
            or shortfall > TORQUE_TOLERANCE_NM
            or soc_next < self.soc_lower - SOC_TOLERANCE
            or soc_next > self.soc_upper + SOC_TOLERANCE
        )
        return StepResult(
            u_applied,
            te,
            we,
            tm,
            drive.wm[k],
            brake,
            fuel,
            pb,
            voc,
            r,
            soc_next,
            overridden,
            shortfall,
            violation,
            on,
            started,
        )

    def _split(
        self, drive: PreparedDrive, k: int, td: float, u_req: float, p_lo: float, p_hi: float
    ) -> tuple[float, float, float, bool]:
        """Motor and engine torque of a traction step with the engine on, for the split ``u_req``:
        within the torque limits, and the motor's power within [p_lo, p_hi] (the battery comes
        first: below the engine's limit the demand then goes unmet). (Tm, Te, shortfall, whether
        the motor torque moved from the one asked for)."""
        grid = drive.motor_torque_grid
        row = drive.power_rows[k]
        tm_req = (1.0 - u_req) * td
        lo = max(td - drive.te_max[k], -drive.tgen[k])
        hi = min(td, drive.tm_max[k])
        if lo > hi:  # beyond engine plus motor: deliver both maxima
            lo = hi
        tm = min(max(tm_req, lo), hi)
        pm = interp1(tm, grid, row)
        if pm > p_hi:
            tm = self._torque_at_power(p_hi, -drive.tgen[k], tm, grid, row, keep_low=True)
        elif pm < p_lo:
            tm = self._torque_at_power(p_lo, hi, tm, grid, row, keep_low=False)
        te = min(td - tm, drive.te_max[k])
        return tm, te, td - tm - te, abs(tm - tm_req) > TORQUE_TOLERANCE_NM

    @staticmethod
    def _torque_at_power(
        target_w: float, t_ok: float, t_bad: float, grid: list[float], row: list[float], *, keep_low: bool
    ) -> float:
        """Bisection for the torque between an admissible and an inadmissible one where the
        battery power meets ``target_w``; returns the admissible side."""
        p_ok = interp1(t_ok, grid, row)
        if (keep_low and p_ok > target_w) or (not keep_low and p_ok < target_w):
            return t_ok  # nothing in range is admissible: the nearest bound
        a, b = t_ok, t_bad
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (a + b)
            p = interp1(mid, grid, row)
            if (p <= target_w) if keep_low else (p >= target_w):
                a = mid
            else:
                b = mid
        return a
