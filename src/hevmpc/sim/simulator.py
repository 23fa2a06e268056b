"""The one closed-loop simulator: every strategy runs through ``simulate``.

Each step: build the observation (SOC, the step's demand, and a preview of the next ``horizon``
steps: the cycle's true future, or a forecast made only from the past, ``hevmpc.preview``),
time the strategy's decision with ``perf_counter_ns``, step the plant with the decision's split
and engine state (and the engine's running time so far, which the plant's minimum on-time
needs), record.
The perfect preview past the end of the cycle is padded with standstill, which is what follows a
cycle; a forecast does not know where the cycle ends.
"""

from __future__ import annotations

from time import perf_counter_ns

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.policies.base import PREVIEW_FIELDS, Observation, Policy, Preview
from hevmpc.preview import PERFECT, Forecaster, ForecastPreview, forecast_preview, make_forecaster
from hevmpc.sim.trajectory import TRACE_COLUMNS, Trajectory
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.vehicle import DriveDemand, Vehicle

DEFAULT_HORIZON = 10


def preview_windows(demand: DriveDemand, horizon: int) -> dict[str, np.ndarray]:
    """For each preview field, an (n_steps, horizon) read-only view: row k is steps k..k+N-1."""
    windows = {}
    for name in PREVIEW_FIELDS:
        values = getattr(demand, name)
        padded = np.concatenate([values, np.zeros(horizon - 1, dtype=values.dtype)])
        windows[name] = sliding_window_view(padded, horizon)
    return windows


def simulate(
    cycle: Cycle,
    policy: Policy,
    *,
    soc0: float | None = None,
    horizon: int | None = None,
    vehicle: Vehicle | None = None,
    preview: Forecaster | ForecastPreview | str = PERFECT,
) -> Trajectory:
    """Run ``policy`` in closed loop on ``cycle`` from ``soc0`` (default SOC_ref), with a preview
    of ``horizon`` steps (default: what the policy declares, ``policy.preview_steps``), on
    ``vehicle`` (default the policy's); the whole trace. ``preview``: ``"perfect"`` (the cycle's
    true future), a forecaster or a kind (``hevmpc.preview.make_forecaster``), whose forecast
    the observation's preview is made of, or a forecast made beforehand (``ForecastPreview``, one
    row per step of ``cycle``); the plant drives the true cycle either way."""
    vehicle = vehicle or policy.vehicle
    battery = vehicle.params.battery
    soc = battery.soc_reference if soc0 is None else float(soc0)
    if not battery.soc_lower <= soc <= battery.soc_upper:
        raise InputError(f"soc0 {soc}: outside the SOC bounds [{battery.soc_lower}, {battery.soc_upper}]")
    needed = policy.preview_steps
    horizon = needed if horizon is None else int(horizon)
    if horizon < 1:
        raise InputError(f"horizon {horizon}: must be at least 1")
    if horizon < needed:
        raise InputError(f"horizon {horizon}: strategy {policy.name} reads a preview of {needed} steps")
    demand = vehicle.demand(cycle)
    plant = Plant(vehicle)
    drive = plant.prepare(demand)
    forecast = None
    if isinstance(preview, ForecastPreview):
        forecast = preview
        width = {w.shape for w in forecast.windows.values()}
        if width != {(demand.n_steps, horizon)}:
            raise InputError(
                f"{cycle.name}: a forecast of {sorted(width)} (steps, horizon) windows for "
                f"{demand.n_steps} steps at horizon {horizon}"
            )
    else:
        forecaster = make_forecaster(preview) if isinstance(preview, str) else preview
        if forecaster is not None:
            forecast = forecast_preview(vehicle, cycle, forecaster, horizon, PREVIEW_FIELDS)
    rmse_mps = None
    if forecast is None:
        windows = preview_windows(demand, horizon)
    else:
        windows, rmse_mps = forecast.windows, forecast.rmse_mps
    speed = demand.speed_mps.tolist()
    accel = demand.accel_mps2.tolist()
    te_max = demand.engine_max_torque_nm.tolist()
    tm_max = demand.motor_max_torque_nm.tolist()

    n = demand.n_steps
    rows: list[tuple] = []
    dt_s = float(vehicle.sample_time_s)
    engine_on_time_s = 0.0  # how long the engine has run without a stop (0: off)
    policy.reset()
    for k in range(n):
        obs = Observation(
            k,
            soc,
            speed[k],
            accel[k],
            drive.td[k],
            drive.wm[k],
            drive.we[k],
            te_max[k],
            tm_max[k],
            drive.moving[k],
            Preview(windows, k),
            engine_on_time_s,
        )
        t0 = perf_counter_ns()
        decision = policy.decide(obs)
        t1 = perf_counter_ns()
        r = plant.step(drive, k, soc, decision.u, decision.engine_on, engine_on_time_s)
        rows.append((soc, decision.u, (t1 - t0) / 1000.0, decision.fallback, r))
        soc = r.soc_next
        engine_on_time_s = engine_on_time_s + dt_s if r.engine_on else 0.0

    columns = trace_columns(cycle, demand, rows)
    return Trajectory(
        strategy=policy.name,
        cycle=cycle.name,
        columns=columns,
        vehicle=vehicle,
        sample_time_s=cycle.sample_time_s,
        distance_km=cycle.distance_km,
        policy_settings=policy.describe(),
        preview=PERFECT if forecast is None else forecast.kind,
        preview_rmse_mps=rmse_mps,
    )


