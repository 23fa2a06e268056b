"""Evaluation: every strategy on every drive and standard cycle, through the one simulator.

Each (cycle, strategy) run is a job of ``hevmpc.jobs`` (the runner of ``hevmpc sweep``): in this
process, in local worker processes or on a Dask cluster (strategies are built inside the worker:
CasADi solvers do not pickle). A worker returns the run's summary and trace; this process writes
the trace (Parquet, for the report's figures) and then the summary as the job's part, so an
interrupted evaluation resumes with every finished run once. The summaries go to
``results.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hevmpc.cycles.cycle import Cycle
from hevmpc.policies import make_policy
from hevmpc.preview import PERFECT, make_forecaster
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

if TYPE_CHECKING:
    import pandas as pd

HEAVY_FIRST = {"dp": 0, "nmpc": 1}
"""Start order by strategy (others after): the long jobs first keep every worker busy to the end."""


@dataclass(frozen=True)
class EvalJob:
    """One evaluation run: a strategy on a cycle from an initial SOC, its inputs and its trace folder."""

    cycle: Cycle
    drive_set: str
    """``trained``, ``untrained`` or ``standard``."""
    strategy: str
    soc0: float
    horizon: int
    lambda_file: str | None
    policy_dir: str | None
    trace_dir: str
    """Where this process writes the run's trace (the worker returns it)."""
    vehicle: Vehicle | str = "paper"
    """The vehicle, or a built-in vehicle name or vehicle file (resolved in the worker)."""
    variant: str = ""
    """Empty for the study's own run of the strategy; else the ablation it belongs to (``N=1``,
    ``polynomial``, ``paper lambda``, ``seed 12``) or the forecast it runs on (``preview markov``)."""
    model: str | None = None
    """NMPC prediction model (``polynomial`` or ``smooth``); None: the settings' default."""
    dp_grid: tuple[int, int] | None = None
    """(SOC points, split points) of the run's equal-final-SOC DP reference; None: no reference."""
    preview: str = PERFECT
    """The preview's kind (``hevmpc.preview.PREVIEW_KINDS``): the cycle's true future or a forecast."""
    predictor: str | None = None
    """The predictor folder of a fitted kind (``markov``, ``nn``; read in the worker); None: the
    kind's default (``hevmpc.preview.make_forecaster``)."""

    @property
    def label(self) -> str:
        """The strategy with its ablation variant, if any (``nmpc N=1``): the run's name in the results."""
        return f"{self.strategy} {self.variant}" if self.variant else self.strategy


def policy_options(job: EvalJob) -> dict[str, object]:
    """The ``make_policy`` options of the job's strategy (dp, nmpc and dnn need some; the rest none)."""
    if job.strategy == "dp":
        return {"cycle": job.cycle, "soc0": job.soc0}
    if job.strategy == "nmpc":
        options: dict[str, object] = {"horizon": job.horizon, "lambda_file": job.lambda_file}
        if job.model is not None:
            from hevmpc.policies.nmpc_settings import default_nmpc_settings

            options["settings"] = default_nmpc_settings().model_copy(update={"model": job.model})
        return options
    if job.strategy == "dnn":
        return {"horizon": job.horizon, "policy_dir": job.policy_dir}
    return {}


@dataclass(frozen=True)
class EvalRun:
    """What a worker returns for a job: the run's summary and its trace."""

    summary: dict[str, Any]
    trace: pd.DataFrame


def trace_name(job: EvalJob) -> str:
    """The file name of the job's trace."""
    return f"{job.cycle.name}__{job.label.replace(' ', '_').replace('=', '')}.parquet"


def run_job(job: EvalJob) -> EvalRun:
    """Simulate one job and add its DP reference if asked: its summary and trace (nothing written,
    so that a worker on another machine needs no folder of this one's but its inputs)."""
    from hevmpc.vehicle.registry import resolve_vehicle

    vehicle = resolve_vehicle(job.vehicle) if isinstance(job.vehicle, str) else job.vehicle
    policy = make_policy(job.strategy, vehicle, **policy_options(job))
    forecaster = make_forecaster(job.preview, job.predictor)
    trajectory = simulate(
        job.cycle,
        policy,
        soc0=job.soc0,
        horizon=job.horizon,
        preview=PERFECT if forecaster is None else forecaster,
    )
    summary = trajectory.summary()
    if job.dp_grid is not None:
        from hevmpc.dp.reference import add_reference, dp_reference
        from hevmpc.dp.settings import default_dp_settings, with_overrides

        grid = with_overrides(default_dp_settings(), soc_points=job.dp_grid[0], split_points=job.dp_grid[1])
        reference = dp_reference(
            vehicle, job.cycle, trajectory.soc_initial, trajectory.soc_final, settings=grid
        )
        summary = add_reference(summary, reference)
    summary["set"] = job.drive_set
    summary["variant"] = job.variant
    summary["label"] = job.label
    summary["trace"] = trace_name(job)
    return EvalRun(summary, trajectory.to_dataframe())


def _keeper(jobs: list[EvalJob]) -> Callable[[int, EvalRun], dict[str, Any]]:
    """``keep`` of the runner: the trace written (atomically) before the summary becomes a part."""
    from hevmpc.jobs import write_atomic

    def keep(index: int, run: EvalRun) -> dict[str, Any]:
        target = Path(jobs[index].trace_dir) / run.summary["trace"]
        write_atomic(target, lambda p: run.trace.to_parquet(p, index=False))
        return run.summary

    return keep


def run_jobs(
    jobs: list[EvalJob],
    *,
    workers: int,
    progress: bool,
    scheduler: str | None = None,
    parts: Path | None = None,
) -> list[dict[str, Any]]:
    """Run the jobs (``workers`` local processes, or on the Dask scheduler at ``scheduler``); their
    summaries in job order. With ``parts``, each finished job is kept there and a rerun with the
    same jobs and folder runs only the missing ones. Heavy jobs (dp, nmpc) are started first."""
    from hevmpc.jobs import run_jobs as run_job_list

    return run_job_list(
        run_job,
        jobs,
        keep=_keeper(jobs),
        parts=parts,
        workers=workers,
        scheduler=scheduler,
        order=lambda job: HEAVY_FIRST.get(job.strategy, len(HEAVY_FIRST)),
        progress=progress,
        label="evaluate",
    )


def write_results(path: Path, results: list[dict[str, Any]]) -> None:
    """Write the run summaries to ``path`` as indented JSON (the study's ``results.json``)."""
    path.write_text(json.dumps(results, indent=2) + "\n")
