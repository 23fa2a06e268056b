"""A controller running as its own process, one request and one reply at a time over pipes.

Every read has a deadline (``select`` on the pipe): a controller that stops answering is killed
with its whole process group (the emulator and anything it started) and reported as stalled; one
that exits is reported as crashed, with its exit status or signal and the end of its stderr.
Nothing here ever waits without a timeout. Core dumps are disabled and the working directory is
the build folder, so a crash leaves no file behind.
"""

from __future__ import annotations

import contextlib
import os
import resource
import select
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np

from hevmpc.pil.protocol import (
    CMD_QUIT,
    CMD_RESET,
    CMD_STEP,
    CMD_STEP_WITH_STATE,
    ENGINE_STATES,
    HELLO_DOUBLES,
    REPLY_FIELDS,
    STATUS_OK,
    FloatArray,
    Layout,
)

OUTPUT_TAIL_CHARS = 4000
EXIT_WAIT_S = 5.0


class ControllerFault(RuntimeError):
    """The controller process crashed, stalled or broke the protocol."""

    def __init__(self, kind: str, message: str, output: str = "") -> None:
        super().__init__(message)
        self.kind = kind
        """``crashed``, ``stalled`` or ``protocol``."""
        self.message = message
        self.output = output
        """The end of the process's stderr."""


@dataclass(frozen=True)
class Reply:
    """A controller's reply: u, fallback, its own time of the call (us), what decided and why,
    iterations, its state after the command. ``source`` and ``reason`` index ``SOURCES`` and
    ``REASONS``."""

    u: float
    fallback: bool
    elapsed_us: float
    source: int
    reason: int
    iterations: int
    state: FloatArray
    engine: int = 0
    """The requested engine state, an index of ``ENGINE_STATES`` (0: as the operation implies)."""

    @property
    def engine_on(self) -> bool | None:
        """The requested engine state as ``Decision.engine_on``."""
        return ENGINE_STATES[self.engine]


def _describe_exit(returncode: int | None) -> str:
    if returncode is None:
        return "did not exit"
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"killed by {name}"
    return f"exited with status {returncode}"


