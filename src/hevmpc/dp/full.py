"""Dynamic programming in full-hybrid operation: SOC x engine state (docs/dp.md, "Full operation").

The state is (SOC, engine state), the engine state being ``off`` or ``on for c steps``,
c = 1 .. N with N = ceil(min_engine_on_s / dt) (at least 1; ``on for N`` also stands for any
longer run). The minimum on-time is therefore exact: from ``on for c`` the engine may stop only
when c >= N (c x dt >= min_engine_on_s), as ``Plant.may_stop`` decides. The decision per step is
the engine state and, with the engine on, the engine torque on a grid of ``split_points`` values
from max(0, Td - Tm_max) to min(Te_max, Td + T_gen) (u = Te/Td, above 1 charging: load-point
shifting). Backward, for k = n-1 .. 0, every engine state e and grid SOC s:

    J_k(e, s) = min over admissible (e', Te) of fuel_k(e', Te) + start(e, e') + J_{k+1}(e'', s'),

e'' the engine state after the step, s' the next SOC by the plant's Eq. 3, J_{k+1} interpolated
linearly on the SOC grid. The step is the plant's (``Plant._step_full``) rule for rule:

- traction, off: the motor alone (Tm = Td), admissible if within its torque and the battery's
  limits; on: the plant's split and clip of ``Plant.step``, the same map rows and formulas;
- braking: the engine declutched (off: nothing; on: idle fuel at idle speed), the motor
  regenerating within the plant's lower power bound, whatever the engine does;
- standstill: the engine off whatever its state (the minimum on-time does not hold at a stop);
- the accessory load adds to the battery power in every step; a start adds its fuel.

Infeasible grid values are a large finite cost (``INFEASIBLE_G``) rather than inf, so that
interpolation stays arithmetic; an interpolation touching one is infeasible (conservative by at
most one grid cell: with the engine able to charge, the feasible SOC range no longer shrinks
through traction as it does in the paper's operation, and no boundary line is needed). The
final condition is the paper DP's (``penalty`` or ``hard`` on ``soc_target``), free in the
engine state. The forward pass re-minimises the one-step equation at the actual SOC with the code
``FullDpPolicy.decide`` uses, so the replay through the simulator is the forward pass.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.model import BRAKING, STANDSTILL, TRACTION, BatteryModel, column, interp_rows
from hevmpc.dp.settings import DpSettings, default_dp_settings
from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.sim.trajectory import soc_correction_fuel_kg
from hevmpc.vehicle.plant import TIME_TOLERANCE_S, TORQUE_TOLERANCE_NM, interp1
from hevmpc.vehicle.vehicle import Vehicle

FloatArray = NDArray[np.float64]
INFEASIBLE_G = 1e12
"""Cost of an infeasible state, g (finite, so that interpolating it stays arithmetic)."""
FEASIBLE_BELOW_G = 1e9
"""A cost above this is infeasible (any real cost is below 1e6 g)."""
SOC_BOUND_TOLERANCE = 1e-10
G_PER_KG = 1000.0
OFF = 0


class FullDpInfeasibleError(InputError):
    """No admissible decision sequence meets the final condition from the initial SOC."""


@dataclass(frozen=True)
class FullTables:
    """Per-step values that do not depend on SOC (n steps, m engine torques)."""

    kind: NDArray[np.int8]
    demand_torque_nm: FloatArray
    split: FloatArray
    """u = Te/Td of each engine-on candidate, (n, m) (traction; 0 elsewhere)."""
    fuel_on_g: FloatArray
    """Fuel of the step with the engine on, before a start's fuel, (n, m); braking: idle fuel."""
    power_on_w: FloatArray
    """Battery power with the engine on, accessory load included, (n, m); braking: regeneration."""
    admissible_on: NDArray[np.bool_]
    power_off_w: FloatArray
    """Battery power with the engine off (traction: the motor alone; braking: regeneration;
    standstill: the accessory load), before the SOC-dependent lower bound, (n,)."""
    admissible_off: NDArray[np.bool_]

    @property
    def n_steps(self) -> int:
        """Steps of the cycle."""
        return len(self.kind)


