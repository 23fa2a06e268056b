"""Repeated drives of one route: generation with SUMO, the drive set on disk, the average drive.

``generate_drives`` builds the route's network once, then simulates each drive with its own
random generator (children of ``numpy.random.SeedSequence(seed)``), in parallel worker processes
when there are several. A failed drive (ego stuck, teleported, in a collision) is redrawn from a
fresh child of its own seed, so the other drives do not change, and the redraw is logged and
recorded in ``drives.json``. The same route and seed give byte-identical files.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import tempfile
from concurrent.futures import as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.route.model import Route, route_from_data
from hevmpc.cycles.route.network import Network, build_network
from hevmpc.cycles.route.simulation import STEP_LENGTH_S, DriveRun, run_drive
from hevmpc.cycles.route.statistics import (
    BAND_SIGMA,
    DISTANCE_GRID_M,
    distance_grid,
    speed_by_distance,
    trained_band,
)
from hevmpc.cycles.route.sumo_tools import SumoError, SumoTools, find_sumo
from hevmpc.cycles.route.variation import (
    SCENARIOS,
    TRAINED,
    TRAINED_SCENARIO,
    UNTRAINED,
    UNTRAINED_SCENARIOS,
    DriveSettings,
    draw_settings,
)
from hevmpc.errors import InputError
from hevmpc.interrupts import worker_pool
from hevmpc.progress import progress_bar

log = logging.getLogger(__name__)

DRIVES_FILE = "drives.json"
FIGURE_FILE = "drives.png"
FORMAT = "hevmpc-route-drives/1"
DEFAULT_N_DRIVES = 12
DEFAULT_UNTRAINED_FRACTION = 0.25
"""12 drives, 9 trained and 3 untrained: the paper's Table 3 evaluates three untrained drives."""
MAX_N_DRIVES = 1000
MAX_ATTEMPTS = 5
"""A drive is redrawn at most this many times less one; then generation fails."""
MAX_WORKERS = 8


def drive_file(index: int) -> str:
    """File name of a drive in a drive-set folder: ``drive_NNN.csv``, NNN the drive's index."""
    return f"drive_{index:03d}.csv"


@dataclass(frozen=True)
class DriveSet:
    """Drives of one route with their settings; ``info[i]`` describes ``drives[i]``."""

    route: Route
    seed: int
    drives: list[Cycle]
    info: list[dict]
    untrained_fraction: float
    generator: dict[str, object] = field(default_factory=dict)
    """SUMO version, step length and hevmpc version that made the drives."""

    def by_set(self, drive_set: str) -> list[Cycle]:
        """The drives of one set, ``"trained"`` or ``"untrained"``, in order."""
        return [c for c, i in zip(self.drives, self.info, strict=True) if i["set"] == drive_set]

    @property
    def trained(self) -> list[Cycle]:
        """The drives of the trained set, in order."""
        return self.by_set(TRAINED)

    @property
    def untrained(self) -> list[Cycle]:
        """The drives of the untrained set, in order."""
        return self.by_set(UNTRAINED)

    def to_json(self) -> dict[str, object]:
        """The content of ``drives.json``: format, route, seed, band, generator and each drive's info."""
        return {
            "format": FORMAT,
            "route": self.route.model_dump(),
            "route_length_m": self.route.length_m,
            "seed": self.seed,
            "n": len(self.drives),
            "untrained_fraction": self.untrained_fraction,
            "sample_time_s": STEP_LENGTH_S,
            "band": {"basis": "trained drives", "sigma": BAND_SIGMA, "distance_grid_m": DISTANCE_GRID_M},
            "generator": self.generator,
            "drives": self.info,
        }

    def to_dir(self, path: str | Path) -> Path:
        """Write ``drive_NNN.csv`` per drive and ``drives.json`` (the figure is the caller's:
        ``hevmpc.cycles.route.figure.plot_drives``)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for cycle, info in zip(self.drives, self.info, strict=True):
            cycle.to_csv(path / info["file"])
        (path / DRIVES_FILE).write_text(json.dumps(self.to_json(), indent=2) + "\n")
        return path

    @classmethod
    def from_dir(cls, path: str | Path) -> DriveSet:
        """Read a folder written by ``to_dir`` (or ``hevmpc route drives``)."""
        path = Path(path)
        index = path / DRIVES_FILE
        try:
            data = json.loads(index.read_text())
        except FileNotFoundError:
            raise InputError(f"{path}: no {DRIVES_FILE} (not a route drives folder)") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"{index}: cannot read ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise InputError(f"{index}: format is not {FORMAT!r}")
        try:
            route = route_from_data(data["route"], source=f"{index}: route")
            drives = []
            for info in data["drives"]:
                cycle = Cycle.from_csv(path / info["file"], name=info["name"])
                drives.append(replace(cycle, source=_source(route, data["seed"]), metadata=dict(info)))
            return cls(
                route,
                int(data["seed"]),
                drives,
                list(data["drives"]),
                float(data["untrained_fraction"]),
                dict(data.get("generator", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"{index}: malformed ({type(exc).__name__}: {exc})") from None


def _source(route: Route, seed: int) -> str:
    return f"SUMO drive of route {route.name} (seed {seed})"


def drive_sets(n: int, untrained_fraction: float) -> list[str]:
    """Scenario of each drive: trained drives first, then untrained ones taking turns."""
    n_untrained = round(n * untrained_fraction)
    n_trained = n - n_untrained
    return [TRAINED_SCENARIO] * n_trained + [
        UNTRAINED_SCENARIOS[j % len(UNTRAINED_SCENARIOS)] for j in range(n_untrained)
    ]


@dataclass(frozen=True)
class _Job:
    route: Route
    network: Network
    tools: SumoTools
    folder: Path
    index: int
    scenario: str
    seed: np.random.SeedSequence


@dataclass
class _Done:
    index: int
    settings: DriveSettings
    run: DriveRun
    attempt: int
    spawn_key: tuple[int, ...]
    """Of the SeedSequence (with the ``seed`` as entropy) that drew the drive's settings."""
    redraws: list[dict[str, object]]


