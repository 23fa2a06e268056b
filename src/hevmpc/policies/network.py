"""A trained policy's network as plain NumPy: the POLICY_DIR format, loading and evaluation.

POLICY_DIR (SPEC: Policies) holds

- ``weights.npz``: ``W0`` .. ``W{L}`` (out x in) and ``b0`` .. ``b{L}`` of the affine layers, and
  the normalisation ``x_center``, ``x_gain``, ``y_center``, ``y_gain``;
- ``policy.json``: ``features`` (names in order), ``input_ranges`` (the training data's
  [min, max] per feature), ``horizon``, ``outputs``, ``hidden_layers``, ``activation``,
  ``ood_margin``, ``ood`` (the out-of-distribution detector), the training data hash,
  hyper-parameters, errors and the structure search.

With the Mahalanobis detector, ``weights.npz`` also holds ``ood_mean`` (the training inputs' mean
in the normalised space x_n) and ``ood_precision`` (the inverse of their covariance plus
``ood.ridge`` x I): ``distance_sq(x) = (x_n - mean)' precision (x_n - mean)``, compared with
``ood.threshold`` (policy.json).

The network is the paper's Eq. 10 with MATLAB's mapminmax normalisation on both sides:

    x_n = (x - x_center) * x_gain                 (each feature onto [-1, 1] over its range)
    h   = tanh(W_l h + b_l),  l = 0 .. L-1,  h = x_n at the start
    u   = (W_L h + b_L) / y_gain + y_center

This module is all that inference needs; it imports neither torch nor the training code.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.errors import InputError
from hevmpc.policies.features import output_names, parse_features

FloatArray = NDArray[np.float64]

POLICY_JSON = "policy.json"
WEIGHTS_FILE = "weights.npz"
FORMAT = "hevmpc-policy"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("features", "input_ranges", "horizon", "outputs", "hidden_layers", "activation")


def minmax_normalisation(values: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Center and gain that map each column's [min, max] onto [-1, 1]; gain 1 for a constant."""
    lo, hi = values.min(axis=0), values.max(axis=0)
    span = hi - lo
    gain = np.where(span > 0, 2.0 / np.where(span > 0, span, 1.0), 1.0)
    return 0.5 * (lo + hi), gain


