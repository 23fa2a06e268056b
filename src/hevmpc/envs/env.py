"""``HevEnergyEnv``: the energy-management problem as a Gymnasium environment.

One step is one sample time on the same plant as ``hevmpc.sim.simulate`` (``Plant.step``, the
physics is not copied): the plant's self-protection keeps the SOC and the torques inside their
limits, and every step it overrides counts in ``info["violation"]`` (an action outside its Box is
passed to the plant as it is, never clipped here). docs/envs.md describes the spaces, the reward
and the episodes.

Spaces (float32):

- observation: SOC, speed (m/s), acceleration (m/s^2), demand torque (Nm) of this step, then the
  preview of steps k+1 .. k+N-1 (speed, then demand torque; perfect: past the cycle's end padded
  with standstill as the simulator does; or a forecast, ``hevmpc.preview``), and in ``full``
  operation last the engine's running time without a stop (s, held at
  ``max(min_engine_on_s, sample time)``: 0 means off).
- action, ``paper`` operation: ``[u]`` in [0, 1], the split Te / Td (the paper's Eq. 1).
- action, ``full`` operation: ``[a, e]`` in [0, 1]^2: the engine is asked on when ``e >= 0.5``;
  ``a`` places the engine torque in the range the ECMS searches, from max(0, Td - Tm_max) to
  min(Te_max, Td + T_gen), so u = Te / Td (u > 1: load-point shifting).

Reward of a step, in grams: ``-(fuel_g + price_g_per_soc * (soc - soc_next))``; at the end of the
cycle additionally ``-terminal_price_g_per_soc * max(0, soc_initial - soc_final)``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hevmpc.cycles.cycle import MAX_ACCEL_MPS2, MAX_SPEED_MPS, Cycle
from hevmpc.errors import InputError
from hevmpc.preview import PERFECT, Forecaster, forecast_preview, make_forecaster
from hevmpc.sim.simulator import DEFAULT_HORIZON, preview_windows, trace_columns
from hevmpc.sim.trajectory import Trajectory
from hevmpc.vehicle.plant import Plant, PreparedDrive, StepResult
from hevmpc.vehicle.vehicle import DriveDemand, Vehicle

DEFAULT_SOC0 = 0.6
DEFAULT_CYCLES = "trained"
ENV_STRATEGY = "gym-env"
"""The ``strategy`` of an episode's summary (the environment does not know the policy)."""
ENGINE_ON_THRESHOLD = 0.5
"""``full`` operation: the engine is asked on when the action's second element is at least this."""
SPEED_BOUND_MPS = MAX_SPEED_MPS
ACCEL_BOUND_MPS2 = MAX_ACCEL_MPS2
"""The observation Box's speed and acceleration bounds: those of a valid cycle."""
DEMAND_TORQUE_BOUND_NM = 3000.0
"""The observation Box's demand torque bound (a drive beyond it is refused); SOC lies in [0, 1]."""
TERMINAL_PRICE_FACTOR = 1.0
"""Default terminal price of a net drain, as a multiple of the step price: a net drain then costs
twice the default equivalence factor (584 g per unit SOC), above every drive's DP costate in
``dp/default_lambda.json`` (284-321 g), so no drive's optimum profits from ending emptier."""
"""A step's results as one tuple (bools as 0/1): the trace is built as one array."""


def default_soc_price_g() -> float:
    """The default price of a unit of SOC, g: minus the NMPC's default lambda0
    (``hevmpc/dp/default_lambda.json``, the DP costate's median over the default route)."""
    text = resources.files("hevmpc.dp").joinpath("default_lambda.json").read_text()
    return -float(json.loads(text)["lambda0"])


def resolve_drives(cycles: str | Sequence[str | Path | Cycle]) -> list[Cycle]:
    """A drive set: ``"trained"`` or ``"untrained"`` (the default route's built-in split), or a
    list of built-in names, CSV paths or ``Cycle`` objects."""
    from hevmpc.cycles.registry import resolve_cycle

    if isinstance(cycles, str):
        if cycles in ("trained", "untrained"):
            from hevmpc.cycles.route.builtin import list_builtin_drives

            names = [str(d["name"]) for d in list_builtin_drives()]
            return [resolve_cycle(n) for n in names if n.startswith(f"route-{cycles}-")]
        return [resolve_cycle(cycles)]
    out = [c if isinstance(c, Cycle) else resolve_cycle(str(c)) for c in cycles]
    if not out:
        raise InputError("cycles: the drive set is empty")
    return out


@dataclass
class _Drive:
    """One drive, prepared once: the plant's lookups and the observation's fixed part per step."""

    cycle: Cycle
    demand: DriveDemand
    prepared: PreparedDrive
    table: np.ndarray
    """(n_steps + 1, obs size) float32; row k is step k's observation but its SOC (and engine
    time); the last row repeats the final step's (the observation after the last step)."""