def _attempt_seed(child: np.random.SeedSequence, attempt: int) -> np.random.SeedSequence:
    if attempt == 0:
        return child
    return np.random.SeedSequence(child.entropy, spawn_key=(*child.spawn_key, attempt))


def _simulate(job: _Job) -> _Done:
    redraws: list[dict[str, object]] = []
    scenario = SCENARIOS[job.scenario]
    for attempt in range(MAX_ATTEMPTS):
        seed = _attempt_seed(job.seed, attempt)
        settings = draw_settings(job.route, scenario, np.random.default_rng(seed))
        run = run_drive(job.route, job.network, settings, job.tools, job.folder, f"drive{job.index:03d}")
        if run.failure is None:
            return _Done(job.index, settings, run, attempt, tuple(seed.spawn_key), redraws)
        redraws.append(
            {
                "attempt": attempt,
                "reason": run.failure,
                "traffic": settings.traffic(),
                "driver": settings.driver(),
            }
        )
    raise SumoError(
        f"drive {job.index}: every one of {MAX_ATTEMPTS} attempts failed; last: {redraws[-1]['reason']}"
    )


class _Stopped(BaseException):
    """A pool worker's drive unwinding because the pool ends the worker (SIGTERM)."""


_in_drive = False
"""Whether this pool worker is inside a drive (and may have a SUMO running)."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    if _in_drive:
        raise _Stopped
    os._exit(128 + signum)


def _simulate_in_worker(job: _Job) -> _Done:
    """``_simulate`` in a worker of the pool. The pool ends its workers with SIGTERM; by default
    that would leave the drive's SUMO behind (a SUMO still waiting for its TraCI connection never
    quits, and it ignores Ctrl-C as the worker does), so here the signal unwinds the drive, whose
    ``finally`` kills its SUMO, and then the worker exits. Between drives it exits at once."""
    global _in_drive
    signal.signal(signal.SIGTERM, _on_sigterm)
    _in_drive = True
    try:
        return _simulate(job)
    except _Stopped:
        os._exit(128 + signal.SIGTERM)
    finally:
        _in_drive = False


def _default_workers(n: int) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(n, cores, MAX_WORKERS))


def generate_drives(
    route: Route,
    n: int,
    seed: int,
    *,
    untrained_fraction: float = DEFAULT_UNTRAINED_FRACTION,
    progress: bool = False,
    workers: int | None = None,
) -> DriveSet:
    """Simulate ``n`` drives of ``route`` with SUMO; the same arguments give the same drives.

    ``round(n * untrained_fraction)`` drives are untrained (the last ones), the others trained.
    ``workers`` processes run drives in parallel (default: one per available core, at most ``n``).
    """
    if not isinstance(n, int) or not 1 <= n <= MAX_N_DRIVES:
        raise InputError(f"number of drives must be an integer from 1 to {MAX_N_DRIVES}, got {n!r}")
    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if not 0.0 <= untrained_fraction <= 1.0:
        raise InputError(f"untrained fraction must be within [0, 1], got {untrained_fraction!r}")
    scenarios = drive_sets(n, untrained_fraction)
    tools = find_sumo()
    workers = _default_workers(n) if workers is None else max(1, min(int(workers), n))
    children = np.random.SeedSequence(seed).spawn(n)
    with tempfile.TemporaryDirectory(prefix="hevmpc-route-") as tmp:
        folder = Path(tmp)
        network = build_network(route, folder, tools)
        jobs = [_Job(route, network, tools, folder, i, scenarios[i], children[i]) for i in range(n)]
        done = _run_jobs(jobs, workers, progress)
    drives, infos = [], []
    for d in sorted(done, key=lambda d: d.index):
        for redraw in d.redraws:
            log.warning(
                "route drive %d, attempt %d: %s; redrawn", d.index, redraw["attempt"], redraw["reason"]
            )
        cycle, info = _to_cycle(route, seed, d)
        drives.append(cycle)
        infos.append(info)
    generator = {"sumo_version": tools.version, "step_length_s": STEP_LENGTH_S, "hevmpc_version": _version()}
    _add_band_info(drives, infos)
    drives = [replace(c, metadata=dict(i)) for c, i in zip(drives, infos, strict=True)]
    return DriveSet(route, seed, drives, infos, untrained_fraction, generator)


def _version() -> str:
    from hevmpc import __version__

    return __version__


def _run_jobs(jobs: list[_Job], workers: int, progress: bool) -> list[_Done]:
    if workers == 1:
        out = []
        with progress_bar(
            len(jobs), label="route drives", unit="drives", per_minute=True, enabled=progress
        ) as advance:
            for job in jobs:
                out.append(_simulate(job))
                advance()
        return out
    # On a signal (or a failed drive) the pool's workers are ended at once, not waited for: each
    # one's SUMO quits as its TraCI socket closes, and the drives folder is removed by the caller.
    results: list[_Done] = []
    with worker_pool(workers) as pool:
        # submitted before the progress bar starts its thread: forked workers start from a
        # process without it
        futures = [pool.submit(_simulate_in_worker, job) for job in jobs]
        with progress_bar(
            len(jobs), label="route drives", unit="drives", per_minute=True, enabled=progress
        ) as advance:
            for fut in as_completed(futures):
                results.append(fut.result())
                advance()
    return results


def _csv_digits(x: np.ndarray) -> np.ndarray:
    return np.array([float(f"{v:.10g}") for v in x])


def _to_cycle(route: Route, seed: int, d: _Done) -> tuple[Cycle, dict]:
    name = f"drive_{d.index:03d}"
    # to the CSV's 10 digits, so that the drives in memory equal those read back from the files
    v = _csv_digits(d.run.speed_mps)
    t = np.arange(len(v)) * STEP_LENGTH_S
    grade = _csv_digits(route.grade_at(d.run.distance_m))
    cycle = Cycle.from_arrays(name, t, v, grade, sample_time_s=STEP_LENGTH_S, source=_source(route, seed))
    at_red = [
        s for s in d.run.stops if s.get("signal") and str(s.get("signal_state", "")).lower() in ("r", "y")
    ]
    info = {
        "index": d.index,
        "name": name,
        "file": drive_file(d.index),
        "set": d.settings.drive_set,
        "scenario": d.settings.scenario,
        "seed_spawn_key": list(d.spawn_key),
        "attempts": d.attempt + 1,
        "redraws": d.redraws,
        "traffic": d.settings.traffic()
        | {"ego_departed_s": d.run.depart_s, "background_teleports": d.run.background_teleports},
        "driver": d.settings.driver(),
        "length_m": round(cycle.distance_km * 1000.0, 2),
        "duration_s": cycle.duration_s,
        "stops": cycle.stops,
        "stops_at_red": len(at_red),
        "stop_list": d.run.stops,
        "mean_speed_kph": round(cycle.distance_km / (cycle.duration_s / 3600.0), 3),
    }
    return cycle, info


# ---- speed by distance, the trained band and the average drive -------------------------------


def _add_band_info(drives: list[Cycle], infos: list[dict]) -> None:
    trained = [c for c, i in zip(drives, infos, strict=True) if i["set"] == TRAINED]
    if not trained:
        return
    length = float(np.mean([c.distance_km * 1000.0 for c in trained]))
    grid = distance_grid(length)
    mean, sd = trained_band(trained, grid, length)
    for cycle, info in zip(drives, infos, strict=True):
        v = speed_by_distance(cycle, grid, length)
        info["outside_band_fraction"] = round(float(np.mean(np.abs(v - mean) > BAND_SIGMA * sd + 1e-9)), 4)