def build_full_tables(vehicle: Vehicle, cycle: Cycle, split_points: int) -> FullTables:
    """The tables of ``Plant._step_full``'s arithmetic, vectorised."""
    op = vehicle.params.operation
    acc = float(op.accessory_load_w)
    d = vehicle.demand(cycle)
    td = d.demand_torque_nm
    traction = d.moving & (td > 0)
    braking = d.moving & (td <= 0)
    tm_max, te_max, tgen = d.motor_max_torque_nm, d.engine_max_torque_nm, d.motor_max_generator_torque_nm
    te_lo = np.where(traction, np.maximum(td - tm_max, 0.0), 0.0)
    te_hi = np.where(traction, np.minimum(te_max, td + tgen), 0.0)
    te_hi = np.maximum(te_hi, te_lo)
    unit = np.linspace(0.0, 1.0, split_points)
    te_grid = te_lo[:, None] + (te_hi - te_lo)[:, None] * unit[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        split = np.where(traction[:, None], te_grid / td[:, None], 0.0)
    # the plant's clip of the request (Plant._step_full, engine on)
    tm_req = (1.0 - split) * td[:, None]
    lo = np.maximum(td - te_max, -tgen)
    hi = np.minimum(td, tm_max)
    shortfall = traction & (lo > hi)
    lo = np.where(lo > hi, hi, lo)
    tm = np.minimum(np.maximum(tm_req, lo[:, None]), hi[:, None])
    te = np.minimum(td[:, None] - tm, te_max[:, None])
    fuel_rows = vehicle.engine.rows_at(d.engine_speed_radps)
    power_rows = vehicle.motor.rows_at(d.motor_speed_radps)
    fuel_gps = interp_rows(te, vehicle.engine.torque_nm, fuel_rows)
    power_w = interp_rows(tm, vehicle.motor.torque_nm, power_rows) + acc
    limit = float(vehicle.battery.power_limit_w)
    within = (power_w <= limit) & (power_w >= -limit)
    admissible_on = (np.abs(tm - tm_req) <= TORQUE_TOLERANCE_NM) & within
    admissible_on[shortfall] = within[shortfall]
    admissible_on &= traction[:, None]

    idle_row = vehicle.engine.rows_at(np.array([vehicle.engine.idle_speed_radps]))[0]
    idle_gps = interp1(0.0, vehicle.engine.torque_nm.tolist(), idle_row.tolist())
    dt = float(vehicle.sample_time_s)
    tm_regen = np.maximum(td, -tgen)
    regen_w = interp_rows(tm_regen[:, None], vehicle.motor.torque_nm, power_rows)[:, 0] + acc
    motor_alone_w = interp_rows(np.maximum(td, 0.0)[:, None], vehicle.motor.torque_nm, power_rows)[:, 0] + acc
    power_off = np.where(traction, motor_alone_w, np.where(braking, regen_w, acc))
    admissible_off = ~traction | ((td <= tm_max + TORQUE_TOLERANCE_NM) & (np.abs(power_off) <= limit))

    kind = np.full(d.n_steps, STANDSTILL, dtype=np.int8)
    kind[braking] = BRAKING
    kind[traction] = TRACTION
    fuel_on = np.where(traction[:, None], fuel_gps * dt, 0.0)
    fuel_on[braking] = idle_gps * dt
    power_on = np.where(traction[:, None], power_w, power_off[:, None])
    admissible_on[braking] = True
    return FullTables(
        kind=kind,
        demand_torque_nm=td,
        split=split,
        fuel_on_g=fuel_on,
        power_on_w=power_on,
        admissible_on=admissible_on,
        power_off_w=power_off,
        admissible_off=admissible_off,
    )


@dataclass(frozen=True)
class FullDpResult:
    """The optimum in full operation: engine state, split, SOC and fuel of every step."""

    cycle_name: str
    settings: DpSettings
    soc_grid: FloatArray
    cost_to_go_g: FloatArray
    """J_k(engine state, SOC), (n + 1, N + 1, soc_points), g; >= ``FEASIBLE_BELOW_G`` infeasible."""
    soc0: float
    soc_target: float
    soc: FloatArray
    u: FloatArray
    engine_on: NDArray[np.bool_]
    engine_start: NDArray[np.bool_]
    fuel_g: FloatArray
    """Fuel of each step, a start's fuel included."""
    terminal_cost_g: float
    cost_to_go_start_g: float
    solve_time_s: float
    engine_states: int

    @property
    def fuel_kg(self) -> float:
        """Fuel of the optimum over the cycle, kg (engine starts included)."""
        return float(np.sum(self.fuel_g)) / G_PER_KG

    @property
    def soc_final(self) -> float:
        """SOC at the end of the cycle."""
        return float(self.soc[-1])

    @property
    def engine_starts(self) -> int:
        """Engine starts of the optimum."""
        return int(np.sum(self.engine_start))

    def summary(self) -> dict[str, Any]:
        """The DP's own figures, as keys for ``summary.json``."""
        s = self.settings
        return {
            "dp_operation": "full",
            "dp_fuel_kg": self.fuel_kg,
            "dp_soc_final": self.soc_final,
            "dp_engine_starts": self.engine_starts,
            "dp_engine_states": self.engine_states,
            "dp_cost_to_go_start_g": self.cost_to_go_start_g,
            "dp_terminal_cost_g": self.terminal_cost_g,
            "dp_soc_points": s.soc_points,
            "dp_split_points": s.split_points,
            "dp_final_soc_method": s.final_soc_method,
            "dp_soc_target": self.soc_target,
            "dp_solve_s": self.solve_time_s,
        }


@dataclass(frozen=True)
class _Choice:
    on: bool
    index: int
    """Engine-torque column (engine on in traction), -1 otherwise."""
    cost_g: float


class FullDpProblem:
    """A cycle's DP in full operation, built once and solved for any initial SOC."""

    def __init__(self, vehicle: Vehicle, cycle: Cycle, settings: DpSettings | None = None) -> None:
        op = vehicle.params.operation
        if op.mode != "full":
            raise InputError(
                f"vehicle {vehicle.params.name!r}: the full-operation DP needs operation.mode = 'full'"
            )
        self.vehicle = vehicle
        self.cycle = cycle
        self.settings = settings or default_dp_settings()
        s = self.settings
        if s.model != "plant":
            raise InputError("the full-operation DP runs on the plant model only (model = 'plant')")
        self.tables = build_full_tables(vehicle, cycle, s.split_points)
        self.battery = BatteryModel.of(vehicle, "plant")
        b = self.battery
        self.dt_s = float(vehicle.sample_time_s)
        self.start_fuel_g = float(op.engine_start_fuel_g)
        self.min_on_steps = max(0, math.ceil(op.min_engine_on_s / self.dt_s - TIME_TOLERANCE_S))
        self.top = max(1, self.min_on_steps)
        """N: the engine states are off, on for 1 .. N steps."""
        self.soc_grid = np.linspace(b.soc_lower, b.soc_upper, s.soc_points)
        self._inv_step = (s.soc_points - 1) / (b.soc_upper - b.soc_lower)
        self._grid_col = column(b.at(self.soc_grid))
        self._grid_p_lo = b.lower_power_bound_w(b.at(self.soc_grid))
        self._cols = [np.flatnonzero(row) for row in self.tables.admissible_on]

    @property
    def n_steps(self) -> int:
        """Steps of the cycle."""
        return self.tables.n_steps

    @property
    def engine_states(self) -> int:
        """Number of engine states: off, and on for 1 .. N steps."""
        return self.top + 1

    def next_state(self, state: int, on: bool) -> int:
        """Engine state after a step from ``state`` with the engine on or off."""
        return min(state + 1, self.top) if on else OFF

    def may_stop(self, state: int) -> bool:
        """Whether the engine may be off after ``state``: it is off or has run its minimum on-time."""
        return state == OFF or state >= self.min_on_steps

    # -- interpolation and the battery ---------------------------------------------------------

    def _position(self, soc: FloatArray) -> FloatArray:
        return (soc - self.battery.soc_lower) * self._inv_step

    def _interp(self, values: FloatArray, soc: FloatArray) -> FloatArray:
        """J rows ``values`` (..., soc_points) at ``soc`` (any shape), infeasible outside the grid;
        leading axes of ``values`` broadcast in front of ``soc``'s."""
        pos = self._position(soc)
        top = values.shape[-1] - 1
        tol = SOC_BOUND_TOLERANCE * self._inv_step
        outside = (pos < -tol) | (pos > top + tol)
        p = np.clip(pos, 0.0, top)
        i = np.minimum(p.astype(np.intp), top - 1)
        f = p - i
        y0 = values[..., i]
        out = y0 + f * (values[..., i + 1] - y0)
        return np.where(outside, INFEASIBLE_G, out)

    def _min_on(
        self, values: FloatArray, soc: FloatArray, ok: NDArray[np.bool_], fuel_g: FloatArray
    ) -> FloatArray:
        """min over the columns of fuel_g + J(c, soc) for every on-state row c of ``values``
        (N, soc_points), ``soc`` (soc_points, cols): ``_interp`` in one gather of contiguous
        (value, slope) rows (the backward pass's hot loop), (N, soc_points)."""
        n_on, top = values.shape[0], values.shape[1] - 1
        pos = self._position(soc)
        tol = SOC_BOUND_TOLERANCE * self._inv_step
        bad = ~ok | (pos < -tol) | (pos > top + tol)
        p = np.clip(pos, 0.0, top)
        i = np.minimum(p.astype(np.intp), top - 1)
        f = p - i
        rows = np.empty((top + 1, 2 * n_on))
        rows[:, :n_on] = values.T
        rows[:-1, n_on:] = np.diff(values, axis=1).T
        rows[-1, n_on:] = 0.0
        g = rows[i]  # (soc_points, cols, 2N)
        cost = g[..., :n_on] + f[..., None] * g[..., n_on:]
        cost += fuel_g[None, :, None]
        cost[bad] = INFEASIBLE_G
        return cost.min(axis=1).T

    def _soc_next(self, state_col: Any, power: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        return self.battery.soc_next(state_col, power)

    def _braking_power(self, k: int, p_lo: FloatArray) -> FloatArray:
        return np.maximum(self.tables.power_off_w[k], p_lo)

    def terminal_cost_g(self, soc: FloatArray, soc_target: float) -> FloatArray:
        """Final-condition cost at each SOC, g (``INFEASIBLE_G`` below the target when hard)."""
        soc = np.asarray(soc, dtype=float)
        below = soc < soc_target - SOC_BOUND_TOLERANCE
        if self.settings.final_soc_method == "hard":
            return np.where(below, INFEASIBLE_G, 0.0)
        restore_g = np.array(
            [G_PER_KG * soc_correction_fuel_kg(self.vehicle, soc_target, float(x)) for x in soc[below]]
        )
        cost = np.zeros_like(soc)
        cost[below] = self.settings.penalty_factor * restore_g
        return cost

    # -- the backward pass ----------------------------------------------------------------------

    def backward(self, soc_target: float) -> FloatArray:
        """Cost-to-go in g by step, engine state and grid SOC, (n + 1, engine states, soc_points)."""
        n, m, top = self.n_steps, self.settings.soc_points, self.top
        j = np.empty((n + 1, top + 1, m))
        j[n] = self.terminal_cost_g(self.soc_grid, soc_target)[None, :]

        col = self._grid_col
        states = np.arange(1, top + 1)
        after_on = np.minimum(states + 1, top)  # on for c -> on for min(c + 1, N)
        can_stop = states >= self.min_on_steps
        t = self.tables
        for k in range(n - 1, -1, -1):
            nxt = j[k + 1]
            kind = t.kind[k]
            if kind == STANDSTILL:
                soc_next, ok = self._soc_next(col, np.array([[t.power_off_w[k]]]))
                q = self._interp(nxt[OFF], soc_next[:, 0])
                j[k] = np.where(ok[:, 0], q, INFEASIBLE_G)[None, :]
                continue
            if kind == BRAKING:
                power = self._braking_power(k, self._grid_p_lo)
                soc_next, ok = self._soc_next(col, power[:, None])
                q_all = np.where(ok[:, 0], self._interp(nxt, soc_next[:, 0]), INFEASIBLE_G)  # (E, m)
                q_off = q_all[OFF]
                q_on = t.fuel_on_g[k, 0] + q_all[1:]  # q_on[c - 1]: ends on for c
            else:
                if t.admissible_off[k]:
                    soc_off, ok = self._soc_next(col, np.array([[t.power_off_w[k]]]))
                    q_off = np.where(ok[:, 0], self._interp(nxt[OFF], soc_off[:, 0]), INFEASIBLE_G)
                else:
                    q_off = np.full(m, INFEASIBLE_G)
                cols = self._cols[k]
                if cols.size:
                    soc_on, ok = self._soc_next(col, t.power_on_w[k, cols][None, :])
                    q_on = self._min_on(nxt[1:], soc_on, ok, t.fuel_on_g[k, cols])
                else:
                    q_on = np.full((top, m), INFEASIBLE_G)
            j[k, OFF] = np.minimum(q_off, q_on[0] + self.start_fuel_g)
            j[k, 1:] = np.minimum(
                np.where(can_stop[:, None], q_off[None, :], INFEASIBLE_G), q_on[after_on - 1]
            )
            np.minimum(j[k], INFEASIBLE_G, out=j[k])
        return j

    # -- one step at an actual SOC (forward pass and policy) ------------------------------------

    def best_choice(self, k: int, soc: float, state: int, j_next: FloatArray) -> _Choice:
        """The engine state and engine-torque column minimising the one-step equation at
        ``soc`` from engine state ``state`` (traction and braking)."""
        t = self.tables
        bat = self.battery.at(np.array([soc]))
        after = self.next_state(state, True)
        start = self.start_fuel_g if state == OFF else 0.0
        best = _Choice(False, -1, INFEASIBLE_G)
        if t.kind[k] == BRAKING:
            power = self._braking_power(k, self.battery.lower_power_bound_w(bat))
            soc_next, ok = self._soc_next(bat, power)
            if ok[0]:
                if self.may_stop(state):
                    best = _Choice(False, -1, float(self._interp(j_next[OFF], soc_next)[0]))
                on_cost = float(t.fuel_on_g[k, 0] + start + self._interp(j_next[after], soc_next)[0])
                if on_cost < best.cost_g:
                    best = _Choice(True, -1, on_cost)
            return best
        if self.may_stop(state) and t.admissible_off[k]:
            soc_next, ok = self._soc_next(bat, np.array([t.power_off_w[k]]))
            if ok[0]:
                best = _Choice(False, -1, float(self._interp(j_next[OFF], soc_next)[0]))
        cols = self._cols[k]
        if cols.size:
            state_col = column(bat)
            soc_on, ok = self._soc_next(state_col, t.power_on_w[k, cols][None, :])
            cost = np.where(
                ok, t.fuel_on_g[k, cols] + start + self._interp(j_next[after], soc_on), INFEASIBLE_G
            )
            i = int(np.argmin(cost[0]))
            if cost[0, i] < best.cost_g:
                best = _Choice(True, int(cols[i]), float(cost[0, i]))
        return best

    def step(self, k: int, soc: float, choice: _Choice, state: int) -> tuple[float, float]:
        """The model's step: (soc_next, fuel_g), a start's fuel included."""
        t = self.tables
        bat = self.battery.at(np.array([soc]))
        if t.kind[k] == STANDSTILL:
            power = np.array([t.power_off_w[k]])
            fuel = 0.0
        elif t.kind[k] == BRAKING:
            power = self._braking_power(k, self.battery.lower_power_bound_w(bat))
            fuel = float(t.fuel_on_g[k, 0]) if choice.on else 0.0
        elif choice.on:
            power = t.power_on_w[k, [choice.index]]
            fuel = float(t.fuel_on_g[k, choice.index])
        else:
            power = np.array([t.power_off_w[k]])
            fuel = 0.0
        if choice.on and state == OFF and t.kind[k] != STANDSTILL:
            fuel += self.start_fuel_g
        soc_next, _ = self._soc_next(bat, power)
        return float(soc_next[0]), fuel

    def solve(self, soc0: float | None = None, *, soc_target: float | None = None) -> FullDpResult:
        """The optimum from ``soc0`` (default SOC_ref) to ``soc_target`` (default ``soc0``)."""
        b = self.battery
        soc0 = self.vehicle.params.battery.soc_reference if soc0 is None else float(soc0)
        target = soc0 if soc_target is None else float(soc_target)
        for label, value in (("initial SOC", soc0), ("final SOC target", target)):
            if not b.soc_lower <= value <= b.soc_upper:
                raise InputError(f"{label} {value}: outside the SOC bounds [{b.soc_lower}, {b.soc_upper}]")
        t0 = time.perf_counter()
        j = self.backward(target)
        start = float(self._interp(j[0, OFF], np.array([soc0]))[0])
        if start >= FEASIBLE_BELOW_G:
            raise FullDpInfeasibleError(
                f"cycle {self.cycle.name!r}: no admissible decision sequence from SOC {soc0} meets the SOC "
                f"bounds and the final condition ({self.settings.final_soc_method}, target {target})"
            )
        n = self.n_steps
        soc = np.empty(n + 1)
        u = np.zeros(n)
        on = np.zeros(n, dtype=bool)
        started = np.zeros(n, dtype=bool)
        fuel = np.zeros(n)
        soc[0] = soc0
        state = OFF
        for k in range(n):
            if self.tables.kind[k] == STANDSTILL:
                choice = _Choice(False, -1, 0.0)
            else:
                choice = self.best_choice(k, soc[k], state, j[k + 1])
            if choice.index >= 0:
                u[k] = self.tables.split[k, choice.index]
            on[k] = choice.on
            started[k] = choice.on and state == OFF
            soc[k + 1], fuel[k] = self.step(k, soc[k], choice, state)
            state = self.next_state(state, choice.on)
        terminal = float(self.terminal_cost_g(np.array([soc[-1]]), target)[0])
        return FullDpResult(
            cycle_name=self.cycle.name,
            settings=self.settings,
            soc_grid=self.soc_grid,
            cost_to_go_g=j,
            soc0=soc0,
            soc_target=target,
            soc=soc,
            u=u,
            engine_on=on,
            engine_start=started,
            fuel_g=fuel,
            terminal_cost_g=terminal,
            cost_to_go_start_g=start,
            solve_time_s=time.perf_counter() - t0,
            engine_states=self.engine_states,
        )


def full_costate_along(problem: FullDpProblem, result: FullDpResult) -> FloatArray:
    """dJ_k/dSOC of each step at the optimum's SOC and engine state before the step (NaN where
    J is not finite around it): the full operation's co-state, as ``costate_along`` is the
    paper's."""
    j = np.where(result.cost_to_go_g[:-1] < FEASIBLE_BELOW_G, result.cost_to_go_g[:-1], np.nan)
    grid = result.soc_grid
    out = np.full(problem.n_steps, np.nan)
    state = OFF
    for k in range(problem.n_steps):
        row = np.gradient(j[k, state], grid)
        finite = np.isfinite(row)
        if finite.sum() >= 2 and grid[finite][0] <= result.soc[k] <= grid[finite][-1]:
            out[k] = float(np.interp(result.soc[k], grid[finite], row[finite]))
        state = problem.next_state(state, bool(result.engine_on[k]))
    return out


def solve_full_dp(
    vehicle: Vehicle,
    cycle: Cycle,
    *,
    soc0: float | None = None,
    soc_target: float | None = None,
    settings: DpSettings | None = None,
) -> FullDpResult:
    """The full-operation DP optimum of ``cycle`` from ``soc0`` (default SOC_ref), ending
    charge-sustaining (or at ``soc_target``)."""
    return FullDpProblem(vehicle, cycle, settings).solve(soc0, soc_target=soc_target)


class FullDpPolicy(Policy):
    """Replays the full-operation DP optimum of one cycle in the simulator: at each step the
    one-step equation at the actual SOC from the engine state it asked for last (the plant
    applies the DP's requests unchanged: they are admissible by construction)."""

    name = "dp"

    def __init__(
        self,
        vehicle: Vehicle,
        cycle: Cycle | None = None,
        soc0: float | None = None,
        settings: DpSettings | None = None,
        *,
        soc_target: float | None = None,
    ) -> None:
        super().__init__(vehicle)
        if cycle is None:
            raise InputError("the dp strategy needs the cycle it optimises (--cycle)")
        self.problem = FullDpProblem(vehicle, cycle, settings)
        self.result = self.problem.solve(soc0, soc_target=soc_target)
        self._td = self.problem.tables.demand_torque_nm.tolist()
        self._state = OFF

    def reset(self) -> None:
        """Start the drive with the engine off."""
        self._state = OFF

    def decide(self, obs: Observation) -> Decision:
        """The DP's split and engine state for this step, at the actual SOC."""
        k = obs.step
        p = self.problem
        if k >= len(self._td) or not math.isclose(
            obs.demand_torque_nm, self._td[k], rel_tol=1e-9, abs_tol=1e-9
        ):
            raise InputError(
                f"the dp strategy was solved for cycle {p.cycle.name!r}; "
                f"step {k} of the simulated cycle differs from it"
            )
        if p.tables.kind[k] == STANDSTILL:
            self._state = OFF
            return Decision(0.0, engine_on=False)
        choice = p.best_choice(k, obs.soc, self._state, self.result.cost_to_go_g[k + 1])
        fallback = choice.cost_g >= FEASIBLE_BELOW_G
        self._state = p.next_state(self._state, choice.on)
        u = float(p.tables.split[k, choice.index]) if choice.index >= 0 else 0.0
        return Decision(u, fallback=fallback, engine_on=choice.on)

    def describe(self) -> dict[str, object]:
        """Settings that identify this policy in a summary."""
        s = self.problem.settings
        return {
            "name": self.name,
            "operation": "full",
            "cycle": self.problem.cycle.name,
            "soc_target": self.result.soc_target,
            "soc_points": s.soc_points,
            "split_points": s.split_points,
            "final_soc_method": s.final_soc_method,
            "penalty_factor": s.penalty_factor,
        }