class HevEnergyEnv(gym.Env[np.ndarray, np.ndarray]):
    """The torque split (and in ``full`` operation the engine state) of a parallel HEV on a drive
    drawn from a drive set, one sample time a step, on the simulator's plant (module docstring).

    ``vehicle``: a ``Vehicle`` or a name or file for ``resolve_vehicle`` (``paper``, ``full``);
    ``cycles``: the drive set (``resolve_drives``); ``horizon``: N, the steps of preview counting
    the current one (1: none); ``soc0``: the initial SOC, or a (low, high) range drawn uniformly at
    each reset; ``soc_price_g``: the step price of a unit of SOC (default ``default_soc_price_g``);
    ``terminal_price_g``: the price of a net drain at the end (default that price again);
    ``preview``: ``"perfect"`` (the drive's true future), a forecaster or a kind
    (``hevmpc.preview.make_forecaster``) whose forecast the observation's preview is made of,
    once per drive and environment (a sampled forecaster's draw is then that drive's in every
    episode).
    ``reset(options={"cycle": i})`` picks drive i of the set instead of drawing one."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - Gymnasium's class attribute

    def __init__(
        self,
        vehicle: Vehicle | str | Path = "paper",
        cycles: str | Sequence[str | Path | Cycle] = DEFAULT_CYCLES,
        horizon: int = DEFAULT_HORIZON,
        soc0: float | tuple[float, float] = DEFAULT_SOC0,
        soc_price_g: float | None = None,
        terminal_price_g: float | None = None,
        preview: str | Forecaster = PERFECT,
    ) -> None:
        from hevmpc.vehicle.registry import resolve_vehicle

        self.vehicle = vehicle if isinstance(vehicle, Vehicle) else resolve_vehicle(vehicle)
        self.horizon = int(horizon)
        if self.horizon < 1:
            raise InputError(f"horizon {horizon}: must be at least 1")
        battery = self.vehicle.params.battery
        lo, hi = (soc0, soc0) if isinstance(soc0, int | float) else (float(soc0[0]), float(soc0[1]))
        if not battery.soc_lower <= lo <= hi <= battery.soc_upper:
            raise InputError(
                f"soc0 {soc0}: outside the SOC bounds [{battery.soc_lower}, {battery.soc_upper}]"
            )
        self.soc0_range = (float(lo), float(hi))
        self.soc_price_g = default_soc_price_g() if soc_price_g is None else float(soc_price_g)
        self.terminal_price_g = (
            TERMINAL_PRICE_FACTOR * self.soc_price_g if terminal_price_g is None else float(terminal_price_g)
        )
        self.plant = Plant(self.vehicle)
        self.full = self.plant.full
        self._dt_s = float(self.vehicle.sample_time_s)
        op = self.vehicle.params.operation
        self._on_time_cap_s = max(float(op.min_engine_on_s), self._dt_s)
        self.forecaster = make_forecaster(preview) if isinstance(preview, str) else preview
        self.cycles = resolve_drives(cycles)
        self._drives: list[_Drive | None] = [None] * len(self.cycles)

        n_preview = self.horizon - 1
        low = [0.0, 0.0, -ACCEL_BOUND_MPS2, -DEMAND_TORQUE_BOUND_NM]
        high = [1.0, SPEED_BOUND_MPS, ACCEL_BOUND_MPS2, DEMAND_TORQUE_BOUND_NM]
        low += [0.0] * n_preview + [-DEMAND_TORQUE_BOUND_NM] * n_preview
        high += [SPEED_BOUND_MPS] * n_preview + [DEMAND_TORQUE_BOUND_NM] * n_preview
        if self.full:
            low.append(0.0)
            high.append(self._on_time_cap_s)
        self.observation_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32))
        self.action_space = spaces.Box(0.0, 1.0, shape=(2 if self.full else 1,), dtype=np.float32)
        self._obs_low, self._obs_high = self.observation_space.low, self.observation_space.high

        self._drive: _Drive | None = None
        self._k = 0
        self._soc = lo
        self._soc_initial = lo
        self._on_time_s = 0.0
        self._rows: list[tuple[float, float, StepResult]] = []

    # -- drives ------------------------------------------------------------------------------
    def drive(self, index: int) -> _Drive:
        """Drive ``index`` of the set, prepared on first use."""
        d = self._drives[index]
        if d is None:
            d = self._drives[index] = self._prepare(self.cycles[index])
        return d

    def _prepare(self, cycle: Cycle) -> _Drive:
        demand = self.vehicle.demand(cycle)
        prepared = self.plant.prepare(demand)
        n = demand.n_steps
        if n < 1:
            raise InputError(f"cycle {cycle.name!r}: no step to drive")
        if self.forecaster is None:
            windows = preview_windows(demand, self.horizon)
        else:
            fields = ("speed_mps", "demand_torque_nm")
            windows = forecast_preview(self.vehicle, cycle, self.forecaster, self.horizon, fields).windows
        parts = [
            np.zeros(n),
            demand.speed_mps,
            demand.accel_mps2,
            demand.demand_torque_nm,
            windows["speed_mps"][:, 1:].T,
            windows["demand_torque_nm"][:, 1:].T,
        ]
        if self.full:
            parts.append(np.zeros(n))
        table = np.vstack([np.atleast_2d(p) for p in parts if np.size(p)]).T
        table = np.vstack([table, table[-1:]]).astype(np.float32)
        fixed = table[:, 1:]
        if np.any(fixed < self._obs_low[1:]) or np.any(fixed > self._obs_high[1:]):
            raise InputError(
                f"cycle {cycle.name!r}: speed, acceleration or demand torque beyond the observation's "
                f"bounds ({SPEED_BOUND_MPS} m/s, {ACCEL_BOUND_MPS2} m/s^2, {DEMAND_TORQUE_BOUND_NM} Nm)"
            )
        return _Drive(cycle, demand, prepared, table)

    # -- the Gymnasium API -------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: a drive drawn from the set with ``self.np_random`` (or
        ``options["cycle"]``, an index), the SOC ``soc0`` (or drawn from its range)."""
        super().reset(seed=seed)
        options = options or {}
        if "cycle" in options:
            index = int(options["cycle"])
            if not 0 <= index < len(self.cycles):
                raise InputError(f"cycle index {index}: the drive set has {len(self.cycles)} drives")
        else:
            index = int(self.np_random.integers(len(self.cycles)))
        lo, hi = self.soc0_range
        if "soc0" in options:
            soc = float(options["soc0"])
            battery = self.vehicle.params.battery
            if not battery.soc_lower <= soc <= battery.soc_upper:
                raise InputError(
                    f"soc0 {soc}: outside the SOC bounds [{battery.soc_lower}, {battery.soc_upper}]"
                )
        else:
            soc = lo if lo == hi else float(self.np_random.uniform(lo, hi))
        self._drive = self.drive(index)
        self._k = 0
        self._soc = self._soc_initial = soc
        self._on_time_s = 0.0
        self._rows = []
        return self._observation(0), {"cycle": self._drive.cycle.name, "soc": soc}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for one step: observation, reward, terminated, truncated, info."""
        d = self._drive
        if d is None:
            raise RuntimeError("HevEnergyEnv.step before reset")
        k = self._k
        p = d.prepared
        if k >= p.n_steps:
            raise RuntimeError("HevEnergyEnv.step after the episode's end: reset first")
        soc = self._soc
        if self.full:
            u, engine_on = self._full_request(p, k, float(action[0]), float(action[1]))
        else:
            u, engine_on = float(action[0]), None
        r = self.plant.step(p, k, soc, u, engine_on, self._on_time_s)
        self._rows.append((soc, u, r))
        fuel_g = r.fuel_rate_gps * self._dt_s
        soc_next = r.soc_next
        reward = -(fuel_g + self.soc_price_g * (soc - soc_next))
        self._soc = soc_next
        self._on_time_s = self._on_time_s + self._dt_s if r.engine_on else 0.0
        self._k = k = k + 1
        info: dict[str, Any] = {"soc": soc_next, "fuel_g": fuel_g, "violation": r.violation}
        terminated = k >= p.n_steps
        if terminated:
            reward -= self.terminal_price_g * max(0.0, self._soc_initial - soc_next)
            info["summary"] = self.trajectory().summary()
        return self._observation(k), reward, terminated, False, info

    def _full_request(self, p: PreparedDrive, k: int, a: float, e: float) -> tuple[float, bool]:
        """``full`` operation: the action's (a, e) as the plant's (u, engine_on) (module docstring)."""
        td = p.td[k]
        if td <= 0.0:
            return 0.0, e >= ENGINE_ON_THRESHOLD
        te_lo = max(0.0, td - p.tm_max[k])
        te_hi = max(te_lo, min(p.te_max[k], td + p.tgen[k]))
        return (te_lo + a * (te_hi - te_lo)) / td, e >= ENGINE_ON_THRESHOLD

    def _observation(self, k: int) -> np.ndarray:
        assert self._drive is not None
        obs = self._drive.table[k].copy()
        obs[0] = min(max(self._soc, 0.0), 1.0)
        if self.full:
            obs[-1] = min(self._on_time_s, self._on_time_cap_s)
        return obs

    # -- the episode as a trajectory ---------------------------------------------------------
    def trajectory(self) -> Trajectory:
        """The episode so far as a ``Trajectory`` (the simulator's trace columns; ``u_request``
        is the split asked of the plant, ``compute_us`` 0: the environment does not see the
        policy's computation)."""
        if self._drive is None or not self._rows:
            raise RuntimeError("HevEnergyEnv.trajectory: no step in this episode yet")
        cycle, demand = self._drive.cycle, self._drive.demand
        rows = self._rows
        # the simulator's rows: no decision time, no fallback (the environment sees neither)
        columns = trace_columns(cycle, demand, [(soc, u, 0.0, False, result) for soc, u, result in rows])
        return Trajectory(
            strategy=ENV_STRATEGY,
            cycle=cycle.name,
            columns=columns,
            vehicle=self.vehicle,
            sample_time_s=cycle.sample_time_s,
            distance_km=cycle.distance_km,
            policy_settings={"horizon": self.horizon, "soc_price_g": self.soc_price_g},
        )
