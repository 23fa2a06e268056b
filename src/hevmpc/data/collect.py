"""NMPC-labelled datasets: closed-loop NMPC over drives from several initial SOCs.

An *episode* is one drive simulated from one initial SOC with the NMPC in the loop, through the
one simulator. At every step with positive demand (where the split matters and the network will
be asked) it records the features of the observation, the NMPC's optimal sequence u*(k..k+N-1),
the solve's status and time. Failed solves are kept with their status and are never trained on.

Resumable: episodes are written one Parquet part each, atomically, into ``DATASET_DIR.partial``
beside the output; a rerun after any interruption (even ``kill -9``) skips the parts that exist
and ends with the same dataset as an uninterrupted run. Only when all parts exist is the dataset
assembled (``samples.parquet`` + ``dataset.json``) and moved into place.

Interrupted (Ctrl-C, SIGTERM), the collection ends its workers at once (they leave the signal to
the parent: ``hevmpc.interrupts.worker_pool``) or cancels its work on the cluster, and keeps the
parts written so far.

Coverage (issue 14): a network is only asked where its data went, so the collection can widen it.

- SOC: ``soc_range`` is the window drawn SOCs come from (default: the range of ``soc0``), and
  ``soc_reset_steps`` = K restarts an episode every K steps at a SOC drawn uniformly from it. A
  reset is a fresh closed-loop run of the NMPC (plant SOC and solver state) on the drive's steps
  [a, a + K), simulated on the drive from step a with ``horizon`` more steps so that every
  recorded step sees the drive's true preview; samples keep the drive's step numbers. The drawn
  SOCs come from the seed's ``SeedSequence`` (episode by episode), so they are deterministic.
- Speed: ``speed_scales`` adds each drive once more per factor f, speed x f on a time axis
  stretched by sqrt(f) (``scaled_drive``): accelerations scale by sqrt(f), the distance by
  f^1.5; the cycle validator (|a| <= 5 m/s^2) checks the result.

Preview: ``preview`` = a forecast kind gives the NMPC, and so the recorded features, the
forecast its deployment will have instead of the drive's true future (SPEC "Preview"); the plant
drives the true drive. A drive's forecast is made once on the whole drive, and each reset segment
reads its rows of it, so a forecaster that reads the speed history or the route position sees the
drive's, not the segment's. The predictor's content hash belongs to the collection's identity.

Parallel: local worker processes, or a Dask distributed cluster (``scheduler`` address). Episodes
are deterministic (the NMPC has no randomness); the seed's ``SeedSequence`` only draws the extra
initial SOCs needed to reach ``min_samples``, so either backend gives the same samples.

The vehicle (default: the default vehicle) is the NMPC's and the drives' demand; it belongs to the
collection's identity (its content hash), so a rerun with another vehicle does not resume. The
NMPC's lambda is resolved once, before any episode: the configured lambda file (refused if made
for another vehicle), else the packaged default study's for the default vehicle, else one derived
for this vehicle (``hevmpc.dp.study.vehicle_lambda``, cached). ``dataset.json`` records the
vehicle's name and content hash and where the lambda came from.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import as_completed
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.interrupts import worker_pool
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.vehicle.vehicle import Vehicle

PARTIAL_SUFFIX = ".partial"
CONFIG_FILE = "collection.json"
PART_PREFIX = "episode-"


class CollectionConfig(BaseModel):
    """What to collect (the dataset's identity: a change gives another dataset)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    soc0: list[float] = Field(min_length=1)
    """Initial SOCs; every drive is run from each."""
    min_samples: int = Field(ge=1)
    """At least this many samples: episodes from extra initial SOCs are added until reached."""
    horizon: int = Field(ge=1)
    seed: int
    """Draws the extra initial SOCs and the reset SOCs (uniform over ``soc_range``)."""
    soc_range: tuple[float, float] | None = None
    """[low, high] of the drawn SOCs; default: the range of ``soc0``."""
    soc_reset_steps: int | None = Field(default=None, ge=1)
    """Restart every episode each this many steps at a drawn SOC (module docstring); None: never."""
    speed_scales: list[float] = Field(default_factory=list)
    """Each drive is also collected at speed x f (time x sqrt(f)) for every factor f here."""
    lambda_file: str | None = None
    """lambda.json for the NMPC; the package default when absent."""
    features: list[str] | None = None
    """Feature names (hevmpc.policies.features); default: the paper's plus the richer set."""
    preview: str = "perfect"
    """What the NMPC previews (``hevmpc.preview``): the drive's true future (``perfect``, the
    paper's) or a forecast kind, so that the network learns from the forecast its deployment will
    have (module docstring)."""
    predictor: str | None = None
    """The fitted forecaster (``hevmpc predict fit``'s folder) of a ``preview`` that takes one;
    default: the shipped one."""


@dataclass(frozen=True)
class Episode:
    """One closed-loop NMPC run over a drive, from ``soc0``, restarted at each of ``resets``."""

    index: int
    drive: Cycle
    soc0: float
    resets: tuple[tuple[int, float], ...] = ()
    """(step, SOC) where the run restarts at that SOC, in increasing step order."""


def scaled_drive(drive: Cycle, factor: float) -> Cycle:
    """``drive`` at ``factor`` x its speed on a time axis stretched by sqrt(factor) (so its
    accelerations scale by sqrt(factor)), resampled to its sample time; named ``<name>-x<f>``."""
    if not factor > 0:
        raise InputError(f"collect: speed scale {factor}: must be positive")
    stretch = float(np.sqrt(factor))
    return Cycle.from_arrays(
        f"{drive.name}-x{factor:g}",
        drive.time_s * stretch,
        drive.speed_mps * factor,
        drive.grade_pct,
        sample_time_s=drive.sample_time_s,
        source=f"{drive.source or drive.name} at speed x{factor:g}, time x{stretch:.4g}",
    )


def with_scaled_drives(drives: Sequence[Cycle], scales: Sequence[float]) -> list[Cycle]:
    """The drives followed by each of them at every speed scale (``scaled_drive``)."""
    return [*drives, *(scaled_drive(d, f) for f in scales for d in drives)]


def default_features(horizon: int, full: bool = False) -> list[str]:
    """The paper's inputs (SOC, previewed accelerations) plus what richer sets need; in full
    operation (``full``) also how long the engine has run (the start a stop would cost)."""
    from hevmpc.policies.features import paper_features

    extra = [
        "speed_mps",
        *(f"demand_torque_{i}" for i in range(horizon)),
        *(f"speed_{i}" for i in range(horizon)),
        *(["engine_on_time_s"] if full else []),
    ]
    return [*paper_features(horizon), *extra]


def is_full(vehicle: Vehicle | None) -> bool:
    """Whether ``vehicle`` runs in full-hybrid operation (its datasets carry the engine state)."""
    return vehicle is not None and vehicle.params.operation.mode == "full"


class _Recorder(Policy):
    """Wraps the NMPC: decides as it does and records each solve's sample."""

    name = "nmpc"

    def __init__(self, nmpc: Any, features: Sequence[str]) -> None:
        super().__init__(nmpc.vehicle)
        from hevmpc.policies.features import FeatureExtractor

        self.nmpc = nmpc
        self.extract = FeatureExtractor(features)
        self.n_features = len(features)
        self.rows: list[tuple[int, np.ndarray, np.ndarray, str, float, np.ndarray]] = []

    def reset(self) -> None:
        self.nmpc.reset()
        self.rows = []

    def decide(self, obs: Observation) -> Decision:
        from hevmpc.learn.dagger import nmpc_sample

        step = self.nmpc.step(obs)
        if obs.moving and obs.demand_torque_nm > 0:
            x = self.extract(obs, np.empty(self.n_features))
            self.rows.append((obs.step, x, *nmpc_sample(step, self.nmpc.horizon)))
        return Decision(step.u, step.fallback, step.engine_on)


def run_episode(
    episode: Episode,
    config: CollectionConfig,
    vehicle: Vehicle | None = None,
    equivalence_factor: EquivalenceFactor | None = None,
) -> pd.DataFrame:
    """One drive from one initial SOC with the NMPC in the loop; its samples as a frame.

    ``vehicle`` defaults to the default vehicle; ``equivalence_factor`` (the NMPC's lambda) to
    the one ``config.lambda_file`` or the package gives (``NmpcPolicy``)."""
    from hevmpc.learn.dataset import engine_names, samples_frame
    from hevmpc.policies.base import PREVIEW_FIELDS
    from hevmpc.policies.nmpc import NmpcPolicy
    from hevmpc.policies.nmpc_settings import labelling_nmpc_settings
    from hevmpc.preview import forecast_preview, make_forecaster
    from hevmpc.sim.simulator import simulate

    vehicle = vehicle or Vehicle.default()
    full = is_full(vehicle)
    features = config.features or default_features(config.horizon, full)
    settings = labelling_nmpc_settings()
    nmpc = NmpcPolicy(
        vehicle,
        horizon=config.horizon,
        lambda_file=config.lambda_file,
        equivalence_factor=equivalence_factor,
        settings=settings,
    )
    recorder = _Recorder(nmpc, features)
    drive = episode.drive
    forecaster = make_forecaster(config.preview, config.predictor)
    forecast = None
    if forecaster is not None:  # made once on the whole drive (module docstring)
        forecast = forecast_preview(vehicle, drive, forecaster, config.horizon, PREVIEW_FIELDS)
    if not episode.resets:
        simulate(drive, recorder, soc0=episode.soc0, horizon=config.horizon, preview=forecast or "perfect")
        rows = recorder.rows
    else:
        rows = []
        starts = [(0, episode.soc0), *episode.resets]
        ends = [s for s, _ in episode.resets] + [drive.n_steps]
        for (start, soc), end in zip(starts, ends, strict=True):
            # the segment's steps plus the preview they read, so every recorded step sees the drive
            last = min(end + config.horizon, drive.n_steps)
            segment = Cycle.from_arrays(
                drive.name,
                drive.time_s[start : last + 1],
                drive.speed_mps[start : last + 1],
                drive.grade_pct[start : last + 1],
                sample_time_s=drive.sample_time_s,
            )
            preview = "perfect" if forecast is None else forecast.rows(start, last)
            simulate(segment, recorder, soc0=soc, horizon=config.horizon, preview=preview)
            rows += [(start + r[0], *r[1:]) for r in recorder.rows if r[0] < end - start]
    n = len(rows)
    frame = samples_frame(
        features,
        [drive.name] * n,
        [r[0] for r in rows],
        np.array([r[1] for r in rows]).reshape(n, len(features)),
        np.array([r[2] for r in rows]).reshape(n, config.horizon),
        status=[r[3] for r in rows],
        solve_us=[r[4] for r in rows],
    )
    if full:
        on = np.array([r[5] for r in rows]).reshape(n, config.horizon)
        for i in range(config.horizon):
            frame[engine_names(config.horizon)[i]] = on[:, i]
    frame.insert(2, "episode", episode.index)
    frame.insert(3, "soc0", episode.soc0)
    return frame


def plan_episodes(
    drives: Sequence[Cycle], config: CollectionConfig, vehicle: Vehicle | None = None
) -> list[Episode]:
    """Every drive from every ``soc0``, then from extra drawn SOCs until ``min_samples`` is
    reached (counting the steps with positive demand of ``vehicle``, default the default
    vehicle: the steps that become samples); with ``soc_reset_steps``, each episode's resets."""
    if not drives:
        raise InputError("collect: no drives to collect on")
    drives = with_scaled_drives(drives, config.speed_scales)
    vehicle = vehicle or Vehicle.default()
    for d in drives:
        if abs(d.sample_time_s - vehicle.sample_time_s) > 1e-12:
            raise InputError(
                f"collect: drive {d.name!r} has sample time {d.sample_time_s:g} s, the vehicle "
                f"{vehicle.params.name!r} {vehicle.sample_time_s:g} s"
            )
    per_drive = [int(np.sum(vehicle.demand(d).demand_torque_nm > 0)) for d in drives]
    if sum(per_drive) == 0:
        raise InputError("collect: the drives never demand positive torque")
    episodes = [Episode(0, d, s) for s in config.soc0 for d in drives]
    total = len(config.soc0) * sum(per_drive)
    rng = np.random.default_rng(np.random.SeedSequence(config.seed))
    lo, hi = config.soc_range or (min(config.soc0), max(config.soc0))
    if not lo <= hi:
        raise InputError(f"collect: soc_range [{lo}, {hi}]: low above high")
    while total < config.min_samples:
        soc = float(rng.uniform(lo, hi)) if hi > lo else lo
        for d, count in zip(drives, per_drive, strict=True):
            episodes.append(Episode(0, d, soc))
            total += count
    k = config.soc_reset_steps
    # the resets come from their own stream, so adding them leaves the extra episodes' SOCs alone
    resets = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(1,)))
    planned = []
    for i, e in enumerate(episodes):
        points: tuple[tuple[int, float], ...] = ()
        if k is not None:
            points = tuple((s, float(resets.uniform(lo, hi))) for s in range(k, e.drive.n_steps, k))
        planned.append(Episode(i, e.drive, e.soc0, points))
    return planned


