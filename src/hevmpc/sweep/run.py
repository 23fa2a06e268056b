"""Running a sweep: one job per (variant, cycle, strategy), locally or on a Dask cluster.

The jobs run through ``hevmpc.jobs`` (the study's evaluation uses the same runner). Each
finished job is written as one part, atomically (``DIR/parts/job-NNNNN.json``), and
``DIR/results.parquet`` is rewritten atomically from the parts done so far after every one, in
job order: a sweep stopped at any moment (``kill -9`` included) keeps every finished row once,
and the same sweep file run again into the same folder runs only the missing jobs. ``sweep.json``
holds the sweep's identity (its settings, the variants' content hashes, the cycles' hashes); a
folder holding another sweep is refused (``force`` starts it over).

The NMPC runs with each variant's own lambda (``hevmpc.dp.study.vehicle_lambda``, derived once per
variant before any job and cached). Jobs are deterministic, so local processes and a cluster
give the same rows; only the timing columns (``TIMING_COLUMNS``) differ from run to run.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.jobs import remove_stale_parts, require_distributed, write_atomic
from hevmpc.jobs import run_jobs as run_job_list
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.sweep.config import Sweep, SweepSection
from hevmpc.vehicle.vehicle import Vehicle

IDENTITY_FILE = "sweep.json"
RESULTS_FILE = "results.parquet"
PARTS_DIR = "parts"
TIMING_PREFIXES = ("compute_us.", "job_s")
"""Columns that measure time (they differ between runs of the same job)."""


@dataclass(frozen=True)
class Job:
    """One run: a variant's vehicle on one cycle with one strategy."""

    index: int
    variant: int
    columns: dict[str, Any]
    vehicle: Vehicle
    cycle: Cycle
    strategy: str
    equivalence_factor: EquivalenceFactor | None = None
    """The variant's own lambda (NMPC only)."""


def timing_columns(columns: Sequence[str]) -> list[str]:
    """The columns of ``columns`` that measure time."""
    return [c for c in columns if c.startswith(TIMING_PREFIXES)]


def flatten(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts as dotted keys (``compute_us.median``); lists as JSON text (a column holds
    one value a row)."""
    out: dict[str, Any] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, list | tuple):
            out[name] = json.dumps(value)
        else:
            out[name] = value
    return out


def plan_jobs(sweep: Sweep, lambdas: dict[int, EquivalenceFactor] | None = None) -> list[Job]:
    """Every (variant, cycle, strategy), variant-major, in the file's order."""
    jobs: list[Job] = []
    for v in sweep.variants:
        for c in sweep.cycles:
            for s in sweep.section.strategies:
                factor = (lambdas or {}).get(v.index) if s == "nmpc" else None
                jobs.append(Job(len(jobs), v.index, v.columns, v.vehicle, c, s, factor))
    return jobs


def run_job(job: Job, section: SweepSection) -> dict[str, Any]:
    """One job's row: the variant's parameters, then its summary's keys flattened."""
    from hevmpc.policies import make_policy
    from hevmpc.sim.simulator import simulate

    start = time.perf_counter()
    options: dict[str, Any] = {}
    if job.strategy == "dp":
        options["cycle"] = job.cycle
        if section.soc0 is not None:
            options["soc0"] = section.soc0
    if job.strategy == "nmpc":
        options["horizon"] = section.horizon
        options["equivalence_factor"] = job.equivalence_factor
    policy = make_policy(job.strategy, job.vehicle, **options)
    horizon = section.horizon if job.strategy == "nmpc" else None
    trajectory = simulate(job.cycle, policy, soc0=section.soc0, horizon=horizon)
    summary = trajectory.summary()
    if section.dp_reference:
        from hevmpc.dp.reference import add_reference, dp_reference

        ref = dp_reference(job.vehicle, job.cycle, trajectory.soc_initial, trajectory.soc_final)
        summary = add_reference(summary, ref)
    return {
        **job.columns,
        **flatten(summary),
        "variant": job.variant,
        "job": job.index,
        "job_s": time.perf_counter() - start,
    }


def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item"):  # a NumPy scalar
        return value.item()
    return value


def _keep_row(index: int, row: dict[str, Any]) -> dict[str, Any]:
    """A job's row as JSON values (NumPy scalars as Python's, non-finite floats as null)."""
    return {k: _json_value(v) for k, v in row.items()}


def results_frame(rows: Sequence[dict[str, Any]]) -> pd.DataFrame:
    """The rows as one frame, columns in first-seen order (a strategy's own settings columns are
    empty in the others' rows)."""
    names = list(dict.fromkeys(k for r in rows for k in r))
    return pd.DataFrame([{k: r.get(k) for k in names} for r in rows], columns=names)


def open_sweep_dir(out: Path, identity: dict[str, Any], *, force: bool) -> None:
    """Make ``out`` ready: new, the same sweep's (resumed), or replaced with ``force``; another
    sweep's folder, or a folder that is not a sweep's, is refused without ``force``."""
    marker = out / IDENTITY_FILE
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out}: exists and is not a folder")
        same = marker.is_file() and json.loads(marker.read_text()) == identity
        if not same and not force:
            what = "another sweep's results" if marker.is_file() else "files that are not a sweep's"
            raise InputError(f"{out}: holds {what} (use --force to start it over)")
        if force:
            shutil.rmtree(out)
    (out / PARTS_DIR).mkdir(parents=True, exist_ok=True)
    if not marker.is_file():
        write_atomic(marker, lambda p: p.write_text(json.dumps(identity, indent=2) + "\n"))
    # what a killed run left half-written (the figures' temporary folders: write_report)
    remove_stale_parts(out / PARTS_DIR)
    for stale in out.glob(f".{RESULTS_FILE}.tmp-*"):
        stale.unlink(missing_ok=True)


def variant_lambdas(sweep: Sweep, progress: bool = False) -> dict[int, EquivalenceFactor]:
    """Each variant's own NMPC lambda (derived once per vehicle, cached), when NMPC is swept."""
    if "nmpc" not in sweep.section.strategies:
        return {}
    from hevmpc.dp.study import vehicle_lambda
    from hevmpc.progress import progress_iter

    return {
        v.index: vehicle_lambda(v.vehicle)
        for v in progress_iter(sweep.variants, total=len(sweep.variants), label="lambda", enabled=progress)
    }


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = False,
    on_part: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """Run the jobs of ``sweep`` not yet done in ``out``; the whole results frame.

    The jobs go through ``hevmpc.jobs.run_jobs`` (one part a job in ``out/parts``);
    ``results.parquet`` is rewritten from the parts after every job."""
    out = Path(out)
    if workers < 1:
        raise InputError(f"workers {workers}: must be at least 1")
    if scheduler:
        require_distributed()
    open_sweep_dir(out, sweep.identity, force=force)
    lambdas = variant_lambdas(sweep, progress)
    jobs = plan_jobs(sweep, lambdas)

    def publish(done: dict[int, dict[str, Any]]) -> None:
        frame = results_frame([done[i] for i in sorted(done)])
        write_atomic(out / RESULTS_FILE, lambda p: frame.to_parquet(p, index=False))

    def after_part(index: int, done: dict[int, dict[str, Any]]) -> None:
        publish(done)
        if on_part is not None:
            on_part(index)

    rows = run_job_list(
        functools.partial(run_job, section=sweep.section),
        jobs,
        keep=_keep_row,
        parts=out / PARTS_DIR,
        workers=workers,
        scheduler=scheduler,
        progress=progress,
        label="sweep",
        on_part=after_part,
    )
    publish(dict(enumerate(rows)))
    return pd.read_parquet(out / RESULTS_FILE)