@dataclass(frozen=True)
class Network:
    """Weights and normalisation of a tanh MLP, with the names of what goes in and out."""

    features: tuple[str, ...]
    horizon: int
    weights: tuple[FloatArray, ...]
    """W0 .. W{L}, each (out, in)."""
    biases: tuple[FloatArray, ...]
    x_center: FloatArray
    x_gain: FloatArray
    y_center: FloatArray
    y_gain: FloatArray
    input_ranges: FloatArray
    """(n_in, 2): the training data's [min, max] per feature."""
    info: dict[str, Any] = field(default_factory=dict, repr=False)
    """The rest of policy.json (training data, hyper-parameters, errors, ...)."""
    ood_mean: FloatArray | None = None
    """(n_in,): the training inputs' mean in the normalised space (Mahalanobis detector)."""
    ood_precision: FloatArray | None = None
    """(n_in, n_in): the inverse of their regularised covariance, symmetric positive definite."""

    def __post_init__(self) -> None:
        n_in, n_out = len(self.features), self.horizon
        sizes = [n_in, *(w.shape[0] for w in self.weights)]
        problems = []
        if len(self.weights) != len(self.biases) or not self.weights:
            problems.append("one bias per weight matrix needed")
        else:
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                if w.ndim != 2 or w.shape[1] != sizes[i] or b.shape != (w.shape[0],):
                    problems.append(f"layer {i}: W{i} {w.shape}, b{i} {b.shape} do not chain from {sizes[i]}")
            if sizes[-1] != n_out:
                problems.append(f"last layer gives {sizes[-1]} outputs, horizon is {n_out}")
        for name, arr, n in (
            ("x_center", self.x_center, n_in),
            ("x_gain", self.x_gain, n_in),
            ("y_center", self.y_center, n_out),
            ("y_gain", self.y_gain, n_out),
        ):
            if arr.shape != (n,):
                problems.append(f"{name} has shape {arr.shape}, expected ({n},)")
        if self.input_ranges.shape != (n_in, 2):
            problems.append(f"input_ranges has shape {self.input_ranges.shape}, expected ({n_in}, 2)")
        if (self.ood_mean is None) != (self.ood_precision is None):
            problems.append("ood_mean and ood_precision come together")
        elif (
            self.ood_mean is not None
            and self.ood_precision is not None
            and (self.ood_mean.shape != (n_in,) or self.ood_precision.shape != (n_in, n_in))
        ):
            problems.append(
                f"ood_mean {self.ood_mean.shape} / ood_precision {self.ood_precision.shape}: "
                f"expected ({n_in},) / ({n_in}, {n_in})"
            )
        arrays = [*self.weights, *self.biases, self.x_center, self.x_gain, self.y_center, self.y_gain]
        arrays += [a for a in (self.ood_mean, self.ood_precision) if a is not None]
        if not all(np.isfinite(a).all() for a in arrays):
            problems.append("weights or normalisation are not all finite")
        if problems:
            raise InputError("policy network: " + "; ".join(problems))

    @property
    def n_inputs(self) -> int:
        """Number of input features."""
        return len(self.features)

    @property
    def hidden_layers(self) -> list[int]:
        """Neurons of each hidden layer, input side first."""
        return [int(w.shape[0]) for w in self.weights[:-1]]

    def forward(self, x: FloatArray) -> FloatArray:
        """Network output u(k) .. u(k+N-1) for raw features, one row per sample (no safety layer)."""
        h = (np.atleast_2d(np.asarray(x, dtype=np.float64)) - self.x_center) * self.x_gain
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = np.tanh(h @ w.T + b)
        y = (h @ self.weights[-1].T + self.biases[-1]) / self.y_gain + self.y_center
        return y if np.ndim(x) > 1 else y[0]

    def folded(self) -> tuple[list[FloatArray], list[FloatArray]]:
        """The same network with the normalisation folded into the first and last layer:
        raw features in, u out, for the per-step path."""
        weights = [w.copy() for w in self.weights]
        biases = [b.copy() for b in self.biases]
        # W (x - c) g + b = (W diag(g)) x + (b - W (c g))
        biases[0] = biases[0] - weights[0] @ (self.x_center * self.x_gain)
        weights[0] = weights[0] * self.x_gain
        # (W h + b) / gy + cy
        weights[-1] = weights[-1] / self.y_gain[:, None]
        biases[-1] = biases[-1] / self.y_gain + self.y_center
        return weights, biases

    def normalise(self, x: FloatArray) -> FloatArray:
        """Raw features (rows) onto the network's input scale x_n = (x - x_center) * x_gain."""
        return (np.asarray(x, dtype=np.float64) - self.x_center) * self.x_gain

    def distance_sq(self, x: FloatArray) -> FloatArray:
        """Squared Mahalanobis distance of raw features (rows) from the training inputs, in the
        normalised space; needs ``ood_mean`` and ``ood_precision``."""
        if self.ood_mean is None or self.ood_precision is None:
            raise InputError("policy network: no Mahalanobis detector (ood_mean, ood_precision)")
        z = np.atleast_2d(self.normalise(x)) - self.ood_mean
        d2 = np.einsum("ij,jk,ik->i", z, self.ood_precision, z)
        return d2 if np.ndim(x) > 1 else d2[0]

    def folded_distance(self) -> FloatArray:
        """(n_in, n_in + 1) matrix [A | a] with distance_sq(x) = |A x + a|^2 for raw features x:
        the precision's Cholesky factor with the normalisation folded in, for the per-step path."""
        if self.ood_mean is None or self.ood_precision is None:
            raise InputError("policy network: no Mahalanobis detector (ood_mean, ood_precision)")
        # precision = L L', so z' P z = |L' z|^2, z = x * g - (c * g + mean)
        upper = np.linalg.cholesky(self.ood_precision).T
        a = upper * self.x_gain
        return np.column_stack([a, -upper @ (self.x_center * self.x_gain + self.ood_mean)])

    def widened_ranges(self, margin: float) -> tuple[FloatArray, FloatArray]:
        """input_ranges widened on each side by ``margin`` times the range's width."""
        lo, hi = self.input_ranges[:, 0], self.input_ranges[:, 1]
        pad = margin * (hi - lo)
        return lo - pad, hi + pad

    def policy_json(self) -> dict[str, Any]:
        """The content of ``policy.json``: format, features, ranges, structure and the rest of ``info``."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "features": list(self.features),
            "input_ranges": self.input_ranges.tolist(),
            "horizon": self.horizon,
            "outputs": output_names(self.horizon),
            "hidden_layers": self.hidden_layers,
            "activation": "tanh",
            "normalisation": "mapminmax: x_n = (x - x_center) * x_gain; u = y_n / y_gain + y_center",
            "weights_file": WEIGHTS_FILE,
            **self.info,
        }

    def save(self, directory: str | Path) -> None:
        """Write weights.npz and policy.json into an existing folder."""
        directory = Path(directory)
        arrays: dict[str, FloatArray] = {
            "x_center": self.x_center,
            "x_gain": self.x_gain,
            "y_center": self.y_center,
            "y_gain": self.y_gain,
        }
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"W{i}"], arrays[f"b{i}"] = w, b
        if self.ood_mean is not None and self.ood_precision is not None:
            arrays["ood_mean"], arrays["ood_precision"] = self.ood_mean, self.ood_precision
        weights_path = directory / WEIGHTS_FILE
        np.savez(weights_path, allow_pickle=False, **arrays)
        meta = self.policy_json()
        meta["weights_sha256"] = hashlib.sha256(weights_path.read_bytes()).hexdigest()
        tmp = directory / f".{POLICY_JSON}.tmp"
        tmp.write_text(json.dumps(meta, indent=2) + "\n")
        os.replace(tmp, directory / POLICY_JSON)

    @classmethod
    def load(cls, directory: str | Path) -> Network:
        """Read a POLICY_DIR; a missing folder, file, key or array is an InputError."""
        directory = Path(directory)
        if not directory.is_dir():
            raise InputError(f"{directory}: policy folder does not exist")
        meta_path = directory / POLICY_JSON
        if not meta_path.is_file():
            raise InputError(f"{meta_path}: missing (not a trained policy folder?)")
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{meta_path}: not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise InputError(f"{meta_path}: expected a JSON object")
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise InputError(f"{meta_path}: missing key(s) {', '.join(missing)}")
        if meta["activation"] != "tanh":
            raise InputError(f"{meta_path}: activation {meta['activation']!r} (only 'tanh' is known)")
        try:
            parse_features(meta["features"])
        except InputError as exc:
            raise InputError(f"{meta_path}: features: {exc}") from None
        weights_name = str(meta.get("weights_file", WEIGHTS_FILE))
        if Path(weights_name).name != weights_name:
            raise InputError(f"{meta_path}: weights_file {weights_name!r} must be a file name in the folder")
        weights_path = directory / weights_name
        if not weights_path.is_file():
            raise InputError(f"{weights_path}: missing")
        try:
            with np.load(weights_path, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k], dtype=np.float64) for k in data.files}
        except (OSError, ValueError) as exc:
            raise InputError(f"{weights_path}: not a readable .npz file ({exc})") from None
        n_layers = len(meta["hidden_layers"]) + 1
        needed = [f"{p}{i}" for i in range(n_layers) for p in ("W", "b")]
        needed += ["x_center", "x_gain", "y_center", "y_gain"]
        absent = [k for k in needed if k not in arrays]
        if absent:
            raise InputError(f"{weights_path}: missing array(s) {', '.join(absent)}")
        info = {k: v for k, v in meta.items() if k not in _DERIVED_KEYS}
        try:
            network = cls(
                features=tuple(meta["features"]),
                horizon=int(meta["horizon"]),
                weights=tuple(arrays[f"W{i}"] for i in range(n_layers)),
                biases=tuple(arrays[f"b{i}"] for i in range(n_layers)),
                x_center=arrays["x_center"],
                x_gain=arrays["x_gain"],
                y_center=arrays["y_center"],
                y_gain=arrays["y_gain"],
                input_ranges=np.asarray(meta["input_ranges"], dtype=np.float64),
                info=info,
                ood_mean=arrays.get("ood_mean"),
                ood_precision=arrays.get("ood_precision"),
            )
        except (InputError, ValueError, TypeError) as exc:
            raise InputError(f"{directory}: {exc}") from None
        if network.hidden_layers != list(meta["hidden_layers"]):
            raise InputError(f"{meta_path}: hidden_layers {meta['hidden_layers']} do not match the weights")
        return network


_DERIVED_KEYS = frozenset(
    {
        "format",
        "format_version",
        "features",
        "input_ranges",
        "horizon",
        "outputs",
        "hidden_layers",
        "activation",
        "normalisation",
        "weights_file",
    }
)


def random_network(
    features: Sequence[str],
    horizon: int,
    hidden: Sequence[int],
    input_ranges: FloatArray,
    rng: np.random.Generator,
    info: dict[str, Any] | None = None,
) -> Network:
    """A network with random weights over given input ranges (for tests and export checks)."""
    sizes = [len(features), *hidden, horizon]
    weights = tuple(rng.normal(0.0, 1.0 / np.sqrt(a), size=(b, a)) for a, b in itertools.pairwise(sizes))
    biases = tuple(rng.normal(0.0, 0.1, size=b) for b in sizes[1:])
    ranges = np.asarray(input_ranges, dtype=np.float64)
    center, gain = minmax_normalisation(ranges.T)
    return Network(
        features=tuple(features),
        horizon=horizon,
        weights=weights,
        biases=biases,
        x_center=center,
        x_gain=gain,
        y_center=np.full(horizon, 0.5),
        y_gain=np.full(horizon, 2.0),
        input_ranges=ranges,
        info=dict(info or {}),
    )