class ControllerProcess:
    """Start ``command``, check its hello, then answer ``reset`` / ``step`` calls."""

    def __init__(
        self,
        command: Sequence[str],
        layout: Layout,
        *,
        stderr_path: Path,
        cwd: Path,
        timeout_s: float,
        env: Mapping[str, str] | None = None,
        pass_fds: Sequence[int] = (),
        label: str = "controller",
    ) -> None:
        self.command = list(command)
        self.layout = layout
        self.timeout_s = float(timeout_s)
        self.stderr_path = stderr_path
        self.label = label
        self.steps = 0
        self._stderr = open(stderr_path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._proc = subprocess.Popen(
                self.command,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
                cwd=cwd,
                env=dict(env) if env is not None else None,
                pass_fds=tuple(pass_fds),
                start_new_session=True,
            )
        except OSError as exc:
            self._stderr.close()
            raise ControllerFault("crashed", f"{label}: cannot start {self.command[0]} ({exc})") from None
        # no core dumps (QEMU would write the guest's into the working directory); set before the
        # process is asked anything, so before any fault it could have
        with contextlib.suppress(OSError, ProcessLookupError):
            resource.prlimit(self._proc.pid, resource.RLIMIT_CORE, (0, 0))
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._in = self._proc.stdin.fileno()
        self._out = self._proc.stdout.fileno()
        try:
            hello = self._read_doubles(HELLO_DOUBLES, "the hello")
            expected = layout.hello()
            if not np.array_equal(hello[:6], expected[:6]):
                raise ControllerFault(
                    "protocol", f"{label}: hello {hello[:6].tolist()} does not match {expected[:6].tolist()}"
                )
        except BaseException:
            self.kill()
            raise

    # -- low level -------------------------------------------------------------------------------

    def output(self) -> str:
        """The end of the process's stderr so far."""
        if not self._stderr.closed:
            self._stderr.flush()
        try:
            text = self.stderr_path.read_bytes().decode("utf-8", "replace")
        except OSError:
            return ""
        return text[-OUTPUT_TAIL_CHARS:]

    def _fault(self, kind: str, what: str) -> ControllerFault:
        if kind == "stalled":
            self.kill()
            return ControllerFault(
                kind, f"{self.label}: no reply within {self.timeout_s:g} s to {what}; killed", self.output()
            )
        try:
            returncode = self._proc.wait(timeout=EXIT_WAIT_S)
        except subprocess.TimeoutExpired:
            returncode = None
        output = self.output()
        self.kill()
        return ControllerFault(kind, f"{self.label}: {_describe_exit(returncode)} during {what}", output)

    def _read_doubles(self, n: int, what: str) -> FloatArray:
        size = 8 * n
        chunks: list[bytes] = []
        got = 0
        deadline = time.monotonic() + self.timeout_s
        while got < size:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._fault("stalled", what)
            ready, _, _ = select.select([self._out], [], [], remaining)
            if not ready:
                raise self._fault("stalled", what)
            chunk = os.read(self._out, size - got)
            if not chunk:
                raise self._fault("crashed", what)
            chunks.append(chunk)
            got += len(chunk)
        return np.frombuffer(b"".join(chunks), dtype="<f8").astype(np.float64)

    def _write(self, message: bytes, what: str) -> None:
        try:
            view = memoryview(message)
            while view:
                _, ready, _ = select.select([], [self._in], [], self.timeout_s)
                if not ready:
                    raise self._fault("stalled", what)
                written = os.write(self._in, view)
                view = view[written:]
        except (BrokenPipeError, ConnectionResetError):
            raise self._fault("crashed", what) from None

    def _call(self, message: bytes, what: str) -> Reply:
        self._write(message, what)
        values = self._read_doubles(self.layout.reply_doubles, what)
        if values[0] != STATUS_OK:
            raise ControllerFault("protocol", f"{self.label}: status {values[0]:g} for {what}", self.output())
        h = len(REPLY_FIELDS)
        return Reply(
            u=float(values[1]),
            fallback=bool(values[2] != 0.0),
            elapsed_us=float(values[3]),
            source=int(values[4]),
            reason=int(values[5]),
            iterations=int(values[6]),
            state=values[h:].copy(),
            engine=self._engine_code(values[7], what),
        )

    def _engine_code(self, value: float, what: str) -> int:
        code = int(value)
        if code != value or not 0 <= code < len(ENGINE_STATES):
            raise ControllerFault(
                "protocol", f"{self.label}: engine state {value:g} for {what}", self.output()
            )
        return code

    # -- protocol --------------------------------------------------------------------------------

    def reset(self) -> Reply:
        """Reset the controller and the step count; the reply carries its initial state."""
        self.steps = 0
        return self._call(self.layout.request(CMD_RESET), "reset")

    def step(self, observation: FloatArray, state: FloatArray | None = None) -> Reply:
        """One decision; with ``state``, the controller's state is loaded first (a replay)."""
        command = CMD_STEP if state is None else CMD_STEP_WITH_STATE
        reply = self._call(self.layout.request(command, observation, state), f"step {self.steps}")
        self.steps += 1
        return reply

    def close(self, timeout_s: float = EXIT_WAIT_S) -> int | None:
        """Ask the process to quit; kill it if it does not. Returns its exit status."""
        if self._proc.poll() is None:
            with contextlib.suppress(OSError):
                os.write(self._in, self.layout.request(CMD_QUIT))
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=timeout_s)
        self.kill()
        return self._proc.returncode

    def kill(self) -> None:
        """Kill the process group (the emulator and its guest) and release the pipes."""
        if self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self._proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=EXIT_WAIT_S)
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None and not stream.closed:
                with contextlib.suppress(OSError):
                    stream.close()
        if not self._stderr.closed:
            self._stderr.close()

    def __enter__(self) -> ControllerProcess:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