def trace_columns(cycle: Cycle, demand: DriveDemand, rows: list[tuple]) -> dict[str, np.ndarray]:
    """The trace's columns (``TRACE_COLUMNS``) of the first ``len(rows)`` steps of a drive, from
    rows (SOC at the step's start, requested split, decision time us, fallback, the plant's
    ``StepResult``): the one place a closed loop's steps become a ``Trajectory``'s columns."""
    n = len(rows)
    results = [r[4] for r in rows]

    def field(name: str) -> np.ndarray:
        return np.fromiter((getattr(r, name) for r in results), dtype=float, count=n)

    columns: dict[str, np.ndarray] = {
        "time_s": cycle.time_s[:n],
        "speed_mps": demand.speed_mps[:n],
        "accel_mps2": demand.accel_mps2[:n],
        "grade_pct": demand.grade_pct[:n],
        "gear": demand.gear[:n].astype(float),
        "demand_torque_nm": demand.demand_torque_nm[:n],
        "u_request": np.fromiter((r[1] for r in rows), dtype=float, count=n),
        "u": field("u"),
        "engine_torque_nm": field("engine_torque_nm"),
        "engine_speed_radps": field("engine_speed_radps"),
        "motor_torque_nm": field("motor_torque_nm"),
        "motor_speed_radps": field("motor_speed_radps"),
        "brake_torque_nm": field("brake_torque_nm"),
        "fuel_rate_gps": field("fuel_rate_gps"),
        "battery_power_w": field("battery_power_w"),
        "battery_voc_v": field("battery_voc_v"),
        "battery_r_ohm": field("battery_r_ohm"),
        "soc": np.fromiter((r[0] for r in rows), dtype=float, count=n),
        "soc_next": field("soc_next"),
        "compute_us": np.fromiter((r[2] for r in rows), dtype=float, count=n),
        "fallback": np.fromiter((r[3] for r in rows), dtype=bool, count=n),
        "override": np.fromiter((r.overridden for r in results), dtype=bool, count=n),
        "shortfall_nm": field("shortfall_nm"),
        "violation": np.fromiter((r.violation for r in results), dtype=bool, count=n),
        "engine_on": np.fromiter((r.engine_on for r in results), dtype=bool, count=n),
        "engine_start": np.fromiter((r.engine_started for r in results), dtype=bool, count=n),
    }
    assert tuple(columns) == TRACE_COLUMNS
    return columns
