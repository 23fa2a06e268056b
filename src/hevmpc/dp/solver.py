"""Deterministic dynamic programming over a SOC grid and time (paper Eq. 5).

Backward, for k = n-1 .. 0 and every grid SOC s:

    J_k(s) = min over admissible u of  fuel_k(u) + J_{k+1}(SOC_next(s, u)),

with J_{k+1} interpolated linearly between grid points. Fuel and battery power of each split are
tabulated per step once (they do not depend on SOC, ``hevmpc.dp.model``); the next SOC is then
one array expression over (SOC grid x split grid). A transition is infeasible when the plant would
override it or the next SOC leaves [soc_lower, soc_upper]; a state is infeasible when every split
is. Infeasible costs are +inf, and an interpolation that touches an infeasible grid point is
infeasible too (conservative by at most one grid cell).

Final condition, charge-sustaining with respect to the target SOC (the initial SOC, as the
paper's SOC_ref = SOC_init):

- ``penalty`` (default): J_n(s) = penalty_factor x the fuel that would restore the deficit
  (``soc_correction_fuel_kg``, the summary's SOC correction), 0 at or above the target. With the
  factor above 1 the penalty outweighs the fuel the charge saves, so the optimum ends at the
  target (up to grid error); being finite, it keeps J finite where the target cannot be reached,
  which the equivalence factor needs.
- ``hard``: J_n(s) = 0 at or above the target, infeasible below.

The forward pass re-minimises the one-step Bellman equation at the actual SOC (not at the nearest
grid point), with the same code the replay policy uses, so the DP's trajectory is the plant's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.model import (
    BRAKING,
    STANDSTILL,
    TRACTION,
    BatteryModel,
    BatteryState,
    FloatArray,
    StepTables,
    build_tables,
    column,
)
from hevmpc.dp.settings import DpSettings, default_dp_settings
from hevmpc.errors import InputError
from hevmpc.sim.trajectory import soc_correction_fuel_kg
from hevmpc.vehicle.vehicle import Vehicle

SOC_BOUND_TOLERANCE = 1e-10
"""Slack on the SOC bounds for rounding (the plant allows 1e-9: the DP stays inside it)."""
TOP_TARGET_MARGIN = 1e-7
"""A final target at soc_upper is held this far below it: the plant caps SOC at the bound, and
the boundary line needs a point inside [soc_lower, soc_upper] (worth ~1e-5 g of fuel)."""
BOUNDARY_GAP = 1e-12
"""Below this SOC distance the boundary point and the first grid point above it coincide."""
_BOUNDARY_ITERATIONS = 8
_BOUNDARY_CONVERGED = 1e-15
G_PER_KG = 1000.0
NO_DECISION = -1


class DpInfeasibleError(InputError):
    """No admissible split sequence meets the final condition from the initial SOC."""


@dataclass(frozen=True)
class _Interpolant:
    """J_{k+1} ready for linear interpolation on the uniform SOC grid, in grid coordinates
    ``pos = (SOC - soc_lower) / step + 1``: the grid values behind one NaN (below soc_lower is
    infeasible), the points at or above the lower feasibility boundary b, and the boundary point
    (b, J_b) itself (boundary-line method). NaN = infeasible."""

    padded: FloatArray
    slopes: FloatArray
    soc0: float
    inv_step: float
    boundary_pos: float
    boundary_cost: float
    first_pos: float
    """Position of the first finite grid point (at or above the boundary)."""
    near_slope: float
    """Slope of J per position between the boundary point and the first grid point above it."""

    @classmethod
    def of(
        cls, values: FloatArray, soc0: float, inv_step: float, boundary_soc: float, boundary_cost: float
    ) -> _Interpolant:
        padded = np.concatenate([[np.nan], np.where(np.isinf(values), np.nan, values)])
        finite = np.flatnonzero(np.isfinite(padded))
        if finite.size == 0 or not np.isfinite(boundary_soc) or not np.isfinite(boundary_cost):
            padded[:] = np.nan
            return cls(padded, np.diff(padded), soc0, inv_step, np.inf, np.nan, np.inf, 0.0)
        first = int(finite[0])
        boundary_pos = (boundary_soc - soc0) * inv_step + 1.0
        gap = first - boundary_pos
        slope = (float(padded[first]) - boundary_cost) / gap if gap > BOUNDARY_GAP * inv_step else 0.0
        return cls(padded, np.diff(padded), soc0, inv_step, boundary_pos, boundary_cost, float(first), slope)

    def position(self, soc: FloatArray) -> FloatArray:
        return (soc - self.soc0) * self.inv_step + 1.0

    def at_position(self, pos: FloatArray) -> FloatArray:
        top = len(self.padded) - 1
        p = np.clip(pos, 0.0, top)
        i = np.minimum(p.astype(np.intp), top - 1)
        out = self.padded[i] + (p - i) * self.slopes[i]
        if self.boundary_pos <= self.first_pos:  # also when equal: rounding just below b
            near = pos <= self.first_pos  # equal too: at the top grid point the cell is NaN
            if near.any():
                near &= pos >= self.boundary_pos - SOC_BOUND_TOLERANCE * self.inv_step
                out[near] = self.boundary_cost + (pos[near] - self.boundary_pos) * self.near_slope
        return out

    def __call__(self, soc: FloatArray) -> FloatArray:
        return self.at_position(self.position(soc))


@dataclass(frozen=True)
class _GridBattery:
    """Constants of Eq. 3 on the SOC grid (column vectors) for the backward pass's kernel:
    pos_next = pos0 - (Vc - sqrt(Vc^2 - 4 R P)) * dt / (2 R C) / step."""

    pos0: FloatArray
    voc: FloatArray
    voc2: FloatArray
    four_r: tuple[FloatArray, FloatArray]
    """(discharge, charge)."""
    gain: tuple[FloatArray, FloatArray]
    max_discharge_w: float
    """Smallest Vc^2 / 4R over the grid: below it the square root's argument is positive."""

    @classmethod
    def of(cls, bat: BatteryState, battery: BatteryModel, inv_step: float) -> _GridBattery:
        col = column(bat)
        r = (col.r_discharge_ohm, col.r_charge_ohm)
        scale = battery.dt_s / battery.capacity_as * inv_step
        return cls(
            pos0=(col.soc - battery.soc_lower) * inv_step + 1.0,
            voc=col.voc_v,
            voc2=col.voc_v * col.voc_v,
            four_r=(4.0 * r[0], 4.0 * r[1]),
            gain=(scale / (2.0 * r[0]), scale / (2.0 * r[1])),
            max_discharge_w=float(np.min(bat.voc_v**2 / (4.0 * bat.r_discharge_ohm))),
        )


