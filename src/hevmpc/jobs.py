"""Independent jobs, run in this process, in local worker processes or on a Dask cluster, each
finished one kept as a part: the runner of ``hevmpc sweep`` and of the study's evaluation.

``run(job)`` computes a job's result in a worker (in this process with one worker); jobs and
results must pickle. The parent alone writes: ``keep(index, result)`` turns a result into the row
kept for it (writing first whatever else the job made, such as the evaluation's trace), and with
a parts folder the row is written as ``PARTS/job-NNNNN.json``, atomically (a temporary file
renamed). A part on disk is a finished job: a run stopped at any moment (``kill -9`` included)
keeps every finished job once, and a run of the same jobs into the same parts folder runs only
the missing ones (the caller makes sure a parts folder never holds another list of jobs: the
sweep by its identity file, the study by its stage's key). Rows are returned as read back from
their parts, so a resumed run's rows equal an uninterrupted run's, on any backend and worker
count.

Stopped by anything (a signal, a failed job, a closed generator), local workers are ended at once
(``hevmpc.interrupts.worker_pool``) and the work on a cluster is cancelled.
"""

from __future__ import annotations

import functools
import json
import os
import uuid
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import as_completed
from contextlib import closing
from pathlib import Path
from typing import Any, TypeVar

from hevmpc.errors import InputError
from hevmpc.interrupts import worker_pool

CLUSTER_EXTRA = "hevmpc[cluster]"
"""The install extra that brings dask.distributed."""
PART_PREFIX = "job-"
CONNECT_TIMEOUT = "20s"
"""How long to wait for a Dask scheduler."""

J = TypeVar("J")
R = TypeVar("R")
Row = dict[str, Any]


def require_distributed() -> None:
    """An ``InputError`` naming the install extra when dask.distributed is missing."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise InputError(f"a Dask cluster needs dask.distributed: pip install '{CLUSTER_EXTRA}'") from None


def write_atomic(target: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` a temporary file beside ``target``, then rename it to ``target``: a reader (or
    a run after a kill) sees the old file or the new one, never half of one."""
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def part_path(parts: Path, index: int) -> Path:
    """The part of job ``index`` in the parts folder ``parts``."""
    return parts / f"{PART_PREFIX}{index:05d}.json"


def remove_stale_parts(parts: Path) -> None:
    """Temporary files a killed run left in ``parts`` (never a finished part)."""
    for stale in parts.glob(".*.tmp-*"):
        stale.unlink(missing_ok=True)


def _write_text(path: Path, text: str) -> None:
    path.write_text(text + "\n")


def _local_results(
    run: Callable[[J], R], todo: Sequence[tuple[int, J]], workers: int
) -> Generator[tuple[int, R], None, None]:
    if workers <= 1:
        for index, job in todo:
            yield index, run(job)
        return
    with worker_pool(min(workers, len(todo))) as pool:
        futures = {pool.submit(run, job): index for index, job in todo}
        for future in as_completed(futures):
            yield futures[future], future.result()


def _dask_results(
    run: Callable[[J], R], todo: Sequence[tuple[int, J]], address: str, label: str
) -> Generator[tuple[int, R], None, None]:
    from distributed import Client
    from distributed import as_completed as dask_completed

    try:
        client = Client(address, timeout=CONNECT_TIMEOUT)
    except OSError as exc:
        raise InputError(f"Dask scheduler {address}: cannot connect ({exc})") from None
    token = uuid.uuid4().hex[:12]  # keys are the scheduler's, shared by every client of it
    futures = []
    try:
        futures = [
            client.submit(run, job, key=f"hevmpc-{label}-{token}-{index}", pure=False) for index, job in todo
        ]
        index_of = {f.key: index for f, (index, _) in zip(futures, todo, strict=True)}
        for future in dask_completed(futures):
            yield index_of[future.key], future.result()
    except BaseException:
        client.cancel(futures)  # the cluster stops working for a run that has stopped
        raise
    finally:
        client.close()


def job_results(
    run: Callable[[J], R],
    todo: Sequence[tuple[int, J]],
    *,
    workers: int = 1,
    scheduler: str | None = None,
    label: str = "jobs",
) -> Generator[tuple[int, R], None, None]:
    """``(index, run(job))`` for each ``(index, job)`` of ``todo``, as they finish: in this process
    (one worker), in ``workers`` local processes, or on the Dask scheduler at ``scheduler``. Close
    the generator (``contextlib.closing``) to stop the workers when the loop ends early."""
    if workers < 1:
        raise InputError(f"workers {workers}: must be at least 1")
    if not todo:
        return
    if scheduler:
        require_distributed()
        yield from _dask_results(run, todo, scheduler, label)
    else:
        yield from _local_results(run, todo, workers)


def run_jobs(
    run: Callable[[J], R],
    jobs: Sequence[J],
    *,
    keep: Callable[[int, R], Row],
    parts: Path | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    order: Callable[[J], Any] | None = None,
    progress: bool = False,
    label: str = "jobs",
    on_part: Callable[[int, dict[int, Row]], None] | None = None,
) -> list[Row]:
    """Every job's row, in job order: those already in ``parts`` read back, the others run.

    ``keep(index, result)`` runs in this process as each job finishes and returns its row (JSON
    values); with ``parts`` the row is written there before the next one is taken.
    ``order(job)`` sorts the jobs to start (heavy ones first keeps the workers busy to the end);
    ``on_part(index, rows)`` is called after each finished job with every row so far."""
    from hevmpc.progress import progress_bar

    if workers < 1:
        raise InputError(f"workers {workers}: must be at least 1")
    if scheduler:
        require_distributed()
    done: dict[int, Row] = {}
    if parts is not None:
        parts.mkdir(parents=True, exist_ok=True)
        remove_stale_parts(parts)
        for index in range(len(jobs)):
            if part_path(parts, index).is_file():
                done[index] = json.loads(part_path(parts, index).read_text())
    todo = [(i, job) for i, job in enumerate(jobs) if i not in done]
    if order is not None:
        todo.sort(key=lambda item: order(item[1]))
    results = job_results(run, todo, workers=workers, scheduler=scheduler, label=label)
    with (
        closing(results),  # whatever stops the loop ends the workers now
        progress_bar(len(todo), label=label, unit="jobs", per_minute=True, enabled=progress) as advance,
    ):
        for index, result in results:
            text = json.dumps(keep(index, result))
            if parts is not None:
                write_atomic(part_path(parts, index), functools.partial(_write_text, text=text))
            done[index] = json.loads(text)  # as a resumed run reads it back
            advance()
            if on_part is not None:
                on_part(index, done)
    return [done[i] for i in range(len(jobs))]
