"""Engine-state schedules of the NMPC in full-hybrid operation (docs/nmpc.md, "Full operation").

In full operation each step's decision is discrete (engine on or off) and continuous (the split,
u > 1 charging), and a start's fuel couples the steps. The NMPC splits the two: the engine state
over the horizon is one of a few *schedules* with at most one switch (off now: off throughout,
or started at step j and kept on; on now: on throughout, or stopped at step j once the minimum
on-time allows), each made effective by the plant's rules (off at standstill; a restart after a
stop is a start and restarts the minimum on-time). Each schedule's continuous problem is the NLP
of ``nmpc_problem`` with that engine state (``StageData.for_schedule``), and a schedule costs its
NLP objective plus its starts' fuel plus the idle fuel of its engine-on braking steps.

Solving every schedule's NLP (N + 1 of them at most) is the exact enumeration; ``ScheduleSearch``
first *screens* them on the component maps, cheaply and all at once: per step the best engine
torque on a grid (fuel + lambda(SOC) dSOC at the current SOC, as ECMS prices it) or the motor
alone, summed along each schedule with its starts. The NLP then runs on the ``candidates``
cheapest schedules only. Schedules that ask the motor alone for more than it or the battery can
give are dropped before either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hevmpc.policies.base import Observation
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc_problem import FloatArray, PredictionModel
from hevmpc.vehicle.plant import TIME_TOLERANCE_S, Plant
from hevmpc.vehicle.vehicle import Vehicle

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Schedule:
    """One engine-state schedule over the horizon, with what it costs outside the NLP."""

    engine_on: BoolArray
    """Engine state of each step as the plant will have it (off at standstill)."""
    starts: int
    """Engine starts the schedule makes (a start at step 0 included)."""
    idle_braking_steps: int
    """Braking steps with the engine on (declutched, idling)."""
    screen_cost_g: float
    """The screening's estimate of its cost (fuel + lambda dSOC + starts), g."""


@dataclass(frozen=True)
class StepRules:
    """What the plant allows over the preview from one observation (``ScheduleSearch.rules``)."""

    moving: BoolArray
    driving: BoolArray
    """Traction steps (moving, positive demand)."""
    off_ok: BoolArray
    """Traction steps the motor alone can drive."""
    off_power_w: FloatArray
    """The battery power the motor alone draws on each step, W."""
    on_now: bool
    """The engine runs before step 0."""
    hold_steps: int
    """Steps a running engine must still run."""
    min_on_steps: int

    def starts(self, eff: BoolArray) -> int | None:
        """The starts of the effective schedule ``eff``, or None if the plant would refuse it."""
        return admissible_starts(
            eff, self.on_now, self.hold_steps, self.min_on_steps, self.moving, self.driving, self.off_ok
        )


def effective_schedules(
    on_now: bool,
    hold_steps: int,
    min_on_steps: int,
    moving: BoolArray,
    driving: BoolArray,
    off_ok: BoolArray,
    switches: int = 1,
) -> list[tuple[BoolArray, int]]:
    """The admissible schedules with at most one switch and their starts, distinct as the plant
    sees them: ``on_now`` the engine state before step 0, ``hold_steps`` the steps it must still
    run (minimum on-time), ``off_ok`` where the motor alone can drive. Engine-off is admissible
    wherever the car does not drive (braking, standstill)."""
    n = moving.shape[0]
    k = np.arange(n)
    # a run of the other state over steps [i, j) (i = j: none; j = n: to the end)
    raw = [(k >= i) & (k < j) for i in range(n + 1) for j in range(i, n + 1) if j == n or switches > 1]
    if on_now:
        raw = [~b for b in raw]
    seen: set[bytes] = set()
    out: list[tuple[BoolArray, int]] = []
    for b in raw:
        eff = b & moving
        key = eff.tobytes()
        if key in seen:
            continue
        seen.add(key)
        starts = admissible_starts(eff, on_now, hold_steps, min_on_steps, moving, driving, off_ok)
        if starts is not None:
            out.append((eff, starts))
    return out


def admissible_starts(
    eff: BoolArray,
    on_now: bool,
    hold_steps: int,
    min_on_steps: int,
    moving: BoolArray,
    driving: BoolArray,
    off_ok: BoolArray,
) -> int | None:
    """The starts of ``eff``, or None if the plant would refuse it (the motor alone where it
    cannot drive, a stop before the minimum on-time)."""
    on = on_now
    ran = (min_on_steps - hold_steps) if on_now else 0  # steps the engine has run
    starts = 0
    for k in range(eff.shape[0]):
        if not moving[k]:
            on, ran = False, 0  # a stop of the car stops the engine
            continue
        if eff[k]:
            if not on:
                starts += 1
                on, ran = True, 0
            ran += 1
            continue
        if driving[k] and not off_ok[k]:
            return None
        if on and ran < min_on_steps:
            return None
        on, ran = False, 0
    return starts


