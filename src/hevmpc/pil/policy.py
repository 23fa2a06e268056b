"""``PilPolicy``: a ``Policy`` whose decisions come from a controller process.

In the one closed loop (``hevmpc.sim.simulate``) the plant stays in Python; each step the
observation goes down the pipe and the target's decision comes back and drives the plant. The
same observation is also handed to *shadows* (the host build of the same C, and the Python
policy), whose decisions are only recorded: so the target, the host build and the Python policy
are compared on identical inputs, step by step, without the comparison changing the run.

Everything a report needs is kept per step: the packed observation, the target's reply (u,
the engine state, timing, what decided) and its state before the step (for an exact replay), and
the shadows' u and engine state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from hevmpc.pil.process import ControllerProcess, Reply
from hevmpc.pil.protocol import ENGINE_STATES, FloatArray
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.vehicle.vehicle import Vehicle


class Shadow(Protocol):
    """Something that decides on the same observations without driving the plant."""

    def reset(self) -> None:
        """Forget the previous drive."""
        ...

    def decide(self, obs: Observation, packed: FloatArray) -> tuple[float, float, int]:
        """(u, elapsed_us on its machine, NaN if not measured, the engine state's code in
        ``ENGINE_STATES``)."""
        ...


class ProcessShadow:
    """Another build of the controller (the host's), asked the same observation."""

    def __init__(self, process: ControllerProcess) -> None:
        self.process = process

    def reset(self) -> None:
        """Reset the controller process."""
        self.process.reset()

    def decide(self, obs: Observation, packed: FloatArray) -> tuple[float, float, int]:
        """The process's u, its own time of the step in us and its engine state."""
        reply = self.process.step(packed)
        return reply.u, reply.elapsed_us, reply.engine


class PolicyShadow:
    """A Python policy, asked the same observation."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy

    def reset(self) -> None:
        """Reset the policy."""
        self.policy.reset()

    def decide(self, obs: Observation, packed: FloatArray) -> tuple[float, float, int]:
        """The policy's u, NaN for the time (not measured), its engine state."""
        decision = self.policy.decide(obs)
        return decision.u, float("nan"), ENGINE_STATES.index(decision.engine_on)


@dataclass
class StepRecord:
    """One step: the packed observation, the controller's state before it, its reply, the shadows' answers."""

    observation: FloatArray
    state_before: FloatArray
    reply: Reply
    shadows: dict[str, tuple[float, float, int]] = field(default_factory=dict)


class PilPolicy(Policy):
    """Forwards ``decide`` to a controller process; records every step."""

    def __init__(
        self,
        vehicle: Vehicle,
        process: ControllerProcess,
        name: str,
        shadows: Mapping[str, Shadow] | None = None,
        describe: dict[str, object] | None = None,
    ) -> None:
        super().__init__(vehicle)
        self.process = process
        self.name = name
        self.shadows = dict(shadows or {})
        self._describe = dict(describe or {})
        self.records: list[StepRecord] = []
        self._state = np.zeros(process.layout.state_doubles)

    def reset(self) -> None:
        """Reset the controller and every shadow, and drop the records."""
        self.records = []
        self._state = self.process.reset().state
        for shadow in self.shadows.values():
            shadow.reset()

    def decide(self, obs: Observation) -> Decision:
        """Send the observation to the controller, record its reply and the shadows' answers; its decision."""
        packed = self.process.layout.pack_observation(obs)
        reply = self.process.step(packed)
        record = StepRecord(packed, self._state, reply)
        self.records.append(record)
        self._state = reply.state
        for name, shadow in self.shadows.items():
            record.shadows[name] = shadow.decide(obs, packed)
        return Decision(reply.u, reply.fallback, reply.engine_on)

    def describe(self) -> dict[str, object]:
        """The strategy's name, ``pil: True`` and the settings given at construction."""
        return {"name": self.name, "pil": True, **self._describe}

    # -- per-step arrays -------------------------------------------------------------------------

    def u(self) -> FloatArray:
        """The controller's u at each recorded step."""
        return np.array([r.reply.u for r in self.records])

    def engine(self) -> NDArray[np.int_]:
        """The controller's engine-state code at each recorded step (``ENGINE_STATES``)."""
        return np.array([r.reply.engine for r in self.records], dtype=int)

    def shadow_engine(self, name: str) -> NDArray[np.int_]:
        """The engine-state code of shadow ``name`` at each step it answered."""
        return np.array([r.shadows[name][2] for r in self.records if name in r.shadows], dtype=int)

    def elapsed_us(self) -> FloatArray:
        """The controller's own time of each recorded step, in us on its machine."""
        return np.array([r.reply.elapsed_us for r in self.records])

    def shadow_u(self, name: str) -> FloatArray:
        """The u of shadow ``name`` at each step it answered."""
        return np.array([r.shadows[name][0] for r in self.records if name in r.shadows])

    def shadow_us(self, name: str) -> FloatArray:
        """The time in us of shadow ``name`` at each step it answered (NaN where not measured)."""
        return np.array([r.shadows[name][1] for r in self.records if name in r.shadows])
