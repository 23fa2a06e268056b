"""Exact instruction counts per step on the emulated Cortex-A9, from QEMU's execution log.

Method (checked on QEMU 7.2, Debian's qemu-user, which ships no TCG plugins): ``-d exec`` logs
one line per executed translation block (TB), but only when block chaining is off (``-d
nochain``: with chaining, a loop of 1,000 iterations logs 3 lines); ``-d in_asm`` logs each TB's
guest code when it is translated, one line per instruction, and the TB's first execution follows
at once. A TB always runs whole: it ends at the first branch (calls and returns included), so
nothing jumps into or out of its middle; the one exception, a TB stopped before it starts,
QEMU logs ("Stopped execution of TB chain"), and it is taken back. So the instructions executed
are the sum, over the logged executions, of their TB's instruction count: exact, as the
``-singlestep`` log (one TB per instruction, one line per executed instruction) counts them, at
a seventh of its time. ``count_instructions(..., singlestep=True)`` counts that
way, for the check (the tests compare both on a controller, and on a loop of known length).

A *count run* replays chosen steps of the closed loop on a fresh target process run that way:
each step is sent with the controller's state before it (``STEP_WITH_STATE``), so the step
executes exactly as it did in the timed run (its decision is checked to be bit-identical). The
log goes through a pipe to ``pil_count`` on the host (nothing is written to disk), which counts,
per step, the instructions between the return from ``pil_mark_begin`` and the entry of
``pil_mark_end`` outside the harness's own section: everything the controller executes,
including the library functions it calls (libm's ``tanh`` and ``sqrt``, ``memcpy``), and, apart,
those inside the controller's own section (its translation units, generated code included).
Addresses come from ``readelf`` (sections) and ``nm`` (the markers) on the same static binary.
A log the counter cannot account for line by line fails the count (``instructions_error``).

Logging costs about 0.1 us of host time per guest instruction (0.7 us with ``-singlestep``), so
only a few steps are counted.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hevmpc.pil.c_harness import COUNTER_SOURCE, COUNTER_TEXT, MARK_BEGIN, MARK_END
from hevmpc.pil.process import EXIT_WAIT_S, ControllerFault, ControllerProcess
from hevmpc.pil.protocol import FloatArray, Layout
from hevmpc.pil.toolchain import (
    CONTROLLER_SECTION,
    HARNESS_SECTION,
    BuildError,
    Toolchain,
    host_compiler,
    sections,
    symbols,
)

QEMU_COUNT_OPTIONS = ("-d", "nochain,in_asm,exec")
COUNTER_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror")
"""``pil_count``'s build on the host."""
SINGLESTEP = "-singlestep"
METHOD = (
    "qemu-arm -d nochain,in_asm,exec: one log line per executed translation block, each block's "
    "instruction count from its disassembly logged at translation (equal to the -singlestep "
    "count, one log line per executed instruction: checked on a 2-instruction loop of n "
    "iterations and on the controllers); per step, the instructions between the return from "
    "pil_mark_begin and the call of pil_mark_end, outside the harness's section (the "
    "controller's code and the library functions it calls); steps replayed with the "
    "controller's recorded state, decisions checked bit-identical to the timed run"
)


@dataclass(frozen=True)
class AddressRanges:
    """Half-open [lo, hi) ranges of guest code addresses."""

    begin: tuple[int, int]
    end: tuple[int, int]
    harness: tuple[int, int]
    controller: tuple[int, int]

    def arguments(self) -> list[str]:
        """``pil_count``'s arguments: each range's bounds in hex (begin, end, harness, controller)."""
        return [
            format(v, "x") for pair in (self.begin, self.end, self.harness, self.controller) for v in pair
        ]

    def describe(self) -> dict[str, str]:
        """Each range as ``0xLO-0xHI``, by name, for ``pil.json``."""
        return {k: f"0x{lo:x}-0x{hi:x}" for k, (lo, hi) in self.__dict__.items()}


def address_ranges(chain: Toolchain, binary: Path) -> AddressRanges:
    """The two markers' and the two sections' address ranges in the static binary (readelf and nm)."""
    table = sections(chain, binary)
    syms = symbols(chain, binary)
    missing = [s for s in (CONTROLLER_SECTION, HARNESS_SECTION) if s not in table]
    missing += [s for s in (MARK_BEGIN, MARK_END) if s not in syms]
    if missing:
        raise BuildError(f"{binary.name}: no {', '.join(missing)} in the binary")

    def span(name: str) -> tuple[int, int]:
        address, size, _ = table[name]
        return address, address + size

    def function(name: str) -> tuple[int, int]:
        address, size = syms[name]
        return address, address + max(size, 2)

    return AddressRanges(
        function(MARK_BEGIN), function(MARK_END), span(HARNESS_SECTION), span(CONTROLLER_SECTION)
    )


