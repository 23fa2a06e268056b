"""The two builds of a controller: for the host, and for an ARM Cortex-A9 run under QEMU.

Both compile the same C99 with ``-O2 -ffp-contract=off`` (no fused multiply-add anywhere, so
the arithmetic is IEEE operation by operation on both ends). The Cortex-A9 build uses Debian's
``arm-linux-gnueabihf-gcc`` with ``-mcpu=cortex-a9 -mfpu=neon -mfloat-abi=hard`` (the Debian
default Thumb-2 code), linked ``-static`` so that ``qemu-arm -cpu cortex-a9`` (Debian's
qemu-user) runs it without an ARM sysroot.

For instruction counting the target build puts the controller's object code into its own
section, ``pil_controller``, and the harness's into ``pil_harness`` (``objcopy
--rename-section``; ``-fno-reorder-functions -fno-reorder-blocks-and-partition`` keep all code
of an object in ``.text``), so that the address ranges come straight from the section table.
``make pil-deps`` installs both tools on a fresh Debian machine.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hevmpc.errors import InputError

TARGETS = ("host", "cortex-a9")
COMMON_FLAGS = (
    "-std=c99",
    "-O2",
    "-ffp-contract=off",
    "-fno-reorder-functions",
    "-fno-reorder-blocks-and-partition",
    "-Wall",
    "-Wextra",
    "-Werror",
)
"""Every warning is an error: the static C (``c/``) and the generated headers compile clean on
both toolchains (CasADi's solver file carries the one exception, for its unused parameters)."""
CORTEX_A9_FLAGS = ("-mcpu=cortex-a9", "-mfpu=neon", "-mfloat-abi=hard")
ARM_PREFIX = "arm-linux-gnueabihf-"
QEMU_ARM = "qemu-arm"
CONTROLLER_SECTION = "pil_controller"
HARNESS_SECTION = "pil_harness"
BUILD_TIMEOUT_S = 600.0


@dataclass(frozen=True)
class Toolchain:
    """How to compile, link and run a controller for one target."""

    target: str
    cc: str
    flags: tuple[str, ...]
    link_flags: tuple[str, ...]
    runner: tuple[str, ...] = ()
    """Command prefix that runs a binary (the emulator), empty for the host."""
    binutils_prefix: str = ""
    emulated: bool = False
    versions: dict[str, str] = field(default_factory=dict)

    @property
    def can_count_instructions(self) -> bool:
        """Whether instructions can be counted: only under the emulator, whose log counts them."""
        return self.emulated

    def tool(self, name: str) -> str:
        """The binutils program ``name`` of this target (``readelf``, ``nm``, ``objcopy``), prefixed."""
        return self.binutils_prefix + name

    def describe(self) -> dict[str, object]:
        """The toolchain as recorded in ``pil.json``: target, compiler, flags, runner, versions."""
        return {
            "target": self.target,
            "compiler": self.cc,
            "flags": list(self.flags),
            "link_flags": list(self.link_flags),
            "runner": list(self.runner),
            "emulated": self.emulated,
            "versions": self.versions,
        }


def _first_line(command: Sequence[str]) -> str:
    try:
        done = subprocess.run(list(command), capture_output=True, text=True, check=False, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return (done.stdout or done.stderr).strip().splitlines()[0] if (done.stdout or done.stderr) else "unknown"


def toolchain(target: str) -> Toolchain:
    """The toolchain of ``target``; a missing tool is an InputError that says how to install it."""
    if target not in TARGETS:
        raise InputError(f"--target {target!r}: expected one of {', '.join(TARGETS)}")
    if target == "host":
        cc = shutil.which("gcc") or shutil.which("cc")
        if cc is None:
            raise InputError("--target host needs a C compiler (gcc) on PATH")
        return Toolchain(
            target="host",
            cc=cc,
            flags=COMMON_FLAGS,
            link_flags=("-lm",),
            versions={"compiler": _first_line([cc, "--version"])},
        )
    missing = [name for name in (ARM_PREFIX + "gcc", QEMU_ARM) if shutil.which(name) is None]
    if missing:
        raise InputError(
            f"--target cortex-a9 needs {' and '.join(missing)} "
            "(Debian: `make pil-deps`, or apt-get install gcc-arm-linux-gnueabihf qemu-user)"
        )
    cc = ARM_PREFIX + "gcc"
    return Toolchain(
        target="cortex-a9",
        cc=cc,
        flags=(*COMMON_FLAGS, *CORTEX_A9_FLAGS),
        link_flags=("-static", "-lm"),
        runner=(QEMU_ARM, "-cpu", "cortex-a9"),
        binutils_prefix=ARM_PREFIX,
        emulated=True,
        versions={
            "compiler": _first_line([cc, "--version"]),
            "emulator": _first_line([QEMU_ARM, "--version"]),
        },
    )


def host_compiler() -> str:
    """Path of the host's C compiler (gcc, else cc); ``InputError`` if there is none."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise InputError("the PIL harness needs a host C compiler (gcc) on PATH")
    return cc


class BuildError(RuntimeError):
    """The generated C did not compile: a fault of the generator, with the compiler's output."""


def _run(command: list[str], log: list[str], cwd: Path) -> None:
    log.append("$ " + " ".join(command))
    try:
        done = subprocess.run(
            command, cwd=cwd, capture_output=True, text=True, check=False, timeout=BUILD_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        raise BuildError(f"timed out after {BUILD_TIMEOUT_S:g} s: {' '.join(command)}") from None
    if done.stdout:
        log.append(done.stdout.rstrip())
    if done.stderr:
        log.append(done.stderr.rstrip())
    if done.returncode != 0:
        raise BuildError(f"failed ({' '.join(command)}):\n{done.stderr}")


@dataclass(frozen=True)
class Build:
    """A built controller binary and the build's log."""

    binary: Path
    log: str
    """Every command and its output."""


def build(
    chain: Toolchain,
    files: Mapping[str, str],
    build_dir: Path,
    harness: Sequence[str],
    controller: Sequence[str],
    name: str = "pil_controller",
) -> Build:
    """Write ``files`` into ``build_dir``, compile ``harness`` and ``controller`` there and link.

    On an emulated target the controller's code goes into section ``pil_controller`` and the
    harness's into ``pil_harness``."""
    build_dir.mkdir(parents=True, exist_ok=True)
    for file_name, text in files.items():
        (build_dir / file_name).write_text(text)
    log: list[str] = []
    objects = []
    for group, section in ((harness, HARNESS_SECTION), (controller, CONTROLLER_SECTION)):
        for source in group:
            obj = Path(source).stem + ".o"
            _run([chain.cc, *chain.flags, "-c", source, "-o", obj], log, build_dir)
            if chain.can_count_instructions:
                _check_code_sections(chain, build_dir / obj)
                _run([chain.tool("objcopy"), f"--rename-section=.text={section}", obj], log, build_dir)
            objects.append(obj)
    _run([chain.cc, *chain.flags, "-o", name, *objects, *chain.link_flags], log, build_dir)
    return Build(build_dir / name, "\n".join(log) + "\n")


_SECTION_ROW = re.compile(
    r"^\s*\[\s*\d+\]\s+(?P<name>\S+)\s+(?P<type>\S+)\s+(?P<addr>[0-9a-f]+)\s+(?P<off>[0-9a-f]+)\s+"
    r"(?P<size>[0-9a-f]+)\s+\S+\s+(?P<flags>[A-Za-z]*)"
)


def sections(chain: Toolchain, path: Path) -> dict[str, tuple[int, int, str]]:
    """Section name -> (address, size, flags), from ``readelf -SW``."""
    done = subprocess.run(
        [chain.tool("readelf"), "-SW", str(path)], capture_output=True, text=True, check=True, timeout=60
    )
    table = {}
    for line in done.stdout.splitlines():
        match = _SECTION_ROW.match(line)
        if match:
            table[match["name"]] = (int(match["addr"], 16), int(match["size"], 16), match["flags"])
    return table


def _check_code_sections(chain: Toolchain, obj: Path) -> None:
    code = [name for name, (_, size, flags) in sections(chain, obj).items() if "X" in flags and size > 0]
    if any(name != ".text" for name in code):
        raise BuildError(f"{obj.name}: code outside .text ({', '.join(code)}): cannot attribute instructions")


def symbols(chain: Toolchain, path: Path) -> dict[str, tuple[int, int]]:
    """Defined function symbols -> (address, size), the Thumb bit cleared."""
    done = subprocess.run(
        [chain.tool("nm"), "-S", "--defined-only", str(path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    table = {}
    for line in done.stdout.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2] in "TtWw":
            table[parts[3]] = (int(parts[0], 16) & ~1, int(parts[1], 16))
    return table