class ScheduleSearch:
    """The schedules of one step and their screening costs (module docstring)."""

    def __init__(
        self,
        vehicle: Vehicle,
        model: PredictionModel,
        equivalence_factor: EquivalenceFactor,
        engine_torque_points: int,
        switches: int = 1,
    ) -> None:
        self.switches = switches
        self.vehicle = vehicle
        self.plant = Plant(vehicle)
        op = vehicle.params.operation
        self.start_fuel_g = float(op.engine_start_fuel_g)
        self.accessory_w = float(op.accessory_load_w)
        self.dt = float(vehicle.sample_time_s)
        self.min_on_steps = max(1, math.ceil(float(op.min_engine_on_s) / self.dt - TIME_TOLERANCE_S))
        self.lam = equivalence_factor
        self.model = model
        self._unit = np.linspace(0.0, 1.0, engine_torque_points)
        idle = vehicle.engine.idle_speed_radps
        self.idle_fuel_g = float(model.fuel_rate_gps(0.0, idle)) * self.dt
        """Fuel of one idling step by the prediction model (an engine on while braking), g."""

    def reset(self) -> None:
        """A new drive (the screening keeps nothing across steps)."""

    def hold_steps(self, engine_on_time_s: float) -> int:
        """Steps a running engine must still run before it may stop (0: off, or free to stop)."""
        if engine_on_time_s <= 0.0 or self.plant.may_stop(engine_on_time_s):
            return 0
        remaining = float(self.vehicle.params.operation.min_engine_on_s) - engine_on_time_s
        return max(1, math.ceil(remaining / self.dt - TIME_TOLERANCE_S))

    def schedules(self, obs: Observation, lambda_offset_g: float = 0.0) -> list[Schedule]:
        """The admissible schedules from ``obs``, cheapest screening cost first (lambda(SOC) plus
        ``lambda_offset_g``, as the NLP prices the battery)."""
        pv = obs.preview
        td = pv.demand_torque_nm
        rules = self.rules(obs)
        driving = rules.driving
        soc = obs.soc
        v = self.vehicle
        p_lo, p_hi = self.plant.power_bounds_w(soc)
        lam = float(self.lam(soc)) + lambda_offset_g
        c_off = np.where(rules.off_ok, lam * (self._soc_next(soc, rules.off_power_w) - soc), np.inf)
        # the engine on at a grid of engine torques
        te_lo = np.maximum(0.0, td - pv.motor_max_torque_nm)
        te_hi = np.maximum(np.minimum(pv.engine_max_torque_nm, td + pv.motor_max_generator_torque_nm), te_lo)
        te = te_lo[:, None] + (te_hi - te_lo)[:, None] * self._unit[None, :]
        we = np.broadcast_to(pv.engine_speed_radps[:, None], te.shape)
        wm = np.broadcast_to(pv.motor_speed_radps[:, None], te.shape)
        fuel = np.asarray(v.engine.fuel_rate(te, we)) * self.dt
        power = np.asarray(v.motor.power(td[:, None] - te, wm)) + self.accessory_w
        cost = fuel + lam * (self._soc_next(soc, power) - soc)
        cost = np.where((power >= p_lo) & (power <= p_hi), cost, np.inf)
        c_on = np.where(driving, cost.min(axis=1), 0.0)  # idling while braking: outside_cost_g
        c_off = np.where(driving, c_off, 0.0)

        out = []
        for eff, starts in effective_schedules(
            rules.on_now,
            rules.hold_steps,
            self.min_on_steps,
            rules.moving,
            driving,
            rules.off_ok,
            self.switches,
        ):
            idle_steps = int(np.count_nonzero(eff & rules.moving & ~driving))
            screen = float(np.where(eff, c_on, c_off).sum()) + self._outside_g(starts, idle_steps)
            if math.isfinite(screen):
                out.append(Schedule(eff, starts, idle_steps, screen))
        out.sort(key=lambda s: s.screen_cost_g)
        return out

    def rules(self, obs: Observation) -> StepRules:
        """The plant's rules over the preview of ``obs``."""
        moving = obs.preview.moving.astype(bool)
        off_ok, off_power = self.motor_alone(obs)
        return StepRules(
            moving,
            moving & (obs.preview.demand_torque_nm > 0),
            off_ok,
            off_power,
            obs.engine_on_time_s > 0.0,
            self.hold_steps(obs.engine_on_time_s),
            self.min_on_steps,
        )

    def motor_alone(self, obs: Observation) -> tuple[BoolArray, FloatArray]:
        """Per step of the preview: whether the motor alone can drive it (traction steps within its
        torque and the battery's power bounds at the current SOC), and the battery power it draws."""
        pv = obs.preview
        td = pv.demand_torque_nm
        driving = pv.moving.astype(bool) & (td > 0)
        p_lo, p_hi = self.plant.power_bounds_w(obs.soc)
        power = np.asarray(self.vehicle.motor.power(np.where(driving, td, 0.0), pv.motor_speed_radps))
        power = power + self.accessory_w
        ok = driving & (td <= pv.motor_max_torque_nm) & (power >= p_lo) & (power <= p_hi)
        return ok, power

    def _soc_next(self, soc: float, power_w: FloatArray) -> FloatArray:
        return np.asarray(self.model.soc_next(np.full_like(power_w, soc), power_w), dtype=float)

    def outside_cost_g(self, schedule: Schedule) -> float:
        """What a schedule costs beyond its NLP's objective: its starts and its idling."""
        return self._outside_g(schedule.starts, schedule.idle_braking_steps)

    def _outside_g(self, starts: int, idle_braking_steps: int) -> float:
        return starts * self.start_fuel_g + idle_braking_steps * self.idle_fuel_g
