"""Statistics of a set of drives of one route: speed by distance, the trained band (paper Fig. 2)
and the representative average drive (``average_profile``), on which the paper's DP runs."""

from __future__ import annotations

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.route.simulation import STANDSTILL_MPS
from hevmpc.errors import InputError

BAND_SIGMA = 1.5
"""Half-width of the trained band in standard deviations (paper Fig. 2: the shaded +-1.5 sigma)."""
DISTANCE_GRID_M = 5.0
"""Spacing of the distance grid on which speeds are compared and averaged."""
AVERAGE_STOP_ACCEL_MPS2 = 1.5
"""Braking into and pulling away from a stop inserted in the average drive (a calm driver)."""
STOP_CLUSTER_M = 100.0
"""Standstills of different drives closer than this are at the same place (one queue)."""


def distance_m(cycle: Cycle) -> np.ndarray:
    """Distance at each sample, by the trapezoidal rule (as ``Cycle.distance_km``)."""
    step = 0.5 * (cycle.speed_mps[1:] + cycle.speed_mps[:-1]) * cycle.sample_time_s
    return np.concatenate([[0.0], np.cumsum(step)])


def speed_by_distance(cycle: Cycle, grid_m: np.ndarray, length_m: float | None = None) -> np.ndarray:
    """The cycle's speed at each distance of ``grid_m``; with ``length_m`` the cycle's distance is
    first scaled to that length, so that drives of slightly different lengths line up."""
    s = distance_m(cycle)
    if length_m is not None and s[-1] > 0:
        s = s * (length_m / s[-1])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])  # a standstill is one point in distance
    return np.interp(grid_m, s[keep], cycle.speed_mps[keep])


def distance_grid(length_m: float, spacing_m: float = DISTANCE_GRID_M) -> np.ndarray:
    """Distances in m from 0 every ``spacing_m``, ending with ``length_m`` itself."""
    grid = np.arange(0.0, length_m, spacing_m)
    return np.append(grid, length_m)


