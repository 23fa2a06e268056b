"""``nn``: a small network forecasting the next speeds, with the route position where known.

Inputs at step k (the samples v_0 .. v_{k+1} seen): the speed v_{k+1}, the last ``HISTORY``
step accelerations a_k, a_{k-1}, ... (zero before the drive's start) and, on a known route, the
position along it (a flag, position / route length and its first ``POSITION_HARMONICS`` sine and
cosine harmonics: traffic lights and bends sit at fixed places); off the route those are zero.
Outputs: the sample speeds v_{k+2} .. v_{k+N} relative to v_{k+1}, whose differences are the
forecast accelerations. One tanh hidden layer, fitted with full-batch Adam on the squared speed
error (NumPy only: a forecaster sits below the learning code, ``docs/architecture.md``), on the
training drives twice, with and without the position, so that it also serves off the route.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.preview.forecasters import FloatArray, Forecaster, integrate

HISTORY = 5
POSITION_HARMONICS = 3
HIDDEN = 32
FIT_ITERATIONS = 3000
LEARNING_RATE = 3e-3
WEIGHT_DECAY = 1e-5
SPEED_SCALE_MPS = 20.0
"""Inputs and outputs in units of this speed (and of 1 m/s^2 for accelerations): order one."""


def _position_features(position_m: float | None, route_length_m: float) -> list[float]:
    if position_m is None or route_length_m <= 0:
        return [0.0] * (2 + 2 * POSITION_HARMONICS)
    x = position_m / route_length_m
    out = [1.0, x]
    for m in range(1, POSITION_HARMONICS + 1):
        out += [math.sin(2 * math.pi * m * x), math.cos(2 * math.pi * m * x)]
    return out


def _features(samples: FloatArray, dt: float, position_m: float | None, route_length_m: float) -> list[float]:
    v_next = float(samples[-1])
    recent = samples[-(HISTORY + 1) :]
    accel = (np.diff(recent) / dt)[::-1].tolist()
    accel += [0.0] * (HISTORY - len(accel))
    return [v_next / SPEED_SCALE_MPS, *accel, *_position_features(position_m, route_length_m)]


class NeuralForecaster(Forecaster):
    """A fitted network's forecast (module docstring); ``horizon_fitted`` steps, a longer horizon
    holds the last forecast speed."""

    kind = "nn"

    def __init__(self, weights: dict[str, FloatArray], **provenance: Any) -> None:
        self.w1 = np.asarray(weights["w1"], dtype=float)
        self.b1 = np.asarray(weights["b1"], dtype=float)
        self.w2 = np.asarray(weights["w2"], dtype=float)
        self.b2 = np.asarray(weights["b2"], dtype=float)
        self.mean = np.asarray(weights["input_mean"], dtype=float)
        self.scale = np.asarray(weights["input_scale"], dtype=float)
        n_in = 1 + HISTORY + 2 + 2 * POSITION_HARMONICS
        if self.w1.shape != (n_in, self.b1.shape[0]) or self.w2.shape != (self.b1.shape[0], self.b2.shape[0]):
            raise ValueError(
                f"weights of shapes {self.w1.shape}, {self.w2.shape}: not a {n_in}-input network"
            )
        if self.mean.shape != (n_in,) or self.scale.shape != (n_in,) or not (self.scale > 0).all():
            raise ValueError("input normalisation of the wrong shape or not positive")
        for array in (self.w1, self.b1, self.w2, self.b2, self.mean):
            if not np.isfinite(array).all():
                raise ValueError("non-finite weights")
        self.horizon_fitted = self.b2.shape[0] + 1
        self.route_length_m = float(provenance.get("route_length_m") or 0.0)
        self.provenance = dict(provenance)
        self.sample_time_s = provenance.get("sample_time_s")
        self.route = provenance.get("route")

    def weights(self) -> dict[str, FloatArray]:
        """The network's arrays by name: weights, biases and the input normalisation."""
        return {
            "w1": self.w1,
            "b1": self.b1,
            "w2": self.w2,
            "b2": self.b2,
            "input_mean": self.mean,
            "input_scale": self.scale,
        }

    def future_accel(self, v_next: float, accel: float, steps: int, dt: float) -> list[float]:
        """Not available: the network reads the speed history (use ``forecast``)."""
        raise NotImplementedError("the network reads the history: use forecast")

    def forecast(
        self,
        speed_samples_mps: FloatArray,
        horizon: int,
        dt: float,
        position_m: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """As ``Forecaster.forecast``, from the network's speed rises (then 0 m/s^2 past its horizon)."""
        v_now = float(speed_samples_mps[-2])
        v_next = float(speed_samples_mps[-1])
        x = (
            np.array(_features(speed_samples_mps, dt, position_m, self.route_length_m)) - self.mean
        ) / self.scale
        rise = (np.tanh(x @ self.w1 + self.b1) @ self.w2 + self.b2) * SPEED_SCALE_MPS
        speeds = [v_next, *(v_next + rise).tolist()]
        accel = [(speeds[j + 1] - speeds[j]) / dt for j in range(len(speeds) - 1)]
        steps = horizon - 1
        accel = (accel + [0.0] * max(steps - len(accel), 0))[:steps]
        return integrate(v_now, v_next, accel, dt)

    def describe(self) -> dict[str, object]:
        """Settings that identify the forecaster in a summary."""
        return {"kind": self.kind, **self.provenance}


def _route_length_m(cycle: Cycle) -> float:
    value = cycle.metadata.get("length_m")
    return float(value) if isinstance(value, int | float) else 0.0


def _training_rows(
    drives: Sequence[Cycle], horizon: int, route_length_m: float, with_position: bool
) -> tuple[FloatArray, FloatArray]:
    xs, ys = [], []
    for cycle in drives:
        v = cycle.speed_mps
        dt = float(cycle.sample_time_s)
        position = np.concatenate([[0.0], np.cumsum(cycle.mean_speed_mps) * dt])
        for k in range(cycle.n_steps - horizon + 1):
            samples = v[: k + 2]
            pos = float(position[k + 1]) if with_position else None
            xs.append(_features(samples, dt, pos, route_length_m))
            ys.append((v[k + 2 : k + horizon + 1] - v[k + 1]) / SPEED_SCALE_MPS)
    return np.array(xs), np.array(ys)


def fit_neural(
    drives: Sequence[Cycle],
    horizon: int = 10,
    *,
    route: str | None = None,
    seed: int = 0,
    iterations: int = FIT_ITERATIONS,
) -> NeuralForecaster:
    """Fit the network on the drives (module docstring), seeded; ``route`` names the route whose
    position it reads (route length from the drives' ``length_m`` metadata, else their longest
    distance)."""
    if not drives:
        raise InputError("fitting a forecaster needs at least one drive")
    if horizon < 2:
        raise InputError(f"horizon {horizon}: the nn forecaster needs at least 2")
    lengths = [_route_length_m(c) for c in drives]
    route_length = max(lengths) if max(lengths) > 0 else max(c.distance_km * 1000.0 for c in drives)
    with_pos = _training_rows(drives, horizon, route_length, True) if route else None
    off = _training_rows(drives, horizon, route_length, False)
    x = np.vstack([off[0], with_pos[0]]) if with_pos else off[0]
    y = np.vstack([off[1], with_pos[1]]) if with_pos else off[1]
    if len(x) == 0:
        raise InputError(f"drives shorter than the horizon {horizon}: nothing to fit")
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    xn = (x - mean) / scale
    rng = np.random.default_rng(seed)
    n_in, n_out = x.shape[1], y.shape[1]
    params = [
        rng.normal(0.0, 1.0 / math.sqrt(n_in), (n_in, HIDDEN)),
        np.zeros(HIDDEN),
        rng.normal(0.0, 1.0 / math.sqrt(HIDDEN), (HIDDEN, n_out)),
        np.zeros(n_out),
    ]
    m = [np.zeros_like(p) for p in params]
    s = [np.zeros_like(p) for p in params]
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    n = len(xn)
    for t in range(1, iterations + 1):
        w1, b1, w2, b2 = params
        h = np.tanh(xn @ w1 + b1)
        err = h @ w2 + b2 - y
        g_out = 2.0 * err / (n * n_out)
        g_w2 = h.T @ g_out + WEIGHT_DECAY * w2
        g_b2 = g_out.sum(axis=0)
        g_h = (g_out @ w2.T) * (1.0 - h * h)
        g_w1 = xn.T @ g_h + WEIGHT_DECAY * w1
        g_b1 = g_h.sum(axis=0)
        for i, g in enumerate((g_w1, g_b1, g_w2, g_b2)):
            m[i] = beta1 * m[i] + (1 - beta1) * g
            s[i] = beta2 * s[i] + (1 - beta2) * g * g
            params[i] = params[i] - LEARNING_RATE * (m[i] / (1 - beta1**t)) / (
                np.sqrt(s[i] / (1 - beta2**t)) + eps
            )
    weights = {
        "w1": params[0],
        "b1": params[1],
        "w2": params[2],
        "b2": params[3],
        "input_mean": mean,
        "input_scale": scale,
    }
    return NeuralForecaster(
        weights,
        sample_time_s=float(drives[0].sample_time_s),
        route=route,
        route_length_m=route_length if route else 0.0,
        horizon_fitted=horizon,
        seed=seed,
        drives=[c.name for c in drives],
    )