def build_counter(directory: Path) -> Path:
    """Compile ``pil_count`` for the host."""
    source = directory / COUNTER_SOURCE
    source.write_text(COUNTER_TEXT)
    binary = directory / "pil_count"
    command = [host_compiler(), *COUNTER_FLAGS, "-o", str(binary), str(source)]
    done = subprocess.run(command, capture_output=True, text=True, check=False, timeout=120)
    if done.returncode != 0:
        raise BuildError(f"failed ({' '.join(command)}):\n{done.stderr}")
    return binary


def select_steps(n_steps: int, count: int) -> list[int]:
    """``count`` steps spread evenly over the run (all of them if ``count >= n_steps``)."""
    if count <= 0 or n_steps <= 0:
        return []
    if count >= n_steps:
        return list(range(n_steps))
    return sorted({round(x) for x in np.linspace(0, n_steps - 1, count)})


@dataclass(frozen=True)
class Counts:
    """Instruction counts of the replayed steps, and the address ranges they were counted in."""

    steps: list[int]
    total: FloatArray
    """Instructions per counted step: the controller and the library code it calls."""
    own: FloatArray
    """Of those, inside the controller's own section."""
    replay_identical: bool
    """Every replayed decision equals the timed run's, bit for bit."""
    ranges: AddressRanges


def count_instructions(
    chain: Toolchain,
    binary: Path,
    layout: Layout,
    counter: Path,
    steps: Sequence[int],
    observations: Sequence[FloatArray],
    states: Sequence[FloatArray],
    decisions: Sequence[float],
    *,
    cwd: Path,
    log_dir: Path,
    timeout_s: float,
    env: dict[str, str] | None = None,
    label: str = "count run",
    singlestep: bool = False,
) -> Counts:
    """Replay ``steps`` (observation and state before each) under instruction logging
    (``singlestep``: one translation block per instruction, the slow reference way)."""
    ranges = address_ranges(chain, binary)
    out_path = cwd / f"{binary.name}.counts"
    read_fd, write_fd = os.pipe()
    counter_log = log_dir / f"{label}.counter.log"
    with open(out_path, "wb") as counts_out, open(counter_log, "wb") as counter_err:
        counter_proc = subprocess.Popen(
            [str(counter), *ranges.arguments()],
            stdin=read_fd,
            stdout=counts_out,
            stderr=counter_err,
            cwd=cwd,
            start_new_session=True,
        )
    os.close(read_fd)
    replayed: list[float] = []
    try:
        options = (SINGLESTEP, *QEMU_COUNT_OPTIONS) if singlestep else QEMU_COUNT_OPTIONS
        command = [*chain.runner, *options, "-D", f"/proc/self/fd/{write_fd}", str(binary)]
        try:
            process = ControllerProcess(
                command,
                layout,
                stderr_path=log_dir / f"{label}.stderr",
                cwd=cwd,
                timeout_s=timeout_s,
                env=env,
                pass_fds=(write_fd,),
                label=label,
            )
        finally:
            os.close(write_fd)
        try:
            process.reset()
            for k in steps:
                replayed.append(process.step(observations[k], states[k]).u)
        finally:
            process.close()
        try:
            counter_proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise ControllerFault("stalled", f"{label}: the instruction counter did not finish") from None
    finally:
        if counter_proc.poll() is None:
            counter_proc.kill()
            counter_proc.wait(timeout=EXIT_WAIT_S)
    rows = [line.split() for line in out_path.read_text().splitlines() if line.strip()]
    out_path.unlink()
    if counter_proc.returncode != 0:
        tail = counter_log.read_text(errors="replace")[-2000:]
        raise ControllerFault(
            "protocol", f"{label}: the instruction counter failed (exit {counter_proc.returncode})", tail
        )
    if len(rows) != len(steps):
        raise ControllerFault(
            "protocol", f"{label}: {len(rows)} counted steps in the log, {len(steps)} replayed"
        )
    identical = all(
        np.float64(a).tobytes() == np.float64(b).tobytes()
        for a, b in zip(replayed, (decisions[k] for k in steps), strict=True)
    )
    return Counts(
        steps=list(steps),
        total=np.array([float(r[0]) for r in rows]),
        own=np.array([float(r[1]) for r in rows]),
        replay_identical=identical,
        ranges=ranges,
    )