def trained_band(drives: list[Cycle], grid_m: np.ndarray, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of speed by distance over the given (trained) drives."""
    speeds = np.array([speed_by_distance(c, grid_m, length_m) for c in drives])
    return speeds.mean(axis=0), speeds.std(axis=0)


def _standstills(cycle: Cycle) -> list[tuple[float, float]]:
    """(position m, duration s) of each standstill after moving, the final one excluded."""
    s = distance_m(cycle)
    standing = cycle.speed_mps < STANDSTILL_MPS
    out = []
    k = int(np.argmax(~standing))  # first moving sample
    n = len(standing)
    while k < n:
        if standing[k]:
            j = k
            while j < n and standing[j]:
                j += 1
            if j < n:  # not the end of the drive
                out.append((float(s[k]), (j - k) * cycle.sample_time_s))
            k = j
        else:
            k += 1
    return out


def _stop_places(drives: list[Cycle], length_m: float) -> list[tuple[float, float, int]]:
    """Places where drives stood: (position, mean standing time per drive, drives that stood)."""
    events = []
    for d, cycle in enumerate(drives):
        scale = length_m / max(cycle.distance_km * 1000.0, 1e-9)
        events += [(pos * scale, dur, d) for pos, dur in _standstills(cycle)]
    events.sort()
    places: list[list[tuple[float, float, int]]] = []
    for ev in events:
        if places and ev[0] - places[-1][-1][0] < STOP_CLUSTER_M:
            places[-1].append(ev)
        else:
            places.append([ev])
    n = len(drives)
    return [(max(e[0] for e in p), sum(e[1] for e in p) / n, len({e[2] for e in p})) for p in places]


def average_profile(drives: list[Cycle]) -> Cycle:
    """The representative drive of a route: speed averaged by distance (name ``route-average``).

    1. Each drive's speed is resampled on a common distance grid (5 m), the drives' distances
       scaled to their mean length, and averaged: the mean speed at each place of the route.
    2. Averaging speeds removes the standing: a signal where some drives stop shows as a dip.
       Places where at least half of the drives stood become stops: the speed is capped by
       braking into and pulling away from the stop at 1.5 m/s^2, and the drive stands there.
    3. Distance is turned into time by the trapezoidal rule (each grid step at its mean speed).
       The standing time makes up the rest of the drives' mean duration, shared between the
       stops in proportion to the drives' mean standing time at each; with no such stop it is
       one standstill at the end. The trace is sampled at 1 s on that time base.

    The result covers the drives' mean length and lasts their mean duration (to 1 s).
    """
    if not drives:
        raise InputError("average_profile needs at least one drive")
    dt_s = drives[0].sample_time_s
    length = float(np.mean([c.distance_km * 1000.0 for c in drives]))
    duration = float(np.mean([c.duration_s for c in drives]))
    if length <= 0:
        raise InputError("average_profile: the drives do not move")
    grid = distance_grid(length, min(DISTANCE_GRID_M, length / 10.0))
    v = np.mean([speed_by_distance(c, grid, length) for c in drives], axis=0)
    v[0] = v[-1] = 0.0
    places = [p for p in _stop_places(drives, length) if p[2] >= 0.5 * len(drives) and 0.0 < p[0] < length]
    places = [p for p in places if 0 < int(np.argmin(np.abs(grid - p[0]))) < len(grid) - 1]
    stop_idx = [int(np.argmin(np.abs(grid - p[0]))) for p in places]
    for k in stop_idx:
        v = np.minimum(v, np.sqrt(2.0 * AVERAGE_STOP_ACCEL_MPS2 * np.abs(grid - grid[k])))
    v_mid = 0.5 * (v[1:] + v[:-1])
    t_move = np.concatenate([[0.0], np.cumsum(np.diff(grid) / np.maximum(v_mid, 1e-6))])
    standing = max(round(duration) - t_move[-1], 0.0)
    waits: dict[int, float] = {}
    for k, (_pos, wait_s, _count) in zip(stop_idx, places, strict=True):
        waits[k] = waits.get(k, 0.0) + wait_s
    total_wait = sum(waits.values())
    if total_wait <= 0:  # no common stop: the standing time is spent at the end
        waits, total_wait = {len(grid) - 1: 1.0}, 1.0
    times, speeds, shift = [], [], 0.0
    for k in range(len(grid)):
        times.append(t_move[k] + shift)
        speeds.append(v[k])
        if k in waits:
            shift += standing * waits[k] / total_wait
            times.append(t_move[k] + shift)
            speeds.append(0.0)
    times_a, speeds_a = np.array(times), np.array(speeds)
    keep = np.concatenate([[True], np.diff(times_a) > 1e-9])
    t_grid = np.arange(0.0, np.floor(times_a[-1] / dt_s + 1e-9) * dt_s + dt_s / 2, dt_s)
    v_t = np.interp(t_grid, times_a[keep], speeds_a[keep])
    v_t[-1] = 0.0
    grade = _mean_grade(drives, length, v_t, dt_s)
    return Cycle.from_arrays(
        "route-average",
        t_grid,
        v_t,
        grade,
        sample_time_s=dt_s,
        source=f"speed averaged by distance over {len(drives)} drives",
        metadata={"n_drives": len(drives), "length_m": round(length, 2), "stops": len(stop_idx)},
    )


def _mean_grade(drives: list[Cycle], length: float, v_t: np.ndarray, dt_s: float) -> np.ndarray:
    grid = distance_grid(length)
    grades = []
    for c in drives:
        s = distance_m(c) * (length / max(distance_m(c)[-1], 1e-9))
        keep = np.concatenate([[True], np.diff(s) > 1e-9])
        grades.append(np.interp(grid, s[keep], c.grade_pct[keep]))
    g = np.mean(grades, axis=0)
    s_t = np.concatenate([[0.0], np.cumsum(0.5 * (v_t[1:] + v_t[:-1]) * dt_s)])
    return np.interp(s_t, grid, g)
