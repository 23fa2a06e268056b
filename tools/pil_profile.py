"""Where a PIL controller's instructions go on the emulated Cortex-A9: a per-function profile.

    .venv/bin/python tools/pil_profile.py [--strategy nmpc] [--vehicle full] [--steps 1369] [--count 20]

Runs the strategy's closed loop on the host build (``run_pil``, target ``host``: its decisions are
the target's, bit for bit), then replays ``--count`` of the steps its NMPC solved (all steps for
another strategy) on the Cortex-A9 build under QEMU's ``-d nochain,in_asm,exec`` log, the
counter's method (docs/pil.md, "What is measured"), and charges every executed translation block
between the harness's two markers:

- by *leaf*: to the symbol QEMU names for the block (libm's and libc's to their caller);
- by *entry*: to the generated function the strategy called (``nmpc_sqp``: the NLP solver,
  ``nmpc_seed``, ``nmpc_rollout``) for CasADi's and the library's blocks, else to the strategy's
  own function (the screening, the stage data, the fallbacks).

The per-step totals are checked against ``counting.count_instructions`` (they differ by the
harness's few instructions around the call). One-off analysis, not part of the package.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import threading
from collections import Counter
from pathlib import Path

import numpy as np

from hevmpc.cycles.standard import standard_cycle
from hevmpc.pil import run_pil, toolchain
from hevmpc.pil.controllers import controller
from hevmpc.pil.counting import QEMU_COUNT_OPTIONS, build_counter, count_instructions
from hevmpc.pil.process import ControllerProcess
from hevmpc.pil.protocol import SOURCES
from hevmpc.pil.run import select_steps, truncate
from hevmpc.vehicle.registry import resolve_vehicle

ENTRIES = ("nmpc_sqp", "nmpc_seed", "nmpc_rollout")
GENERATED = ("pil_nmpc_casadi", "casadi")
LIBRARY = ("__", "sqrt", "fmax", "fmin", "mem", "bcmp", "fabs", "exp", "log", "pow", "tanh")
_INSTRUCTION = re.compile(r"0x([0-9a-f]+):")
_EXEC = re.compile(r"\[[0-9a-f]+/([0-9a-f]+)/[0-9a-f]+/[0-9a-f]+\] (\S*)")


class Profile:
    """Reads QEMU's log from a pipe; block lengths by guest address, charges per symbol."""

    def __init__(self) -> None:
        self.leaf: Counter[str] = Counter()
        self.entry: Counter[str] = Counter()
        self.per_step: list[int] = []

    def read(self, stream) -> None:
        lengths: dict[int, int] = {}
        start, n = None, 0
        inside, total, caller, entry = False, 0, "", "strategy"
        for line in stream:
            if line.startswith("IN:"):
                start, n = None, 0
            elif m := _INSTRUCTION.match(line):
                start = int(m.group(1), 16) if start is None else start
                n += 1
            elif not line.strip() and start is not None:
                lengths[start], start = n, None
            elif line.startswith("Trace") and (m := _EXEC.search(line)):
                pc, symbol = int(m.group(1), 16), m.group(2)
                if symbol in ("pil_mark_begin", "pil_mark_end"):
                    if inside and symbol == "pil_mark_end":
                        self.per_step.append(total)
                    inside, total, caller = symbol == "pil_mark_begin", 0, ""
                    continue
                if not inside:
                    continue
                k = lengths.get(pc, 0)
                library = not symbol or symbol.startswith(LIBRARY)
                if symbol in ENTRIES:
                    entry = symbol
                elif not library and not symbol.startswith(GENERATED):
                    entry = f"strategy: {symbol}"
                if not library:
                    caller = symbol
                self.leaf[symbol if not library or not caller else f"{caller} (library)"] += k
                self.entry[entry] += k
                total += k


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategy", default="nmpc")
    parser.add_argument("--vehicle", default="full")
    parser.add_argument("--cycle", default="udds")
    parser.add_argument("--steps", type=int, default=1369)
    parser.add_argument("--count", type=int, default=20)
    parser.add_argument("--policy", type=Path, default=None, help="policy folder, for dnn")
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args()
    vehicle = resolve_vehicle(args.vehicle)
    cycle = truncate(standard_cycle(args.cycle), args.steps)
    run = run_pil(
        cycle, [args.strategy], target="host", vehicle=vehicle, policy_dir=args.policy, count_steps=0
    )
    records = run.strategies[args.strategy].policy.records
    names = SOURCES[args.strategy]
    solved = [k for k, r in enumerate(records) if args.strategy != "nmpc" or names[r.reply.source] == "nmpc"]
    steps = [solved[i] for i in select_steps(len(solved), args.count)]
    ctrl = controller(args.strategy, vehicle, args.policy)
    chain = toolchain.toolchain("cortex-a9")
    with tempfile.TemporaryDirectory(prefix="hevmpc-pil-profile-") as tmp:
        work = Path(tmp)
        built = toolchain.build(
            chain, ctrl.files, work / "build", ctrl.harness_sources, ctrl.controller_sources
        )
        profile = Profile()
        read_fd, write_fd = os.pipe()
        reader = threading.Thread(target=lambda: profile.read(os.fdopen(read_fd, errors="replace")))
        reader.start()
        command = [*chain.runner, *QEMU_COUNT_OPTIONS, "-D", f"/proc/self/fd/{write_fd}", str(built.binary)]
        process = ControllerProcess(
            command, ctrl.layout, stderr_path=work / "stderr", cwd=work, timeout_s=600, pass_fds=(write_fd,)
        )
        os.close(write_fd)
        process.reset()
        for k in steps:
            process.step(records[k].observation, records[k].state_before)
        process.close()
        reader.join()
        exact = count_instructions(
            chain,
            built.binary,
            ctrl.layout,
            build_counter(work),
            steps,
            [r.observation for r in records],
            [r.state_before for r in records],
            [r.reply.u for r in records],
            cwd=work,
            log_dir=work,
            timeout_s=600,
        )
    total = sum(profile.leaf.values())
    gap = np.max(np.abs(np.array(profile.per_step) - exact.total))
    mean = np.mean(exact.total)
    print(f"{len(steps)} steps, mean {mean:,.0f} instructions (profile - counter: {gap:.0f} at most)")
    for title, counter in (("by entry", profile.entry), ("by leaf", profile.leaf)):
        print(f"\n{title}: share, instructions a step")
        for symbol, count in counter.most_common(args.top):
            print(f"{100 * count / total:6.2f} %  {count / len(steps):12,.0f}  {symbol}")


if __name__ == "__main__":
    main()
