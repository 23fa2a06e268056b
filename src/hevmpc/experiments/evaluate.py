"""Evaluation: every strategy on every drive and standard cycle, through the one simulator.

Each (cycle, strategy) run is a job; jobs run in worker processes (strategies are built inside
the worker: CasADi solvers do not pickle). Every trace is kept as Parquet for the report's
figures; the summaries go to ``results.json``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hevmpc.cycles.cycle import Cycle
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate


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
    vehicle: str = "paper"
    """Built-in vehicle name or vehicle file (resolved in the worker)."""
    variant: str = ""
    """Empty for the study's own run of the strategy; else the ablation it belongs to (``N=1``,
    ``polynomial``, ``paper lambda``, ``seed 12``)."""
    model: str | None = None
    """NMPC prediction model (``polynomial`` or ``smooth``); None: the settings' default."""
    dp_grid: tuple[int, int] | None = None
    """(SOC points, split points) of the run's equal-final-SOC DP reference; None: no reference."""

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


def run_job(job: EvalJob) -> dict[str, Any]:
    """Simulate one job, add its DP reference if asked, write its trace (Parquet); its summary."""
    from hevmpc.vehicle.registry import resolve_vehicle

    vehicle = resolve_vehicle(job.vehicle)
    policy = make_policy(job.strategy, vehicle, **policy_options(job))
    trajectory = simulate(job.cycle, policy, soc0=job.soc0, horizon=job.horizon)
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
    name = f"{job.cycle.name}__{job.label.replace(' ', '_').replace('=', '')}.parquet"
    trajectory.to_dataframe().to_parquet(Path(job.trace_dir) / name, index=False)
    summary["trace"] = name
    return summary


def run_jobs(jobs: list[EvalJob], *, workers: int, progress: bool) -> list[dict[str, Any]]:
    """Run jobs in parallel; results in job order. Heavy jobs (dp, nmpc) are started first."""
    from hevmpc.progress import progress_iter

    weight = {"dp": 0, "nmpc": 1}
    order = sorted(range(len(jobs)), key=lambda i: weight.get(jobs[i].strategy, 2))
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    workers = max(1, min(workers, os.cpu_count() or 1, len(jobs)))
    if workers == 1:
        for i in progress_iter(order, total=len(jobs), label="evaluate", enabled=progress):
            results[i] = run_job(jobs[i])
    else:
        from concurrent.futures import as_completed

        from hevmpc.interrupts import worker_pool

        # an interrupt or a failed job ends the workers at once (a plain pool finishes its jobs)
        with worker_pool(workers) as pool:
            futures = {pool.submit(run_job, jobs[i]): i for i in order}
            for future in progress_iter(
                as_completed(futures), total=len(jobs), label="evaluate", enabled=progress
            ):
                results[futures[future]] = future.result()
    return [r for r in results if r is not None]


def write_results(path: Path, results: list[dict[str, Any]]) -> None:
    """Write the run summaries to ``path`` as indented JSON (the study's ``results.json``)."""
    path.write_text(json.dumps(results, indent=2) + "\n")