@dataclass(frozen=True)
class DpResult:
    """Optimal split, SOC trajectory, fuel and cost-to-go of one cycle."""

    cycle_name: str
    settings: DpSettings
    soc_grid: FloatArray
    split_grid: FloatArray
    time_s: FloatArray
    """Time of each cost-to-go row, n + 1 values (the last is the end of the cycle)."""
    cost_to_go_g: FloatArray
    """J_k(SOC) in g of fuel, (n + 1, soc_points); +inf where infeasible."""
    boundary_soc: FloatArray
    """Lowest feasible SOC at each k, n + 1 values (the boundary line)."""
    boundary_cost_g: FloatArray
    """J_k at the boundary line."""
    policy_index: NDArray[np.int16]
    """Optimal split index at each (step, grid SOC); -1 where there is no choice or no feasible one."""
    soc0: float
    soc_target: float
    soc: FloatArray
    """SOC at the start of each step and at the end, n + 1 values."""
    u: FloatArray
    """Optimal split of each step (0 where u has no effect: braking, standstill)."""
    fuel_g: FloatArray
    battery_power_w: FloatArray
    step_kind: NDArray[np.int8]
    terminal_cost_g: float
    """Final-condition cost at the trajectory's final SOC."""
    cost_to_go_start_g: float
    """J_0(soc0) interpolated on the grid: fuel plus terminal cost, to within the grid error."""
    infeasible_steps: int
    """Steps of the forward pass where no split was feasible (0 when the optimum exists)."""
    forced_steps: int
    """Steps whose demand exceeded engine plus motor (the plant counts each as a violation)."""
    solve_time_s: float

    @property
    def n_steps(self) -> int:
        """Steps of the cycle."""
        return len(self.u)

    @property
    def fuel_kg(self) -> float:
        """Fuel of the optimum over the cycle, kg."""
        return float(np.sum(self.fuel_g)) / G_PER_KG

    @property
    def soc_final(self) -> float:
        """SOC at the end of the cycle."""
        return float(self.soc[-1])

    def summary(self) -> dict[str, Any]:
        """The DP's own figures, as keys for ``summary.json``."""
        s = self.settings
        return {
            "dp_fuel_kg": self.fuel_kg,
            "dp_soc_final": self.soc_final,
            "dp_cost_to_go_start_g": self.cost_to_go_start_g,
            "dp_terminal_cost_g": self.terminal_cost_g,
            "dp_grid_error_g": self.cost_to_go_start_g - (float(np.sum(self.fuel_g)) + self.terminal_cost_g),
            "dp_model": s.model,
            "dp_soc_points": s.soc_points,
            "dp_split_points": s.split_points,
            "dp_final_soc_method": s.final_soc_method,
            "dp_penalty_factor": s.penalty_factor if s.final_soc_method == "penalty" else None,
            "dp_soc_target": self.soc_target,
            "dp_infeasible_steps": self.infeasible_steps,
            "dp_forced_steps": self.forced_steps,
            "dp_solve_s": self.solve_time_s,
        }

    def save_npz(self, path: str | Path) -> None:
        """``costtogo.npz``: J on its grid (inf = infeasible), the grids, time and the optimum."""
        with open(path, "wb") as f:
            np.savez_compressed(
                f,
                cost_to_go_g=self.cost_to_go_g,
                soc_grid=self.soc_grid,
                time_s=self.time_s,
                split_grid=self.split_grid,
                boundary_soc=self.boundary_soc,
                boundary_cost_g=self.boundary_cost_g,
                policy_index=self.policy_index,
                soc=self.soc,
                u=self.u,
                fuel_g=self.fuel_g,
            )


