"""Built-in route drives: a small fixed set of drives of the default route, by name.

``route-trained-01`` ... and ``route-untrained-01`` ... are drives of the default route made with
a fixed seed, and ``route-average`` is the average of the trained ones (``average_profile``), the
drive on which the DP computes the equivalence factor. They are simulated on first use (some ten
seconds) and cached under ``$HEVMPC_CACHE_DIR/route-drives/<key>`` (default cache folder
``~/.cache/hevmpc``), where the key hashes the route, the seed, the counts, the hevmpc version
and the source of the route package, so a change to any of them makes a new set.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.route.drives import DriveSet, generate_drives
from hevmpc.cycles.route.model import DEFAULT_ROUTE, load_route
from hevmpc.cycles.route.statistics import average_profile
from hevmpc.cycles.route.variation import TRAINED, UNTRAINED
from hevmpc.errors import InputError

BUILTIN_SEED = 2024
BUILTIN_N_DRIVES = 8
BUILTIN_UNTRAINED_FRACTION = 0.25
"""Eight drives: six trained, two untrained."""
AVERAGE_NAME = "route-average"
CACHE_ENV = "HEVMPC_CACHE_DIR"
CACHE_SUBDIR = "route-drives"
_SOURCE_MODULES = (
    "model.py",
    "network.py",
    "simulation.py",
    "variation.py",
    "drives.py",
    "statistics.py",
    "default_route.toml",
)


def cache_root() -> Path:
    """Folder of the built-in drive sets: ``route-drives`` in ``$HEVMPC_CACHE_DIR`` or ``~/.cache/hevmpc``."""
    env = os.environ.get(CACHE_ENV)
    base = Path(env) if env else Path.home() / ".cache" / "hevmpc"
    return base / CACHE_SUBDIR


def _cache_key() -> str:
    from hevmpc import __version__

    h = hashlib.sha256()
    route = load_route(DEFAULT_ROUTE)
    spec = {
        "route": route.model_dump(),
        "seed": BUILTIN_SEED,
        "n": BUILTIN_N_DRIVES,
        "untrained_fraction": BUILTIN_UNTRAINED_FRACTION,
        "hevmpc": __version__,
    }
    h.update(json.dumps(spec, sort_keys=True).encode())
    package = resources.files("hevmpc.cycles.route")
    for name in _SOURCE_MODULES:
        h.update(package.joinpath(name).read_bytes())
    return h.hexdigest()[:16]


def _names(drive_set: DriveSet) -> dict[str, int]:
    names, counts = {}, {TRAINED: 0, UNTRAINED: 0}
    for i, info in enumerate(drive_set.info):
        counts[info["set"]] += 1
        names[f"route-{info['set']}-{counts[info['set']]:02d}"] = i
    return names


@lru_cache(maxsize=1)
def _builtin_set() -> DriveSet:
    folder = cache_root() / _cache_key()
    if (folder / "drives.json").exists():
        try:
            return DriveSet.from_dir(folder)
        except InputError:  # a damaged cache: make it again
            shutil.rmtree(folder, ignore_errors=True)
    drive_set = generate_drives(
        load_route(DEFAULT_ROUTE),
        BUILTIN_N_DRIVES,
        BUILTIN_SEED,
        untrained_fraction=BUILTIN_UNTRAINED_FRACTION,
    )
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
    try:
        drive_set.to_dir(tmp)
        try:
            tmp.rename(folder)  # atomic: the cache appears complete or not at all
        except OSError:  # another process made it first
            if not (folder / "drives.json").exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return DriveSet.from_dir(folder)


def _builtin_cycles() -> dict[str, Cycle]:
    drive_set = _builtin_set()
    out = {}
    for name, i in _names(drive_set).items():
        cycle = drive_set.drives[i]
        out[name] = replace(cycle, name=name, source=f"{cycle.source}, {drive_set.info[i]['set']}")
    average = average_profile(drive_set.trained)
    out[AVERAGE_NAME] = replace(average, source=f"average of the built-in trained drives ({average.source})")
    return out


def list_builtin_drives() -> list[dict[str, object]]:
    """The built-in route drives as ``{name, duration_s, distance_km, source}``.

    Cheap once the drives are cached; the first call on a machine simulates them with SUMO
    (some ten seconds on two cores) and caches them.
    """
    return [c.describe() for c in _builtin_cycles().values()]


def builtin_drive(name: str) -> Cycle:
    """A built-in route drive by name (see ``list_builtin_drives``)."""
    cycles = _builtin_cycles()
    if name not in cycles:
        raise InputError(f"unknown route drive {name!r}: built-in route drives are {', '.join(cycles)}")
    return cycles[name]


def builtin_trained_drives() -> list[Cycle]:
    """The built-in trained drives (``route-trained-01`` ...), in order."""
    return [cycle for name, cycle in _builtin_cycles().items() if name.startswith(f"route-{TRAINED}-")]