def _part_name(index: int) -> str:
    return f"{PART_PREFIX}{index:05d}.parquet"


def partial_dir(out: str | Path) -> Path:
    """Where the episodes of a collection into ``out`` are kept until all are done."""
    out = Path(out)
    return out.with_name(out.name + PARTIAL_SUFFIX)


def describe_partial(out: str | Path) -> str | None:
    """What an unfinished collection into ``out`` has kept for a rerun (None if nothing)."""
    partial = partial_dir(out)
    try:
        total = json.loads((partial / CONFIG_FILE).read_text())["episodes"]
    except (OSError, ValueError, KeyError):
        return None
    done = len(list(partial.glob(f"{PART_PREFIX}*.parquet")))
    return f"{done} of {total} episodes kept in {partial} (the same command resumes)"


def _write_part(folder: Path, index: int, frame: pd.DataFrame) -> None:
    target = folder / _part_name(index)
    tmp = folder / f".{target.name}.tmp-{os.getpid()}"
    try:
        frame.to_parquet(tmp, index=False)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _open_partial(partial: Path, identity: dict[str, Any]) -> None:
    partial.mkdir(parents=True, exist_ok=True)
    marker = partial / CONFIG_FILE
    if marker.exists():
        if json.loads(marker.read_text()) != identity:
            raise InputError(
                f"{partial}: an interrupted collection with another configuration is there; "
                "remove it or collect into another folder"
            )
    else:
        tmp = partial / f".{CONFIG_FILE}.tmp"
        tmp.write_text(json.dumps(identity, indent=2) + "\n")
        os.replace(tmp, marker)
    for stale in partial.glob(".*.tmp-*"):
        stale.unlink()


