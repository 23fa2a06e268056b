"""Finding SUMO and its Python client.

SUMO comes from the ``eclipse-sumo`` wheel (a dependency of hevmpc), which ships the ``sumo`` and
``netconvert`` binaries and the pure-Python TraCI client in ``$SUMO_HOME/tools``. A SUMO install
elsewhere is used when the environment variable ``SUMO_HOME`` points at it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import ModuleType

from hevmpc.errors import InputError

SUMO_VERSION_TIMEOUT_S = 30.0


class SumoError(RuntimeError):
    """SUMO was found but failed: a crash, a hang cut by a timeout, a broken connection."""


class SumoNotFoundError(InputError):
    """SUMO is not installed where hevmpc looks; the message says how to install it."""


@dataclass(frozen=True)
class SumoTools:
    """Paths of one SUMO install: its home, the ``sumo`` and ``netconvert`` binaries, the ``tools`` folder."""

    home: Path
    sumo: Path
    netconvert: Path
    tools: Path

    @property
    def version(self) -> str:
        """First line of ``sumo --version`` without its ``Eclipse SUMO sumo`` prefix (cached per binary)."""
        return _sumo_version(str(self.sumo))


def _home_candidates() -> list[Path]:
    out = []
    env = os.environ.get("SUMO_HOME")
    if env:
        out.append(Path(env))
    try:
        import sumo  # the eclipse-sumo wheel

        out.append(Path(sumo.SUMO_HOME))
    except ImportError:
        pass
    return out


def find_sumo() -> SumoTools:
    """The SUMO install to use, or ``SumoNotFoundError`` saying what is missing."""
    tried = []
    for home in _home_candidates():
        sumo_bin, netconvert_bin = home / "bin" / "sumo", home / "bin" / "netconvert"
        tools = home / "tools"
        if sumo_bin.is_file() and netconvert_bin.is_file() and (tools / "traci").is_dir():
            return SumoTools(home, sumo_bin, netconvert_bin, tools)
        tried.append(str(home))
    where = f" (looked in {', '.join(tried)})" if tried else ""
    raise SumoNotFoundError(
        f"SUMO not found{where}: install it with `pip install eclipse-sumo==1.28.0` or set SUMO_HOME "
        "to a SUMO installation that has bin/sumo, bin/netconvert and tools/traci"
    )


@lru_cache(maxsize=4)
def _sumo_version(sumo_bin: str) -> str:
    try:
        done = subprocess.run(
            [sumo_bin, "--version"],
            capture_output=True,
            text=True,
            timeout=SUMO_VERSION_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SumoError(f"cannot run {sumo_bin} --version: {exc}") from None
    first = (done.stdout.strip().splitlines() or ["unknown"])[0]
    return first.removeprefix("Eclipse SUMO sumo ").strip()


def import_traci(tools: SumoTools) -> ModuleType:
    """SUMO's TraCI client, from the SUMO install's tools folder."""
    path = str(tools.tools)
    if path not in sys.path:
        sys.path.append(path)
    try:
        import traci
    except ImportError as exc:
        raise SumoNotFoundError(f"SUMO's Python client traci cannot be imported from {path}: {exc}") from None
    return traci
