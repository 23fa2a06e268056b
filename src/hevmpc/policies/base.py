"""One interface for every strategy: an observation in, a torque split out.

A policy is built once for a vehicle, ``reset`` before each drive (it may carry state within a
drive, never across a reset) and asked ``decide(obs)`` once per step by the one simulator in
``hevmpc.sim``; it declares the preview it needs (``preview_steps``), which the simulator reads.
The observation carries the battery SOC, the step's speed, acceleration, demanded shaft torque
and shaft speed, and a preview of the next N steps (the cycle's true steps, the paper's
assumption, or a forecast: ``hevmpc.preview``), padded with
standstill after the end of the cycle.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hevmpc.vehicle.vehicle import Vehicle

FloatArray = NDArray[np.float64]


class Preview:
    """Steps k .. k+N-1 of the drive, as read-only views into the prepared drive.

    Each field is an array of length N, made on first access (most strategies read few)."""

    __slots__ = ("_k", "_windows")

    def __init__(self, windows: dict[str, np.ndarray], k: int) -> None:
        self._windows = windows
        self._k = k

    def _row(self, name: str) -> FloatArray:
        return self._windows[name][self._k]

    accel_mps2 = property(lambda self: self._row("accel_mps2"))
    speed_mps = property(lambda self: self._row("speed_mps"))
    demand_torque_nm = property(lambda self: self._row("demand_torque_nm"))
    motor_speed_radps = property(lambda self: self._row("motor_speed_radps"))
    engine_speed_radps = property(lambda self: self._row("engine_speed_radps"))
    motor_max_generator_torque_nm = property(lambda self: self._row("motor_max_generator_torque_nm"))
    engine_max_torque_nm = property(lambda self: self._row("engine_max_torque_nm"))
    motor_max_torque_nm = property(lambda self: self._row("motor_max_torque_nm"))
    moving = property(lambda self: self._row("moving"))

    @property
    def horizon(self) -> int:
        """N: the steps in the preview."""
        return int(self._windows["accel_mps2"].shape[1])


PREVIEW_FIELDS: tuple[str, ...] = (
    "accel_mps2",
    "speed_mps",
    "demand_torque_nm",
    "motor_speed_radps",
    "engine_speed_radps",
    "motor_max_generator_torque_nm",
    "engine_max_torque_nm",
    "motor_max_torque_nm",
    "moving",
)
"""``Preview``'s fields, in this order: the windows the simulator prepares and the order of the
PIL's and the compiled policies' observation message (``hevmpc.policies.c_sources``)."""


@dataclass(frozen=True, slots=True)
class Observation:
    """What a policy sees at step k: the state, the step's demand and limits, and the preview."""

    step: int
    soc: float
    speed_mps: float
    accel_mps2: float
    demand_torque_nm: float
    motor_speed_radps: float
    engine_speed_radps: float
    engine_max_torque_nm: float
    motor_max_torque_nm: float
    moving: bool
    preview: Preview
    """Preview of steps k .. k+N-1 (element 0 is this step): the true steps, or a forecast."""
    engine_on_time_s: float = 0.0
    """How long the engine has run without a stop before this step, s (0: it is off); what the
    plant's minimum on-time reads (``Plant.may_stop``). In ``paper`` operation the engine counts
    as on whenever the car moves."""


@dataclass(frozen=True, slots=True)
class Decision:
    """The strategy's request for one step: the split and, in full-hybrid operation, the engine
    state (the plant applies what is feasible and flags the rest, ``hevmpc.vehicle.plant``)."""

    u: float
    """Split Te / Td. In ``paper`` operation in [0, 1]; in ``full`` operation with the engine on
    from max(0, 1 - Tm_max/Td) up to the engine's full load or the motor's generating and battery
    limits, above 1 charging the battery (load-point shifting), 0 an idling engine. Ignored while
    braking, at standstill and with the engine off (the motor then drives alone)."""
    fallback: bool = False
    """True when the strategy could not decide as designed (solver failure, input out of range)."""
    engine_on: bool | None = None
    """Requested engine state (``full`` operation; the ``paper`` plant ignores it: its engine runs
    whenever the car drives). None: as the paper's operation implies, on in traction, off while
    braking once the minimum on-time allows; False: engine off, the motor alone (u ignored); True:
    engine on, also while braking (declutched, idling). At standstill the engine is off whatever
    is asked."""


class Policy(ABC):
    """A torque-split strategy. Subclasses set ``name`` and implement ``decide``."""

    name: str = "policy"

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle

    @property
    def preview_steps(self) -> int:
        """Steps of preview the policy reads (element 0 is the current step); the simulator
        builds that many. Causal strategies read only the current step."""
        return 1

    def reset(self) -> None:  # noqa: B027 - stateless policies need nothing here
        """Forget everything from a previous drive."""

    @abstractmethod
    def decide(self, obs: Observation) -> Decision:
        """The split u in [0, 1] for this step."""

    def describe(self) -> dict[str, object]:
        """Settings that identify this policy in a summary."""
        return {}
