"""Forecasters: the next N steps' speed and acceleration from what the car has seen so far.

At step k the car knows the speed samples v_0 .. v_{k+1}: v_{k+1} is the end of the step the
driver now demands (the simulation is backward-facing, the current step's demand is the pedal),
so element 0 of a forecast, step k, is exact, as it is in the perfect preview. The forecaster
predicts the accelerations of steps k+1 .. k+N-1 and integrates them from v_{k+1}; a step's
speed is the mean of its two samples and its acceleration the forward difference, as in
``hevmpc.cycles.Cycle``. A forecast speed never goes below standstill.

Kinds (SPEC "Preview"):

- ``constant``: the speed held (acceleration 0 after this step).
- ``decay``: this step's acceleration decaying exponentially, a(k+j) = a(k) exp(-j dt / tau),
  tau fitted on training drives (``fit_decay``; default ``DEFAULT_DECAY_TIME_CONSTANT_S``).
- ``markov``: a Markov chain over (speed bin, acceleration bin) -> next acceleration bin, fitted
  on training drives (``fit_markov``); its forecast is the expected next acceleration iterated
  along the horizon (a mean-field reading of the expected value, cheap enough for every step)
  or, with ``sample=True``, a path drawn from the chain with a seeded generator.

A forecaster may carry state within a drive (the generator of a sampled chain); ``reset`` starts a
drive afresh. The route position (metres from the route's start) is passed where the route is
known; the kinds here do not use it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import accumulate

import numpy as np
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError

FloatArray = NDArray[np.float64]

DEFAULT_DECAY_TIME_CONSTANT_S = 2.34
"""tau of ``decay`` fitted on the built-in trained drives ``route-trained-01 .. 06`` at N = 10,
1 s sample time (``fit_decay`` picks 2.3435 s of its grid; docs/preview.md)."""
DECAY_TIME_CONSTANTS_S = tuple(float(x) for x in np.round(np.geomspace(0.25, 60.0, 121), 4))
"""Candidates ``fit_decay`` tries."""
STANDSTILL_MPS = 0.05
"""Below this a sample is standstill (the chain's own speed bin)."""
MARKOV_PRIOR_WEIGHT = 1.0
"""Pseudo-count a chain's row gives the decayed acceleration, so an unvisited state still has a
proper row (it then decays as ``decay`` does)."""


class Forecaster(ABC):
    """Next steps' speed and acceleration from the samples seen so far (module docstring)."""

    kind: str = "forecaster"
    sample_time_s: float | None = None
    """The sample time the forecaster was fitted for (None: any)."""
    route: str | None = None
    """The route it was fitted on (None: any drive)."""

    def reset(self) -> None:  # noqa: B027 - stateless forecasters need nothing here
        """Start a new drive."""

    @abstractmethod
    def future_accel(self, v_next: float, accel: float, steps: int, dt: float) -> list[float]:
        """Accelerations of the ``steps`` steps after the current one, from the speed at the end
        of the current step and its acceleration (the state every kind here reads)."""

    def forecast(
        self,
        speed_samples_mps: FloatArray,
        horizon: int,
        dt: float,
        position_m: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Steps k .. k+N-1's speed (mean of each step's samples) and acceleration from the
        samples v_0 .. v_{k+1} (``speed_samples_mps``, at least two); element 0 is step k."""
        del position_m  # known on a route; these kinds do not read it
        v_now = float(speed_samples_mps[-2])
        v_next = float(speed_samples_mps[-1])
        accel = (v_next - v_now) / dt
        return integrate(v_now, v_next, self.future_accel(v_next, accel, horizon - 1, dt), dt)

    def describe(self) -> dict[str, object]:
        """Settings that identify the forecaster in a summary."""
        return {"kind": self.kind}


def integrate(
    v_now: float, v_next: float, future_accel: list[float], dt: float
) -> tuple[FloatArray, FloatArray]:
    """The current step (``v_now`` to ``v_next``) and then the forecast accelerations integrated
    from ``v_next``, as step speeds and accelerations; a forecast stops, it never reverses."""
    accel = (v_next - v_now) / dt
    speed_out = [0.5 * (v_now + v_next)]
    accel_out = [accel]
    v = v_next
    for a in future_accel:
        v_end = v + a * dt
        if v_end < 0.0:
            v_end, a = 0.0, -v / dt
        speed_out.append(0.5 * (v + v_end))
        accel_out.append(a)
        v = v_end
    return np.array(speed_out), np.array(accel_out)


class ConstantForecaster(Forecaster):
    """The speed at the end of this step, held."""

    kind = "constant"

    def future_accel(self, v_next: float, accel: float, steps: int, dt: float) -> list[float]:
        """Zeros: the speed at the end of the current step held."""
        return [0.0] * steps


class DecayForecaster(Forecaster):
    """This step's acceleration decaying exponentially with time constant ``time_constant_s``."""

    kind = "decay"

    def __init__(self, time_constant_s: float = DEFAULT_DECAY_TIME_CONSTANT_S, **provenance: object) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise InputError(f"decay time constant {time_constant_s}: must be a positive number of seconds")
        self.time_constant_s = float(time_constant_s)
        self.provenance = dict(provenance)
        self.sample_time_s = provenance.get("sample_time_s")  # type: ignore[assignment]
        self.route = provenance.get("route")  # type: ignore[assignment]

    def future_accel(self, v_next: float, accel: float, steps: int, dt: float) -> list[float]:
        """The current acceleration times exp(-dt / tau) per step, m/s^2."""
        factor = math.exp(-dt / self.time_constant_s)
        out, a = [], accel
        for _ in range(steps):
            a *= factor
            out.append(a)
        return out

    def describe(self) -> dict[str, object]:
        """Settings that identify the forecaster in a summary."""
        return {"kind": self.kind, "time_constant_s": self.time_constant_s, **self.provenance}


@dataclass(frozen=True)
class MarkovBins:
    """The chain's state grid: standstill, then speed bins of ``speed_width_mps`` (the last open
    above), acceleration bins of ``accel_width_mps2`` centred on 0 up to +-``accel_max_mps2``."""

    speed_width_mps: float = 2.0
    speed_max_mps: float = 30.0
    accel_width_mps2: float = 0.5
    accel_max_mps2: float = 3.0

    @property
    def n_speed(self) -> int:
        """Number of speed bins, standstill included."""
        return 1 + round(self.speed_max_mps / self.speed_width_mps)

    @property
    def n_accel(self) -> int:
        """Number of acceleration bins (odd: one is centred on 0)."""
        return 1 + 2 * round(self.accel_max_mps2 / self.accel_width_mps2)

    @property
    def accel_centres(self) -> FloatArray:
        """Centre of each acceleration bin, m/s^2."""
        half = (self.n_accel - 1) // 2
        return np.asarray((np.arange(self.n_accel) - half) * self.accel_width_mps2, dtype=np.float64)

    def speed_bin(self, v: float) -> int:
        """Speed bin of ``v`` m/s (0: standstill)."""
        if v < STANDSTILL_MPS:
            return 0
        return min(1 + int(v / self.speed_width_mps), self.n_speed - 1)

    def accel_bin(self, a: float) -> int:
        """Acceleration bin of ``a`` m/s^2 (beyond the ends: the end bin)."""
        half = (self.n_accel - 1) // 2
        return min(max(round(a / self.accel_width_mps2) + half, 0), self.n_accel - 1)


@dataclass
class MarkovChain:
    """Counts of next-acceleration bins by (speed bin, acceleration bin), with what they were fitted
    on. ``transition`` is the row-normalised matrix (counts plus the prior), shape
    (n_speed, n_accel, n_accel); ``mean_next_accel`` the expected next acceleration of each state."""

    bins: MarkovBins
    counts: NDArray[np.int64]
    sum_next_accel: FloatArray
    """Sum of the observed next accelerations (not bin centres) of each state."""
    time_constant_s: float
    """The prior's decay (an unvisited state decays as ``decay`` does)."""
    sample_time_s: float
    route: str | None = None
    drives: list[str] = field(default_factory=list)

    def _prior_bins(self) -> tuple[FloatArray, NDArray[np.int_]]:
        decayed = self.bins.accel_centres * math.exp(-self.sample_time_s / self.time_constant_s)
        return decayed, np.array([self.bins.accel_bin(float(a)) for a in decayed])

    @property
    def transition(self) -> FloatArray:
        """Transition probabilities (counts plus the prior), (n_speed, n_accel, n_accel)."""
        _, prior_bin = self._prior_bins()
        p = self.counts.astype(float)
        p[:, np.arange(self.bins.n_accel), prior_bin] += MARKOV_PRIOR_WEIGHT
        return p / p.sum(axis=2, keepdims=True)

    @property
    def mean_next_accel(self) -> FloatArray:
        """Expected next acceleration of each (speed bin, acceleration bin) state, m/s^2."""
        decayed, _ = self._prior_bins()
        n = self.counts.sum(axis=2)
        return (self.sum_next_accel + MARKOV_PRIOR_WEIGHT * decayed[None, :]) / (n + MARKOV_PRIOR_WEIGHT)


class MarkovForecaster(Forecaster):
    """A Markov chain's forecast: the expected next acceleration iterated, or (``sample``) a path
    drawn from the chain with ``numpy.random.default_rng(seed)``, re-seeded at each ``reset``."""

    kind = "markov"

    def __init__(self, chain: MarkovChain, *, sample: bool = False, seed: int = 0) -> None:
        self.chain = chain
        self.sample = bool(sample)
        self.seed = int(seed)
        self.sample_time_s = chain.sample_time_s
        self.route = chain.route
        b = chain.bins
        self._bins = b
        self._mean = chain.mean_next_accel.tolist()
        self._cumulative = [[list(accumulate(row)) for row in plane] for plane in chain.transition.tolist()]
        self._centres = b.accel_centres.tolist()
        self.reset()

    def reset(self) -> None:
        """Re-seed the sampling generator with ``seed``."""
        self._rng = np.random.default_rng(self.seed)

    def future_accel(self, v_next: float, accel: float, steps: int, dt: float) -> list[float]:
        """The chain's expected (or sampled) accelerations of the next ``steps`` steps, m/s^2."""
        b = self._bins
        out: list[float] = []
        v, a = v_next, accel
        draws = self._rng.random(steps).tolist() if self.sample else None
        for j in range(steps):
            s, i = b.speed_bin(v), b.accel_bin(a)
            if draws is None:
                a = self._mean[s][i]
            else:
                row = self._cumulative[s][i]
                a = self._centres[min(bisect_right(row, draws[j] * row[-1]), len(row) - 1)]
            v = max(v + a * dt, 0.0)
            out.append(a)
        return out

    def describe(self) -> dict[str, object]:
        """Settings that identify the forecaster in a summary."""
        return {
            "kind": self.kind,
            "mode": "sampled" if self.sample else "expected",
            **({"seed": self.seed} if self.sample else {}),
            "route": self.chain.route,
            "sample_time_s": self.chain.sample_time_s,
            "drives": list(self.chain.drives),
        }


def _check_drives(drives: Sequence[Cycle]) -> float:
    if not drives:
        raise InputError("fitting a forecaster needs at least one drive")
    dt = drives[0].sample_time_s
    for cycle in drives:
        if abs(cycle.sample_time_s - dt) > 1e-12:
            raise InputError(f"drive {cycle.name!r}: sample time {cycle.sample_time_s} s, the others {dt} s")
    return float(dt)


def fit_markov(
    drives: Sequence[Cycle],
    bins: MarkovBins | None = None,
    *,
    time_constant_s: float = DEFAULT_DECAY_TIME_CONSTANT_S,
    route: str | None = None,
) -> MarkovChain:
    """Count, over the drives, each step's next acceleration by the state (speed at the step's
    start, previous step's acceleration)."""
    bins = bins or MarkovBins()
    dt = _check_drives(drives)
    counts = np.zeros((bins.n_speed, bins.n_accel, bins.n_accel), dtype=np.int64)
    sums = np.zeros((bins.n_speed, bins.n_accel))
    for cycle in drives:
        v = cycle.speed_mps
        a = np.diff(v) / dt
        for i in range(1, len(a)):
            s, j = bins.speed_bin(float(v[i])), bins.accel_bin(float(a[i - 1]))
            counts[s, j, bins.accel_bin(float(a[i]))] += 1
            sums[s, j] += a[i]
    return MarkovChain(bins, counts, sums, float(time_constant_s), dt, route, [c.name for c in drives])


def true_future(cycle: Cycle, horizon: int) -> FloatArray:
    """The true step speeds of steps k .. k+N-1 for every step k, (n_steps, N), NaN past the end."""
    speed = cycle.mean_speed_mps
    n = len(speed)
    padded = np.concatenate([speed, np.full(horizon - 1, np.nan)])
    return np.lib.stride_tricks.sliding_window_view(padded, horizon)[:n]


def forecast_drive(
    forecaster: Forecaster, cycle: Cycle, horizon: int, *, route_known: bool = False
) -> tuple[FloatArray, FloatArray]:
    """Every step's forecast over a drive, (n_steps, N) speeds and accelerations; row k reads only
    samples 0 .. k+1. ``route_known``: pass the distance driven as the route position."""
    v = cycle.speed_mps
    dt = float(cycle.sample_time_s)
    n = cycle.n_steps
    position = np.concatenate([[0.0], np.cumsum(cycle.mean_speed_mps) * dt]) if route_known else None
    speed = np.empty((n, horizon))
    accel = np.empty((n, horizon))
    forecaster.reset()
    for k in range(n):
        pos = float(position[k + 1]) if position is not None else None
        speed[k], accel[k] = forecaster.forecast(v[: k + 2], horizon, dt, pos)
    return speed, accel


def forecast_rmse_mps(forecast_speed: FloatArray, cycle: Cycle) -> list[float]:
    """Speed RMSE of each horizon element over the steps whose true future exists."""
    truth = true_future(cycle, forecast_speed.shape[1])
    err = (forecast_speed - truth) ** 2
    return [
        float(np.sqrt(np.nanmean(err[:, j]))) if np.isfinite(err[:, j]).any() else 0.0
        for j in range(err.shape[1])
    ]


def fit_decay(drives: Sequence[Cycle], horizon: int = 10, *, route: str | None = None) -> DecayForecaster:
    """The time constant (of ``DECAY_TIME_CONSTANTS_S``) with the least speed error over the
    horizon's forecast steps on the drives (all steps pooled)."""
    dt = _check_drives(drives)
    best: tuple[float, float] | None = None
    truths = [true_future(c, horizon)[:, 1:] for c in drives]
    for tau in DECAY_TIME_CONSTANTS_S:
        f = DecayForecaster(tau)
        sq, count = 0.0, 0
        for cycle, truth in zip(drives, truths, strict=True):
            speed, _ = forecast_drive(f, cycle, horizon)
            err = (speed[:, 1:] - truth) ** 2
            sq += float(np.nansum(err))
            count += int(np.isfinite(err).sum())
        mse = sq / max(count, 1)
        if best is None or mse < best[1]:
            best = (tau, mse)
    assert best is not None
    return DecayForecaster(
        best[0], sample_time_s=dt, route=route, horizon_fitted=horizon, drives=[c.name for c in drives]
    )