@dataclass(frozen=True)
class _Nmpc:
    """What every episode's NMPC is built from besides the configuration (sent to each worker)."""

    vehicle: Vehicle
    equivalence_factor: EquivalenceFactor


def _local_results(
    todo: list[Episode], config: CollectionConfig, nmpc: _Nmpc, workers: int
) -> Generator[tuple[int, pd.DataFrame], None, None]:
    args = (config, nmpc.vehicle, nmpc.equivalence_factor)
    if workers <= 1:
        for e in todo:
            yield e.index, run_episode(e, *args)
        return
    # closed early (an interrupt, a failed episode), the pool ends its workers at once
    with worker_pool(workers) as pool:
        futures = {pool.submit(run_episode, e, *args): e.index for e in todo}
        for future in as_completed(futures):
            yield futures[future], future.result()


def _dask_results(
    todo: list[Episode], config: CollectionConfig, nmpc: _Nmpc, address: str
) -> Generator[tuple[int, pd.DataFrame], None, None]:
    from distributed import Client
    from distributed import as_completed as dask_completed

    try:
        client = Client(address, timeout="20s")
    except OSError as exc:
        raise InputError(f"--scheduler {address}: cannot connect ({exc})") from None
    futures = []
    try:
        args = (config, nmpc.vehicle, nmpc.equivalence_factor)
        futures = [
            client.submit(run_episode, e, *args, key=f"hevmpc-episode-{e.index}", pure=False) for e in todo
        ]
        index_of = {f.key: e.index for f, e in zip(futures, todo, strict=True)}
        for future in dask_completed(futures):
            yield index_of[future.key], future.result()
    except BaseException:
        client.cancel(futures)  # the cluster stops working for a collection that has stopped
        raise
    finally:
        client.close()


