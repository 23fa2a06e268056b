"""The pipe protocol between the Python plant and a controller process, defined once.

Every message is a fixed number of native doubles (both ends are little-endian IEEE 754: x86-64
and ARM EABI hard-float), written to the controller's stdin and read from its stdout.

- On start the controller sends a hello of ``HELLO_DOUBLES``: magic, protocol version, horizon,
  request and reply lengths, state length.
- Request: ``[command, observation..., state...]``. The observation is ``SCALARS`` of the step
  followed by each ``PREVIEW_FIELDS`` array of length N (the policy's ``Observation`` and its
  ``Preview``, element 0 being this step). ``state`` is read only by ``STEP_WITH_STATE``.
- Reply: ``REPLY_FIELDS`` followed by the controller's state after the command.

``STEP_WITH_STATE`` loads a state, then steps: it replays any recorded step of a stateful
controller (the NMPC's warm start and plan) exactly, which the instruction counter needs.
``header_text`` writes the same layout as a C header, so the two ends cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hevmpc.policies.base import Observation

# the observation's layout (SCALARS, PREVIEW_FIELDS, preview_offset) and the decision's codes
# (ENGINE_NAMES, SOURCES) are shared with the policies' in-process C
from hevmpc.policies.c_sources import ENGINE_NAMES, PREVIEW_FIELDS, SCALARS, SOURCES, preview_offset

__all__ = [
    "ENGINE_NAMES",
    "ENGINE_STATES",
    "PREVIEW_FIELDS",
    "REASONS",
    "REPLY_FIELDS",
    "SCALARS",
    "SOURCES",
    "Layout",
    "header_text",
    "preview_offset",
]

FloatArray = NDArray[np.float64]

MAGIC = 20240509.0
VERSION = 2.0
"""2: the engine-on time in the observation and the engine state in the reply (full operation)."""
HELLO_DOUBLES = 8

CMD_QUIT = 0
CMD_RESET = 1
CMD_STEP = 2
CMD_STEP_WITH_STATE = 3

STATUS_OK = 0
STATUS_UNKNOWN_COMMAND = 1

REPLY_FIELDS: tuple[str, ...] = (
    "status",
    "u",
    "fallback",
    "elapsed_us",
    "source",
    "reason",
    "iterations",
    "engine",
)
"""``elapsed_us``: clock_gettime(CLOCK_MONOTONIC) around the controller call, on the target;
``engine``: the requested engine state, an index of ``ENGINE_STATES``."""

ENGINE_STATES: tuple[bool | None, ...] = (None, True, False)
"""The reply's ``engine`` code -> ``Decision.engine_on``: 0 as the operation implies (every paper
controller), 1 on, 2 off (full operation)."""
REASONS: tuple[str, ...] = (
    "ok",
    "non-finite-input",
    "not-converged",
    "non-finite",
    "out-of-bounds",
    "no-admissible-schedule",
)
"""Why the NMPC fell back, by the reply's ``reason`` code (the Python policy's statuses; the last
in full operation only)."""


@dataclass(frozen=True)
class Layout:
    """Message sizes for one controller build."""

    horizon: int
    state_doubles: int

    @property
    def observation_doubles(self) -> int:
        """Doubles in an observation: the scalars, then N of each preview field."""
        return len(SCALARS) + len(PREVIEW_FIELDS) * self.horizon

    @property
    def request_doubles(self) -> int:
        """Doubles in a request: the command, the observation, the state."""
        return 1 + self.observation_doubles + self.state_doubles

    @property
    def reply_doubles(self) -> int:
        """Doubles in a reply: ``REPLY_FIELDS``, then the state."""
        return len(REPLY_FIELDS) + self.state_doubles

    def hello(self) -> FloatArray:
        """The hello the controller must send: magic, version, horizon, message and state sizes, 0, 0."""
        return np.array(
            [
                MAGIC,
                VERSION,
                self.horizon,
                self.request_doubles,
                self.reply_doubles,
                self.state_doubles,
                0,
                0,
            ],
            dtype=np.float64,
        )

    def pack_observation(self, obs: Observation) -> FloatArray:
        """The observation part of a request."""
        out = np.empty(self.observation_doubles)
        for i, name in enumerate(SCALARS):
            out[i] = float(getattr(obs, name))
        n = self.horizon
        preview = obs.preview
        if preview.horizon != n:
            raise ValueError(f"the preview has {preview.horizon} steps, the controller was built for {n}")
        start = len(SCALARS)
        for j, field in enumerate(PREVIEW_FIELDS):
            out[start + j * n : start + (j + 1) * n] = getattr(preview, field)
        return out

    def request(
        self, command: int, observation: FloatArray | None = None, state: FloatArray | None = None
    ) -> bytes:
        """A request as little-endian bytes; an observation or state not given is sent as zeros."""
        message = np.zeros(self.request_doubles)
        message[0] = command
        if observation is not None:
            message[1 : 1 + self.observation_doubles] = observation
        if state is not None and self.state_doubles:
            message[1 + self.observation_doubles :] = state
        return message.astype("<f8").tobytes()


def header_text(layout: Layout, strategy: str) -> str:
    """``pil_protocol.h``: the same layout for the C end."""
    n = layout.horizon
    scalars = "\n".join(f"    double {name};" for name in SCALARS)
    previews = "\n".join(f"    double preview_{name}[PIL_HORIZON];" for name in PREVIEW_FIELDS)
    reply = "\n".join(f"#define PIL_REPLY_{name.upper()} {i}" for i, name in enumerate(REPLY_FIELDS))
    sources = "\n".join(
        f"#define PIL_SOURCE_{name.upper().replace('-', '_')} {i}" for i, name in enumerate(SOURCES[strategy])
    )
    engine = "\n".join(f"#define PIL_ENGINE_{name.upper()} {i}" for i, name in enumerate(ENGINE_NAMES))
    reasons = "\n".join(
        f"#define PIL_REASON_{name.upper().replace('-', '_')} {i}" for i, name in enumerate(REASONS)
    )
    return f"""/* pil_protocol.h: message layout between the Python plant and this controller ({strategy}).
 * Generated by hevmpc.pil.protocol; do not edit. All fields are doubles. */
#ifndef PIL_PROTOCOL_H
#define PIL_PROTOCOL_H

#define PIL_MAGIC {MAGIC!r}
#define PIL_VERSION {VERSION!r}
#define PIL_HELLO_DOUBLES {HELLO_DOUBLES}
#define PIL_HORIZON {n}
#define PIL_STATE_DOUBLES {layout.state_doubles}
#define PIL_OBSERVATION_DOUBLES {layout.observation_doubles}
#define PIL_REQUEST_DOUBLES {layout.request_doubles}
#define PIL_REPLY_DOUBLES {layout.reply_doubles}
#define PIL_REPLY_HEADER_DOUBLES {len(REPLY_FIELDS)}

#define PIL_CMD_QUIT {CMD_QUIT}
#define PIL_CMD_RESET {CMD_RESET}
#define PIL_CMD_STEP {CMD_STEP}
#define PIL_CMD_STEP_WITH_STATE {CMD_STEP_WITH_STATE}
#define PIL_STATUS_OK {STATUS_OK}
#define PIL_STATUS_UNKNOWN_COMMAND {STATUS_UNKNOWN_COMMAND}

{reply}

{sources}

{reasons}

/* decision.engine: the requested engine state */
{engine}

/* One observation: the step's scalars, then each previewed field over the horizon. */
typedef struct {{
{scalars}
{previews}
}} pil_obs;

#endif /* PIL_PROTOCOL_H */
"""
