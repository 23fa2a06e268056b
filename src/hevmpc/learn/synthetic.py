"""Datasets that need no NMPC, for tests, benchmarks and trying the pipeline.

- ``smooth_dataset``: the paper's features (SOC and previewed accelerations) on random drives,
  labelled by a known smooth function of the features, so a network can learn it to any
  accuracy and a test can tell learning from guessing.
- ``ecms_dataset``: the paper's features along ECMS runs on drive cycles, labelled by the ECMS's
  own decisions u(k) .. u(k+N-1) along its trajectory: a realistic, imperfectly learnable target
  with the statistics of a real controller (the NMPC collector replaces it).

Both give traction steps only (positive demand while moving is where u matters).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from hevmpc.cycles.cycle import Cycle
from hevmpc.learn.dataset import samples_frame
from hevmpc.policies.features import feature_matrix, paper_features

_ACCEL_PERSISTENCE = 0.9
_ACCEL_STD_MPS2 = 0.6
_SOC_STD_PER_STEP = 0.002
_SOC_RANGE = (0.45, 0.75)


def smooth_label(soc: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """u(k+i) = sigmoid(1.5 a(k+i) + 0.5 a(k+i+1) - 8 (SOC - 0.6)): smooth, in (0, 1)."""
    ahead = np.concatenate([accel[:, 1:], accel[:, -1:]], axis=1)
    z = 1.5 * accel + 0.5 * ahead - 8.0 * (soc[:, None] - 0.6)
    return 1.0 / (1.0 + np.exp(-z))


def smooth_dataset(
    n_drives: int, steps_per_drive: int, horizon: int, rng: np.random.Generator
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Random drives (AR(1) accelerations, random-walk SOC) labelled by ``smooth_label``."""
    frames = []
    names = paper_features(horizon)
    for d in range(n_drives):
        n = steps_per_drive + horizon
        accel = np.empty(n)
        accel[0] = rng.normal(0.0, _ACCEL_STD_MPS2)
        noise = rng.normal(0.0, _ACCEL_STD_MPS2 * np.sqrt(1 - _ACCEL_PERSISTENCE**2), n)
        for t in range(1, n):
            accel[t] = _ACCEL_PERSISTENCE * accel[t - 1] + noise[t]
        soc = np.clip(
            rng.uniform(*_SOC_RANGE) + np.cumsum(rng.normal(0, _SOC_STD_PER_STEP, steps_per_drive)),
            *_SOC_RANGE,
        )
        window = np.lib.stride_tricks.sliding_window_view(accel, horizon)[:steps_per_drive]
        x = feature_matrix(names, {"soc": soc}, {"accel_mps2": window})
        y = smooth_label(soc, window)
        frames.append(
            samples_frame(names, [f"drive_{d:03d}"] * steps_per_drive, np.arange(steps_per_drive), x, y)
        )
    meta = {
        "features": names,
        "horizon": horizon,
        "config": {"generator": "smooth_dataset", "n_drives": n_drives, "steps_per_drive": steps_per_drive},
        "vehicle": {},
    }
    return pd.concat(frames, ignore_index=True), meta


def ecms_dataset(
    cycles: Sequence[str | Cycle],
    soc0s: Sequence[float],
    horizon: int,
    features: Sequence[str] | None = None,
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """ECMS runs of each cycle (a standard cycle's name or a Cycle) from each initial SOC, one
    drive per (cycle, SOC0)."""
    from hevmpc.cycles.standard import standard_cycle
    from hevmpc.policies.ecms import EcmsPolicy
    from hevmpc.sim.simulator import preview_windows, simulate
    from hevmpc.vehicle.vehicle import Vehicle

    vehicle = Vehicle.default()
    names = list(features or paper_features(horizon))
    policy = EcmsPolicy(vehicle)
    frames = []
    for given in cycles:
        cycle = standard_cycle(given) if isinstance(given, str) else given
        name = cycle.name
        demand = vehicle.demand(cycle)
        windows = preview_windows(demand, horizon)
        traction = demand.moving & (demand.demand_torque_nm > 0)
        for soc0 in soc0s:
            run = simulate(cycle, policy, soc0=soc0, horizon=horizon)
            u = np.concatenate([run["u_request"], np.ones(horizon - 1)])
            labels = np.lib.stride_tricks.sliding_window_view(u, horizon)
            scalars = {
                "soc": run["soc"],
                "speed_mps": demand.speed_mps,
                "accel_mps2": demand.accel_mps2,
                "demand_torque_nm": demand.demand_torque_nm,
                "motor_speed_radps": demand.motor_speed_radps,
                "engine_speed_radps": demand.engine_speed_radps,
            }
            x = feature_matrix(names, scalars, windows)
            steps = np.flatnonzero(traction)
            frames.append(
                samples_frame(
                    names,
                    [f"{name}-soc{soc0:.3f}"] * steps.size,
                    steps,
                    x[steps],
                    labels[steps],
                    solve_us=run["compute_us"][steps],
                )
            )
    meta = {
        "features": names,
        "horizon": horizon,
        "config": {
            "generator": "ecms_dataset",
            "cycles": [c if isinstance(c, str) else c.name for c in cycles],
            "soc0": list(soc0s),
        },
        "vehicle": {"name": "default"},
    }
    return pd.concat(frames, ignore_index=True), meta
