"""Input features of the network, by name: one vocabulary for datasets, training and the policy.

The paper's set (Section III, Eq. 9a) is ``soc`` and the previewed accelerations ``accel_0`` ...
``accel_{N-1}`` (m/s^2). Richer sets may add the step's scalars (``speed_mps``, ``accel_mps2``,
``demand_torque_nm``, ``motor_speed_radps``, ``engine_speed_radps``, ``engine_on_time_s``) and
other previewed fields (``speed_i``, ``demand_torque_i``, ``motor_speed_i``, ``engine_speed_i``,
index i = 0 .. N-1, element 0 being this step). A feature vector is built in the order of the names, from an
observation (``FeatureExtractor``, the policy's per-step path) or from whole drives at once
(``feature_matrix``, for datasets). Nothing here needs torch.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hevmpc.errors import InputError
from hevmpc.policies.base import Observation

FloatArray = NDArray[np.float64]

SCALAR_FEATURES: dict[str, str] = {
    "soc": "soc",
    "speed_mps": "speed_mps",
    "accel_mps2": "accel_mps2",
    "demand_torque_nm": "demand_torque_nm",
    "motor_speed_radps": "motor_speed_radps",
    "engine_speed_radps": "engine_speed_radps",
    "engine_on_time_s": "engine_on_time_s",
}
"""Feature name -> attribute of ``Observation`` (``engine_on_time_s``: how long the engine has
run, 0 off; what a full-operation network needs to see the start it would cost)."""

PREVIEW_FEATURES: dict[str, str] = {
    "accel": "accel_mps2",
    "speed": "speed_mps",
    "demand_torque": "demand_torque_nm",
    "motor_speed": "motor_speed_radps",
    "engine_speed": "engine_speed_radps",
}
"""Prefix of ``PREFIX_i`` -> field of ``Preview`` (and of the simulator's preview windows)."""

_PREVIEW_NAME = re.compile(r"^(?P<prefix>[a-z_]+?)_(?P<index>\d+)$")


def paper_features(horizon: int) -> list[str]:
    """The paper's inputs: SOC(k) and the previewed accelerations a(k) .. a(k+N-1)."""
    return ["soc", *(f"accel_{i}" for i in range(horizon))]


def output_names(horizon: int) -> list[str]:
    """Dataset columns of the NMPC's optimal sequence u(k) .. u(k+N-1)."""
    return [f"u_{i}" for i in range(horizon)]


@dataclass(frozen=True)
class FeatureSource:
    """Where one feature comes from: an observation scalar, or element ``index`` of a preview."""

    name: str
    field: str
    index: int | None
    """None for a scalar of the step."""


def parse_feature(name: str) -> FeatureSource:
    """Where feature ``name`` comes from; an unknown name raises ``InputError`` listing the known ones."""
    if name in SCALAR_FEATURES:
        return FeatureSource(name, SCALAR_FEATURES[name], None)
    match = _PREVIEW_NAME.match(name)
    if match and match["prefix"] in PREVIEW_FEATURES:
        return FeatureSource(name, PREVIEW_FEATURES[match["prefix"]], int(match["index"]))
    known = [*SCALAR_FEATURES, *(f"{p}_<i>" for p in PREVIEW_FEATURES)]
    raise InputError(f"unknown feature {name!r} (known: {', '.join(known)})")


def parse_features(names: Sequence[str]) -> list[FeatureSource]:
    """Validate a feature list: known names, no duplicates, at least one."""
    if not names:
        raise InputError("the feature list is empty")
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise InputError(f"feature {name!r} appears twice")
        seen.add(name)
    return [parse_feature(n) for n in names]


def preview_length(names: Sequence[str]) -> int:
    """How many preview steps the features read (0 if none)."""
    indices = [s.index for s in parse_features(names) if s.index is not None]
    return max(indices) + 1 if indices else 0


class FeatureExtractor:
    """Fills a feature vector from an observation, in the given order, with few NumPy calls.

    Runs of consecutive preview elements of one field become one slice copy.
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self.sources = parse_features(names)
        self.preview_length = preview_length(names)
        scalars: list[tuple[int, str]] = []
        slices: list[tuple[int, int, str, int, int]] = []
        for dst, src in enumerate(self.sources):
            if src.index is None:
                scalars.append((dst, src.field))
                continue
            if slices:
                d0, d1, field, s0, s1 = slices[-1]
                if field == src.field and d1 == dst and s1 == src.index:
                    slices[-1] = (d0, d1 + 1, field, s0, s1 + 1)
                    continue
            slices.append((dst, dst + 1, src.field, src.index, src.index + 1))
        self._scalars = tuple(scalars)
        self._slices = tuple(slices)

    def __call__(self, obs: Observation, out: FloatArray) -> FloatArray:
        """Write the observation's features into ``out``, in order, and return it."""
        for dst, field in self._scalars:
            out[dst] = getattr(obs, field)
        preview = obs.preview
        for d0, d1, field, s0, s1 in self._slices:
            out[d0:d1] = getattr(preview, field)[s0:s1]
        return out


def feature_matrix(
    names: Sequence[str], scalars: Mapping[str, FloatArray], windows: Mapping[str, FloatArray]
) -> FloatArray:
    """Features of many steps at once.

    ``scalars`` maps an ``Observation`` attribute (``soc``, ``speed_mps``, ...) to one value per
    step; ``windows`` maps a ``Preview`` field to an (n_steps, horizon) array, row k holding steps
    k .. k+N-1 (``hevmpc.sim.simulator.preview_windows``).
    """
    sources = parse_features(names)
    n = len(next(iter(scalars.values()))) if scalars else len(next(iter(windows.values())))
    out = np.empty((n, len(sources)))
    for j, src in enumerate(sources):
        try:
            out[:, j] = scalars[src.field] if src.index is None else windows[src.field][:, src.index]
        except KeyError:
            raise InputError(f"feature {src.name!r}: no {src.field!r} values given") from None
        except IndexError:
            raise InputError(f"feature {src.name!r}: preview too short for element {src.index}") from None
    return out