class DpProblem:
    """A cycle's DP, built once (tables, grids) and solved for any initial SOC."""

    def __init__(self, vehicle: Vehicle, cycle: Cycle, settings: DpSettings | None = None) -> None:
        if vehicle.params.operation.mode != "paper":
            # its step would not be the plant's (engine off, u > 1, starts): no lower bound
            raise InputError(
                f"vehicle {vehicle.params.name!r} is in {vehicle.params.operation.mode!r} operation: "
                "its DP is hevmpc.dp.full (solve_full_dp, FullDpPolicy)"
            )
        self.vehicle = vehicle
        self.cycle = cycle
        self.settings = settings or default_dp_settings()
        s = self.settings
        self.tables: StepTables = build_tables(vehicle, cycle, s.model, s.split_points)
        self.battery = BatteryModel.of(vehicle, s.model)
        b = self.battery
        self.soc_grid = np.linspace(b.soc_lower, b.soc_upper, s.soc_points)
        self._inv_step = (s.soc_points - 1) / (b.soc_upper - b.soc_lower)
        self._grid_state = b.at(self.soc_grid)
        self._grid = _GridBattery.of(self._grid_state, b, self._inv_step)
        self._admissible_cols = [np.flatnonzero(row) for row in self.tables.admissible]

    @property
    def n_steps(self) -> int:
        """Steps of the cycle."""
        return self.tables.n_steps

    def interpolant(
        self, cost_to_go_row: FloatArray, boundary_soc: float, boundary_cost: float
    ) -> _Interpolant:
        """A cost-to-go row with its boundary point (b, J_b), ready to interpolate at any SOC."""
        return _Interpolant.of(
            cost_to_go_row, self.battery.soc_lower, self._inv_step, boundary_soc, boundary_cost
        )

    def terminal_cost_g(self, soc: FloatArray, soc_target: float) -> FloatArray:
        """Final-condition cost at each SOC (NaN where infeasible)."""
        soc = np.asarray(soc, dtype=float)
        below = soc < soc_target - SOC_BOUND_TOLERANCE
        if self.settings.final_soc_method == "hard":
            return np.where(below, np.nan, 0.0)
        restore_g = np.array(
            [G_PER_KG * soc_correction_fuel_kg(self.vehicle, soc_target, float(x)) for x in soc[below]]
        )
        cost = np.zeros_like(soc)
        cost[below] = self.settings.penalty_factor * restore_g
        return cost

    def terminal_boundary(self, soc_target: float) -> float:
        """Lowest feasible final SOC: ``soc_target`` when the final condition is hard, else soc_lower."""
        return soc_target if self.settings.final_soc_method == "hard" else self.battery.soc_lower

    # -- one step ------------------------------------------------------------------------------

    def _in_bounds(self, soc_next: FloatArray) -> NDArray[np.bool_]:
        b = self.battery
        return (soc_next >= b.soc_lower - SOC_BOUND_TOLERANCE) & (
            soc_next <= b.soc_upper + SOC_BOUND_TOLERANCE
        )

    def _traction_costs(
        self, k: int, state: BatteryState, j_next: _Interpolant
    ) -> tuple[FloatArray, NDArray[np.intp]]:
        """Cost of every admissible split from column-shaped states: (states, admissible splits).
        Eq. 3 exactly as the plant evaluates it: the forward pass and the policy."""
        cols = self._admissible_cols[k]
        power = self.tables.battery_power_w[k, cols]
        soc_next, ok = self.battery.soc_next(state, power[None, :])
        ok &= self._in_bounds(soc_next)
        cost = self.tables.fuel_g[k, cols] + j_next(soc_next)
        ok &= ~np.isnan(cost)
        return np.where(ok, cost, np.inf), cols

    def _grid_traction_costs(self, k: int, j_next: _Interpolant) -> tuple[FloatArray, NDArray[np.intp]]:
        """``_traction_costs`` over the whole SOC grid, Eq. 3 rearranged into grid positions
        (the backward pass's hot loop: equal to it up to rounding)."""
        g = self._grid
        cols = self._admissible_cols[k]
        power = self.tables.battery_power_w[k, cols][None, :]
        p_min, p_max = float(power.min()), float(power.max())
        if p_min > 0 or p_max <= 0:
            side = 0 if p_min > 0 else 1
            four_r, gain = g.four_r[side], g.gain[side]
        else:
            discharging = power > 0
            four_r = np.where(discharging, g.four_r[0], g.four_r[1])
            gain = np.where(discharging, g.gain[0], g.gain[1])
        disc = g.voc2 - four_r * power
        ok = None
        if p_max > g.max_discharge_w:
            ok = disc >= 0.0
            disc = np.maximum(disc, 0.0)
        pos = g.pos0 - (g.voc - np.sqrt(disc)) * gain
        cost = self.tables.fuel_g[k, cols] + j_next.at_position(pos)
        bad = np.isnan(cost)
        if ok is not None:
            bad |= ~ok
        if p_min < 0:
            bad |= pos > len(self.soc_grid) + SOC_BOUND_TOLERANCE * self._inv_step
        cost[bad] = np.inf
        return cost, cols

    def braking_power_w(self, k: int, state: BatteryState) -> FloatArray:
        """Regeneration within the plant's lower power bound (power limit, SOC upper bound)."""
        regen = self.tables.regen_power_w[k]
        p_lo = self.battery.lower_power_bound_w(state)
        return np.where(regen < p_lo, p_lo, regen)

    def _forced_cost(self, k: int, state: BatteryState, j_next: _Interpolant) -> FloatArray:
        soc_next, ok = self.battery.soc_next(state, self.braking_power_w(k, state))
        cost = j_next(soc_next)
        return np.where(ok & self._in_bounds(soc_next) & ~np.isnan(cost), cost, np.inf)

    def best_split(self, k: int, soc: float, j_next: _Interpolant) -> tuple[int, float]:
        """Split index minimising the one-step Bellman equation at ``soc`` (-1 if none is feasible)."""
        state = column(self.battery.at(np.array([soc])))
        cost, cols = self._traction_costs(k, state, j_next)
        if cols.size == 0:
            return NO_DECISION, np.inf
        j = int(np.argmin(cost[0]))
        if not np.isfinite(cost[0, j]):
            return NO_DECISION, np.inf
        return int(cols[j]), float(cost[0, j])

    def step(self, k: int, soc: float, index: int) -> tuple[float, float, float]:
        """The DP model's step from ``soc`` with split index ``index``: (soc_next, fuel_g, power_w)."""
        kind = self.tables.kind[k]
        if kind == STANDSTILL:
            return soc, 0.0, 0.0
        state = self.battery.at(np.array([soc]))
        if kind == BRAKING:
            power = self.braking_power_w(k, state)
            fuel = 0.0
        else:
            power = self.tables.battery_power_w[k, [index]]
            fuel = float(self.tables.fuel_g[k, index])
        soc_next, _ = self.battery.soc_next(state, power)
        return float(soc_next[0]), fuel, float(power[0])

    def boundary_step(self, k: int, boundary_next: float) -> float:
        """Lowest SOC at step k from which step k can end at or above ``boundary_next``.

        SOC_next rises with SOC, so the feasible SOCs form an interval above this boundary. It is
        reached with the split that draws least battery power; SOC_next(s) = b is solved for s by
        fixed-point iteration on s = b + I(s) dt / C (I varies little with s: converges at once).
        """
        kind = self.tables.kind[k]
        b = self.battery
        if kind == STANDSTILL or not np.isfinite(boundary_next):
            return boundary_next
        if kind == TRACTION:
            cols = self._admissible_cols[k]
            if cols.size == 0:
                return np.inf
            power = np.array([float(np.min(self.tables.battery_power_w[k, cols]))])
        s = np.array([boundary_next])
        for _ in range(_BOUNDARY_ITERATIONS):
            state = b.at(s)
            if kind == BRAKING:
                power = self.braking_power_w(k, state)
            soc_next, ok = b.soc_next(state, power)
            if not ok[0]:
                return np.inf
            s_new = s + (boundary_next - soc_next)
            if abs(float(s_new[0] - s[0])) <= _BOUNDARY_CONVERGED:
                s = s_new
                break
            s = s_new
        lowest = float(s[0])
        if lowest <= b.soc_lower:
            return b.soc_lower
        return lowest if lowest <= b.soc_upper else np.inf

    # -- the whole cycle -----------------------------------------------------------------------

    def backward(self, soc_target: float) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.int16]]:
        """Cost-to-go (NaN = infeasible), boundary line and its cost, optimal split index on the
        grid, k = 0 .. n."""
        n, m = self.n_steps, self.settings.soc_points
        cost_to_go = np.empty((n + 1, m))
        boundary = np.empty(n + 1)
        boundary_cost = np.empty(n + 1)
        policy = np.full((n, m), NO_DECISION, dtype=np.int16)
        cost_to_go[n] = self.terminal_cost_g(self.soc_grid, soc_target)
        boundary[n] = self.terminal_boundary(soc_target)
        boundary_cost[n] = float(self.terminal_cost_g(np.array([boundary[n]]), soc_target)[0])
        rows = np.arange(m)
        for k in range(n - 1, -1, -1):
            kind = self.tables.kind[k]
            if kind == STANDSTILL:
                cost_to_go[k] = cost_to_go[k + 1]
                boundary[k], boundary_cost[k] = boundary[k + 1], boundary_cost[k + 1]
                continue
            j_next = self.interpolant(cost_to_go[k + 1], boundary[k + 1], boundary_cost[k + 1])
            boundary[k] = self.boundary_step(k, boundary[k + 1])
            if not np.isfinite(boundary[k]):
                cost_to_go[k] = np.nan
                boundary_cost[k] = np.nan
                continue
            edge = self.battery.at(np.array([boundary[k]]))
            if kind == BRAKING:
                cost_to_go[k] = self._forced_cost(k, self._grid_state, j_next)
                boundary_cost[k] = float(self._forced_cost(k, edge, j_next)[0])
                continue
            cost, cols = self._grid_traction_costs(k, j_next)
            if cols.size == 0:
                cost_to_go[k] = np.nan
                boundary_cost[k] = np.nan
                continue
            best = np.argmin(cost, axis=1)
            value = cost[rows, best]
            feasible = np.isfinite(value)
            cost_to_go[k] = np.where(feasible, value, np.nan)
            policy[k] = np.where(feasible, cols[best], NO_DECISION)
            edge_cost, _ = self._traction_costs(k, column(edge), j_next)
            boundary_cost[k] = float(np.min(edge_cost))
        return cost_to_go, boundary, boundary_cost, policy

    def solve(self, soc0: float | None = None, *, soc_target: float | None = None) -> DpResult:
        """The optimum from ``soc0`` (default SOC_ref) with the final condition on ``soc_target``
        (default ``soc0``: charge-sustaining; another target compares the DP with a strategy
        that ends elsewhere at equal final SOC)."""
        b = self.battery
        soc0 = self.vehicle.params.battery.soc_reference if soc0 is None else float(soc0)
        target = soc0 if soc_target is None else float(soc_target)
        for label, value in (("initial SOC", soc0), ("final SOC target", target)):
            if not b.soc_lower <= value <= b.soc_upper:
                raise InputError(f"{label} {value}: outside the SOC bounds [{b.soc_lower}, {b.soc_upper}]")
        target = min(target, b.soc_upper - TOP_TARGET_MARGIN)
        t0 = time.perf_counter()
        cost_to_go, boundary, boundary_cost, policy = self.backward(target)
        start = float(self.interpolant(cost_to_go[0], boundary[0], boundary_cost[0])(np.array([soc0]))[0])
        if not np.isfinite(start) or soc0 < boundary[0] - SOC_BOUND_TOLERANCE:
            lowest = (
                f"the lowest feasible initial SOC is {boundary[0]:.4f}"
                if np.isfinite(boundary[0])
                else "no initial SOC can reach it"
            )
            raise DpInfeasibleError(
                f"cycle {self.cycle.name!r}: no admissible split sequence from SOC {soc0} meets the SOC "
                f"bounds and the final condition ({self.settings.final_soc_method}, target {target}); "
                f"{lowest}"
            )
        soc, u, fuel, power, infeasible = self.forward(soc0, cost_to_go, boundary, boundary_cost)
        solve_time = time.perf_counter() - t0
        terminal = float(self.terminal_cost_g(np.array([soc[-1]]), target)[0])
        return DpResult(
            cycle_name=self.cycle.name,
            settings=self.settings,
            soc_grid=self.soc_grid,
            split_grid=self.tables.split,
            time_s=np.arange(self.n_steps + 1, dtype=float) * float(self.vehicle.sample_time_s),
            cost_to_go_g=np.where(np.isnan(cost_to_go), np.inf, cost_to_go),
            boundary_soc=boundary,
            boundary_cost_g=np.where(np.isnan(boundary_cost), np.inf, boundary_cost),
            policy_index=policy,
            soc0=soc0,
            soc_target=target,
            soc=soc,
            u=u,
            fuel_g=fuel,
            battery_power_w=power,
            step_kind=self.tables.kind,
            terminal_cost_g=terminal if np.isfinite(terminal) else float("inf"),
            cost_to_go_start_g=start,
            infeasible_steps=infeasible,
            forced_steps=int(np.sum(self.tables.shortfall)),
            solve_time_s=solve_time,
        )

    def forward(
        self, soc0: float, cost_to_go: FloatArray, boundary: FloatArray, boundary_cost: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int]:
        """The optimum from ``soc0``: SOC (n + 1), split, fuel g, battery power W, infeasible steps."""
        n = self.n_steps
        soc = np.empty(n + 1)
        u = np.zeros(n)
        fuel = np.zeros(n)
        power = np.zeros(n)
        soc[0] = soc0
        infeasible = 0
        last = self.tables.split.shape[1] - 1
        for k in range(n):
            index = NO_DECISION
            if self.tables.kind[k] == TRACTION:
                j_next = self.interpolant(cost_to_go[k + 1], boundary[k + 1], boundary_cost[k + 1])
                index, _ = self.best_split(k, soc[k], j_next)
                if index == NO_DECISION:
                    infeasible += 1
                    index = last  # engine only, the simulator's fallback too
                u[k] = self.tables.split[k, index]
            soc[k + 1], fuel[k], power[k] = self.step(k, soc[k], index)
        return soc, u, fuel, power, infeasible


def solve_dp(
    vehicle: Vehicle,
    cycle: Cycle,
    *,
    soc0: float | None = None,
    soc_target: float | None = None,
    settings: DpSettings | None = None,
) -> DpResult:
    """The DP optimum of ``cycle`` from ``soc0`` (default SOC_ref), ending charge-sustaining
    (or at ``soc_target``)."""
    return DpProblem(vehicle, cycle, settings).solve(soc0, soc_target=soc_target)