def _predictor_hash(config: CollectionConfig, vehicle: Vehicle, drives: Sequence[Cycle]) -> str | None:
    """Check the preview before any episode (an unknown kind, a predictor of another kind, sample
    time or route: one line, exit 2); the content hash of its predictor file, if it has one."""
    from hevmpc.preview import make_forecaster
    from hevmpc.preview.predictor import PREDICTOR_FILE, check_forecaster

    forecaster = make_forecaster(config.preview, config.predictor)
    if forecaster is not None:
        for drive in drives:
            check_forecaster(forecaster, vehicle, drive)
    if config.predictor is None:
        return None
    path = Path(config.predictor)
    file = path / PREDICTOR_FILE if path.is_dir() else path
    return hashlib.sha256(file.read_bytes()).hexdigest()[:16]


def collect(
    drives: Sequence[Cycle],
    config: CollectionConfig,
    out: str | Path,
    *,
    vehicle: Vehicle | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = False,
    on_part: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Collect into ``out`` (which must not exist) with ``vehicle`` (default: the default
    vehicle); returns the dataset's ``dataset.json``."""
    from hevmpc import __version__
    from hevmpc.learn.dataset import write_dataset
    from hevmpc.progress import progress_iter

    out = Path(out)
    if out.exists():
        raise InputError(f"{out}: output folder exists (use --force to replace it)")
    vehicle = vehicle or Vehicle.default()
    predictor = _predictor_hash(config, vehicle, drives)
    episodes = plan_episodes(drives, config, vehicle)
    from hevmpc.dp.study import nmpc_lambda

    factor, lambda_origin = nmpc_lambda(vehicle, config.lambda_file)
    nmpc = _Nmpc(vehicle, factor)
    identity = {
        "config": config.model_dump(),
        "vehicle": vehicle.content_hash,
        "drives": [d.name for d in drives],
        "drive_hash": [hashlib.sha256(np.asarray(d.speed_mps).tobytes()).hexdigest()[:16] for d in drives],
        "episodes": len(episodes),
        **({"predictor_sha256": predictor} if predictor else {}),
    }
    partial = partial_dir(out)
    _open_partial(partial, identity)
    todo = [e for e in episodes if not (partial / _part_name(e.index)).exists()]
    results = (
        _dask_results(todo, config, nmpc, scheduler)
        if scheduler
        else _local_results(todo, config, nmpc, workers)
    )
    # closing: whatever stops the loop ends the workers now, not when the generator is collected
    with closing(results):
        for index, frame in progress_iter(results, total=len(todo), label="collect", enabled=progress):
            _write_part(partial, index, frame)
            if on_part is not None:
                on_part(index)

    frames = [pd.read_parquet(partial / _part_name(e.index)) for e in episodes]
    samples = pd.concat(frames, ignore_index=True)
    features = config.features or default_features(config.horizon, is_full(vehicle))
    meta = {
        "features": features,
        "horizon": config.horizon,
        "config": identity,
        "vehicle": {
            **vehicle.params.model_dump(include={"name", "description", "sample_time_s"}),
            "content_sha256": vehicle.content_hash,
        },
        "lambda": lambda_origin,
        "code_version": __version__,
        "samples": len(samples),
        "trainable": int((samples["status"] == "ok").sum()),
        "status_counts": samples["status"].value_counts().to_dict(),
        "episodes": [
            {"index": e.index, "drive": e.drive.name, "soc0": e.soc0, "resets": len(e.resets)}
            for e in episodes
        ],
    }
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        write_dataset(tmp, samples, meta)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(partial, ignore_errors=True)
    return json.loads((out / "dataset.json").read_text())
