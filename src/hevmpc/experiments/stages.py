"""The stages of the paper's study, in order: drives -> DP and lambda -> NMPC data -> training ->
evaluation -> report. Each reads only its part of the configuration (see ``Stage.settings``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hevmpc.experiments.config import StudyConfig
from hevmpc.experiments.pipeline import Stage, StageContext, code_version
from hevmpc.progress import progress_enabled

DRIVES_DIR = "drives"
AVERAGE_CSV = "average_trained.csv"
POLICY_DIR = "policy"
DATASET_DIR = "dataset"


def _drives(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.route import average_profile, generate_drives, load_route

    c = ctx.config.drives
    drive_set = generate_drives(
        load_route(c.route),
        c.n_drives,
        c.seed,
        untrained_fraction=c.untrained_fraction,
        progress=progress_enabled(ctx.quiet),
    )
    drive_set.to_dir(ctx.out_dir / DRIVES_DIR)
    average = average_profile(drive_set.trained)
    average.to_csv(ctx.out_dir / AVERAGE_CSV)
    return {
        "drives": len(drive_set.drives),
        "trained": len(drive_set.trained),
        "untrained": len(drive_set.untrained),
        "average_distance_km": average.distance_km,
    }


def _dp(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.dp.study import dp_study

    cycle = Cycle.from_csv(ctx.inputs["drives"] / AVERAGE_CSV, name="route-average")
    c = ctx.config.dp
    return dp_study(
        cycle, ctx.out_dir, soc_points=c.soc_points, split_points=c.split_points, form=c.lambda_form
    )


def _collect(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.route import DriveSet
    from hevmpc.data.collect import CollectionConfig, collect

    drives = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR).trained
    c = ctx.config.collect
    config = CollectionConfig(
        soc0=c.soc0,
        min_samples=c.min_samples,
        horizon=ctx.config.nmpc.horizon,
        seed=c.seed,
        lambda_file=str(ctx.inputs["dp"] / "lambda.json"),
    )
    dataset = collect(
        drives, config, ctx.out_dir / DATASET_DIR, workers=c.workers, progress=progress_enabled(ctx.quiet)
    )
    return {"samples": dataset["samples"], "hash": dataset["hash"]}


def _train(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.learn.train import train_policy

    c = ctx.config.train
    overrides = ctx.out_dir / "train_overrides.toml"
    overrides.write_text(f'[inputs]\nfeatures = "{c.features}"\n')
    policy = train_policy(
        ctx.inputs["collect"] / DATASET_DIR,
        ctx.out_dir / POLICY_DIR,
        config=overrides,
        quick=c.quick,
        seed=c.seed,
        progress=progress_enabled(ctx.quiet),
    )
    return {k: policy[k] for k in ("validation_error", "test_error") if k in policy}


def _evaluate(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.route import DriveSet
    from hevmpc.cycles.standard import standard_cycle
    from hevmpc.experiments.evaluate import EvalJob, run_jobs, write_results

    c = ctx.config.evaluate
    drive_set = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR)
    cycles = [(d, "trained") for d in drive_set.trained] + [(d, "untrained") for d in drive_set.untrained]
    cycles += [(standard_cycle(name), "standard") for name in c.standard_cycles]
    traces = ctx.out_dir / "traces"
    traces.mkdir()
    lambda_file = ctx.inputs["dp"] / "lambda.json" if "dp" in ctx.inputs else None
    policy_dir = ctx.inputs["train"] / POLICY_DIR if "train" in ctx.inputs else None
    jobs = [
        EvalJob(
            cycle=cycle,
            drive_set=drive_set_name,
            strategy=strategy,
            soc0=c.soc0,
            horizon=ctx.config.nmpc.horizon,
            lambda_file=str(lambda_file) if lambda_file else None,
            policy_dir=str(policy_dir) if policy_dir else None,
            trace_dir=str(traces),
        )
        for cycle, drive_set_name in cycles
        for strategy in c.strategies
    ]
    results = run_jobs(jobs, workers=ctx.config.collect.workers, progress=progress_enabled(ctx.quiet))
    write_results(ctx.out_dir / "results.json", results)
    return {"runs": len(results)}


def _pil(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.pil.run import run_pil

    c = ctx.config.pil
    full = resolve_cycle(c.cycle)
    n = min(c.steps, full.n_steps)
    cycle = Cycle.from_arrays(f"{full.name}-first-{n}s", full.time_s[: n + 1], full.speed_mps[: n + 1])
    strategies = [s for s in ("rule", "dnn", "nmpc") if s in ctx.config.evaluate.strategies]
    report = run_pil(
        cycle,
        strategies,
        target=c.target,
        policy_dir=ctx.inputs["train"] / POLICY_DIR if "train" in ctx.inputs else None,
        count_steps=c.count_steps,
        output_dir=ctx.out_dir,
        progress=progress_enabled(ctx.quiet),
    )
    report.save(ctx.out_dir)
    return {"matches_host": report.to_json()["matches_host"]}


def _report(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.reports.report import build_report

    evaluation = ctx.inputs["evaluate"]
    results = json.loads((evaluation / "results.json").read_text())
    figures: list[Path] = sorted((ctx.inputs["drives"] / DRIVES_DIR).glob("*.png"))
    if "dp" in ctx.inputs:
        figures += sorted(ctx.inputs["dp"].glob("*.png"))
    policy = None
    if "train" in ctx.inputs:
        figures += sorted((ctx.inputs["train"] / POLICY_DIR).glob("*.png"))
        policy = json.loads((ctx.inputs["train"] / POLICY_DIR / "policy.json").read_text())
    pil = json.loads((ctx.inputs["pil"] / "pil.json").read_text()) if "pil" in ctx.inputs else None
    index = build_report(
        ctx.out_dir / "report",
        results,
        evaluation / "traces",
        extra_figures=figures,
        policy=policy,
        pil=pil,
        run_info={"code version": code_version(), "strategies": ", ".join(ctx.config.evaluate.strategies)},
    )
    return {"index": str(index.relative_to(ctx.out_dir))}


def study_stages(config: StudyConfig) -> list[Stage]:
    """The stages the configured strategies need, in dependency order."""
    strategies = set(config.evaluate.strategies)
    stages = [Stage("drives", (), lambda c: c.drives.model_dump(), _drives, "route drives with SUMO")]
    upstream = ["drives"]
    if strategies & {"nmpc", "dnn"}:
        stages.append(
            Stage(
                "dp",
                ("drives",),
                lambda c: c.dp.model_dump(),
                _dp,
                "DP on the average trained drive, lambda fit",
            )
        )
        upstream.append("dp")
    if "dnn" in strategies:
        stages.append(
            Stage(
                "collect",
                ("drives", "dp"),
                lambda c: {**c.collect.model_dump(exclude={"workers"}), "horizon": c.nmpc.horizon},
                _collect,
                "NMPC data collection",
            )
        )
        stages.append(
            Stage("train", ("collect",), lambda c: c.train.model_dump(), _train, "network training")
        )
        upstream.append("train")
    stages.append(
        Stage(
            "evaluate",
            tuple(upstream),
            lambda c: {**c.evaluate.model_dump(), "horizon": c.nmpc.horizon},
            _evaluate,
            "every strategy on every drive",
        )
    )
    report_inputs = ["evaluate", *upstream]
    if config.pil.enabled and strategies & {"rule", "dnn", "nmpc"}:
        pil_inputs = ("train",) if "dnn" in strategies else ()
        stages.append(
            Stage(
                "pil",
                pil_inputs,
                lambda c: {**c.pil.model_dump(), "strategies": c.evaluate.strategies},
                _pil,
                f"processor-in-the-loop on {config.pil.target}",
            )
        )
        report_inputs.append("pil")
    stages.append(Stage("report", tuple(report_inputs), lambda c: {}, _report, "tables and figures"))
    return stages
