"""The stages of the paper's study, in order: drives -> DP and lambda -> NMPC data -> training ->
evaluation -> report. Each reads only its part of the configuration (see ``Stage.settings``)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hevmpc.experiments.config import StudyConfig
from hevmpc.experiments.pipeline import Stage, StageContext, code_version
from hevmpc.progress import progress_enabled
from hevmpc.vehicle.vehicle import Vehicle

if TYPE_CHECKING:
    from hevmpc.experiments.evaluate import EvalJob

DRIVES_DIR = "drives"


def study_vehicle(config: StudyConfig) -> Vehicle:
    """The study's vehicle (``vehicle`` key: a built-in name or a file)."""
    from hevmpc.vehicle.registry import resolve_vehicle

    return resolve_vehicle(config.vehicle)


def _vehicle_key(config: StudyConfig) -> str:
    """What a stage's key needs of the vehicle: its content, not its file name."""
    return study_vehicle(config).content_hash


AVERAGE_CSV = "average_trained.csv"
POLICY_DIR = "policy"
DATASET_DIR = "dataset"
DATASET_JSON = "dataset.json"


def _drives(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.route import average_profile, generate_drives, load_route
    from hevmpc.cycles.route.drives import FIGURE_FILE
    from hevmpc.cycles.route.figure import plot_drives

    c = ctx.config.drives
    drive_set = generate_drives(
        load_route(c.route),
        c.n_drives,
        c.seed,
        untrained_fraction=c.untrained_fraction,
        progress=progress_enabled(ctx.quiet),
    )
    drive_set.to_dir(ctx.out_dir / DRIVES_DIR)
    plot_drives(drive_set, ctx.out_dir / DRIVES_DIR / FIGURE_FILE)
    average = average_profile(drive_set.trained)
    average.to_csv(ctx.out_dir / AVERAGE_CSV)
    return {
        "drives": len(drive_set.drives),
        "trained": len(drive_set.trained),
        "untrained": len(drive_set.untrained),
        "average_distance_km": average.distance_km,
    }


def _dp(ctx: StageContext) -> dict[str, Any]:
    """The paper's DP on the averaged trained drive (its Fig. 3, the averaged-profile fits in
    ``lambda_<form>.json``) and the NMPC's ``lambda.json`` by ``lambda_method``."""
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.cycles.route import DriveSet
    from hevmpc.dp.settings import default_dp_settings, with_overrides
    from hevmpc.dp.study import costate_lambda, dp_study

    cycle = Cycle.from_csv(ctx.inputs["drives"] / AVERAGE_CSV, name="route-average")
    c = ctx.config.dp
    settings = with_overrides(
        default_dp_settings(),
        soc_points=c.soc_points,
        split_points=c.split_points,
        lambda_form=c.lambda_form,
        lambda_method="average_drive",
    )
    summary = dp_study(cycle, ctx.out_dir, vehicle=study_vehicle(ctx.config), settings=settings)
    if c.lambda_method == "costate":
        trained = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR).trained
        factor, table = costate_lambda(study_vehicle(ctx.config), trained, settings=settings)
        factor.to_json(ctx.out_dir / "lambda.json")
        (ctx.out_dir / "costates.json").write_text(json.dumps(table, indent=2) + "\n")
        summary["lambda"] = {
            "form": factor.form,
            "method": "costate",
            "lambda0": factor.lambda0,
            "kb": factor.kb,
            "ka": factor.ka,
            "soc_ref": factor.soc_ref,
            "residual_rms": factor.residual_rms,
        }
    return summary


def _collect(ctx: StageContext) -> dict[str, Any]:
    # collected in the stage's scratch, which an interrupted run keeps: the next run resumes there
    scratch = (ctx.work_dir or ctx.out_dir / ".work") / DATASET_DIR
    dataset = _collected(ctx, scratch)
    scratch.rename(ctx.out_dir / DATASET_DIR)
    return {"samples": dataset["samples"], "hash": dataset["hash"]}


def _collected(
    ctx: StageContext, folder: Path, preview: str = "perfect", predictor: str | None = None
) -> dict[str, Any]:
    """The study's NMPC dataset (``[collect]``) collected into ``folder`` (kept there if the run
    stops after it), the NMPC previewing ``preview``; its ``dataset.json``."""
    from hevmpc.cycles.route import DriveSet
    from hevmpc.data.collect import CollectionConfig, collect

    drives = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR).trained
    c = ctx.config.collect
    # the trained drives, and each again at the standard cycles' speeds (``[collect] speed_scales``):
    # never an evaluated drive
    config = CollectionConfig(
        soc0=c.soc0,
        min_samples=c.min_samples,
        horizon=ctx.config.nmpc.horizon,
        seed=c.seed,
        soc_range=c.soc_range,
        soc_reset_steps=c.soc_reset_steps,
        speed_scales=c.speed_scales,
        lambda_file=str(ctx.inputs["dp"] / "lambda.json"),
        preview=preview,
        predictor=predictor,
    )
    folder.parent.mkdir(parents=True, exist_ok=True)
    if (folder / DATASET_JSON).is_file():  # collected in full by a run that stopped after it
        dataset: dict[str, Any] = json.loads((folder / DATASET_JSON).read_text())
        return dataset
    return collect(
        drives,
        config,
        folder,
        vehicle=study_vehicle(ctx.config),
        workers=ctx.workers or c.workers,
        scheduler=ctx.scheduler,
        progress=progress_enabled(ctx.quiet),
    )


def _train(ctx: StageContext) -> dict[str, Any]:
    """The network by the structure search (``[train]``), and one more per ``[ablation] dnn_seeds``
    on the structure the search chose (``policy_seed<S>``; in full operation each network's), for
    the spread over seeds. With ``[train] choose_seed`` the best of them by its DAgger rollouts
    on the trained drives is the study's ``policy`` and the search's seed becomes a
    ``policy_seed<S>`` (``seed_choice`` in the summary)."""
    from hevmpc.learn.dagger import best_policy, closed_loop_figures
    from hevmpc.policies.neural_full import MODE_DIR

    scratch = ctx.work_dir or ctx.out_dir / ".work"
    data = ctx.inputs["collect"] / DATASET_DIR
    c = ctx.config.train
    policy = _trained(ctx, data, ctx.out_dir / POLICY_DIR, scratch)
    chosen = policy["hyperparameters"]["chosen_neurons"]
    mode = ctx.out_dir / POLICY_DIR / MODE_DIR / "policy.json"  # full operation: the mode network's own
    mode_hidden = f"mode_hidden = {json.loads(mode.read_text())['hidden_layers']}\n" if mode.exists() else ""
    metas = {c.seed: policy}
    for seed in ctx.config.ablation.dnn_seeds:
        structure = f"[structure]\ninitial_hidden = {list(chosen)}\nmax_growth = 0\n{mode_hidden}\n"
        metas[seed] = _trained(ctx, data, ctx.out_dir / f"{POLICY_DIR}_seed{seed}", scratch, seed, structure)
    best = c.seed
    choice: dict[str, Any] = {}
    if c.choose_seed:
        seeds = list(metas)
        best = seeds[best_policy([metas[s] for s in seeds])]
        choice["seed_choice"] = {
            "seed": best,
            "rule": "the most charge-sustaining DAgger rollouts on the trained drives, then the least gap",
            "figures": {str(s): closed_loop_figures(metas[s]) for s in seeds},
        }
        if best != c.seed:  # the chosen network becomes the study's policy, the search's a seed's
            _swap(ctx.out_dir, POLICY_DIR, f"{POLICY_DIR}_seed{best}", f"{POLICY_DIR}_seed{c.seed}")
    # the study's policy's figures, then the other seeds' validation errors
    policy = metas[best]
    summary: dict[str, Any] = {k: policy[k] for k in ("validation_error", "test_error") if k in policy}
    if "dagger" in policy:
        summary["dagger_fuel_gap_pct"] = [r["fuel_gap_pct"] for r in policy["dagger"]["per_round"]]
        summary["dagger_kept_round"] = policy["dagger"].get("kept_round")
    summary |= {f"validation_error_seed{s}": m.get("validation_error") for s, m in metas.items() if s != best}
    return summary | choice


def _swap(folder: Path, policy: str, chosen: str, former: str) -> None:
    """Rename ``policy`` (and its settings file) to ``former``, then ``chosen`` to ``policy``."""
    for suffix in ("", "_settings.toml"):
        (folder / f"{policy}{suffix}").rename(folder / f"{former}{suffix}")
        (folder / f"{chosen}{suffix}").rename(folder / f"{policy}{suffix}")


def policy_seeds(config: StudyConfig, train_dir: Path) -> list[int]:
    """The seeds of the study's ``policy_seed<S>`` networks in ``train_dir``: ``[ablation]
    dnn_seeds``, or with ``[train] choose_seed`` every seed but the chosen one's."""
    seeds = [config.train.seed, *config.ablation.dnn_seeds]
    return [s for s in dict.fromkeys(seeds) if (train_dir / f"{POLICY_DIR}_seed{s}").is_dir()]


def _trained(
    ctx: StageContext, data: Path, out: Path, scratch: Path, seed: int | None = None, structure: str = ""
) -> dict[str, Any]:
    """The study's network (``[train]``: the structure search or ``structure``'s settings, its
    inputs, detector and seed (or ``seed``); DAgger's ``dagger_rounds`` and ``dagger_keep`` and the
    mode network's ``mode_loss`` and ``mode_soc_gain``, else as default_train.toml sets them,
    rolling out on the trained drives, resumed from ``scratch``) trained on ``data`` into ``out``
    (its settings file beside it); the policy's metadata."""
    from hevmpc.learn.train import train_policy

    c = ctx.config.train
    seed = c.seed if seed is None else seed
    settings = out.parent / f"{out.name}_settings.toml"
    keep = "" if c.dagger_keep is None else f"[dagger]\nkeep = {json.dumps(c.dagger_keep)}\n"
    training = {"mode_loss": c.mode_loss, "mode_soc_gain": c.mode_soc_gain}
    given = "".join(f"{k} = {json.dumps(v)}\n" for k, v in training.items() if v is not None)
    loss = f"[training]\n{given}" if given else ""
    settings.write_text(f"{structure}{keep}{loss}[policy]\nood = {json.dumps(c.ood)}\n")
    return train_policy(
        data,
        out,
        config=settings,
        quick=c.quick,
        seed=seed,
        features=c.features,
        progress=progress_enabled(ctx.quiet),
        work_dir=scratch / f"dagger_seed{seed}",
        dagger=c.dagger_rounds,
        drives=ctx.inputs["drives"] / DRIVES_DIR,
        log=None if ctx.quiet else ctx.log,
    )


def _job_inputs(ctx: StageContext) -> dict[str, Any]:
    """What every evaluation job of the study shares: the initial SOC, the horizon, the NMPC's
    lambda, the DNN's policy, the vehicle and the DP reference's grid."""
    c = ctx.config.evaluate
    # absolute: a worker of a cluster has its own working folder (it reads the inputs from a file
    # system shared at the same path)
    dp_dir = ctx.inputs["dp"].resolve() if "dp" in ctx.inputs else None
    train_dir = ctx.inputs["train"].resolve() if "train" in ctx.inputs else None
    return {
        "soc0": c.soc0,
        "horizon": ctx.config.nmpc.horizon,
        "lambda_file": str(dp_dir / "lambda.json") if dp_dir else None,
        "policy_dir": str(train_dir / POLICY_DIR) if train_dir else None,
        "vehicle": study_vehicle(ctx.config),  # built here: a worker needs no vehicle file
        "dp_grid": (ctx.config.dp.soc_points, ctx.config.dp.split_points) if c.dp_reference else None,
    }


def _run_stored(ctx: StageContext, jobs: list[EvalJob], scratch: Path, traces: Path) -> list[dict[str, Any]]:
    """Run the jobs, each finished one kept in the scratch (``parts``; its trace in ``traces``):
    an interrupted run resumes there; the traces linked into the stage's ``traces``, the
    summaries written to its ``results.json``."""
    from hevmpc.experiments.evaluate import run_jobs, write_results

    results = run_jobs(
        jobs,
        workers=_workers(ctx),
        scheduler=ctx.scheduler,
        parts=scratch / "parts",
        progress=progress_enabled(ctx.quiet),
    )
    # linked, not moved: the scratch stays whole until the stage is in place (a kill in between
    # resumes with every trace)
    shutil.copytree(traces, ctx.out_dir / "traces", copy_function=os.link)
    if ctx.work_dir is None:
        shutil.rmtree(scratch)
    write_results(ctx.out_dir / "results.json", results)
    return results


def _traces_dir(scratch: Path) -> Path:
    traces = scratch / "traces"
    traces.mkdir(parents=True, exist_ok=True)
    for stale in traces.glob(".*.tmp-*"):  # a trace half-written by a killed run
        stale.unlink()
    return traces


def _evaluate(ctx: StageContext) -> dict[str, Any]:
    """Every strategy on every drive and standard cycle, the ablation variants beside them, each
    run with its equal-final-SOC DP reference."""
    from hevmpc.cycles.route import DriveSet
    from hevmpc.cycles.standard import standard_cycle
    from hevmpc.experiments.evaluate import EvalJob

    c = ctx.config.evaluate
    drive_set = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR)
    cycles = [(d, "trained") for d in drive_set.trained] + [(d, "untrained") for d in drive_set.untrained]
    cycles += [(standard_cycle(name), "standard") for name in c.standard_cycles]
    # finished runs (parts, traces) are kept in the stage's scratch: an interrupted run resumes there
    scratch = ctx.work_dir or ctx.out_dir / ".work"
    traces = _traces_dir(scratch)
    common = _job_inputs(ctx)
    dp_dir = ctx.inputs["dp"].resolve() if "dp" in ctx.inputs else None
    train_dir = ctx.inputs["train"].resolve() if "train" in ctx.inputs else None
    horizon = ctx.config.nmpc.horizon
    # (strategy, variant, overrides) of every run on every cycle
    runs: list[tuple[str, str, dict[str, Any]]] = [(strategy, "", {}) for strategy in c.strategies]
    a = ctx.config.ablation
    if "nmpc" in c.strategies:
        runs += [("nmpc", f"N={n}", {"horizon": n}) for n in a.nmpc_horizons if n != horizon]
        runs += [("nmpc", model, {"model": model}) for model in a.nmpc_models]
        if a.nmpc_paper_lambda and dp_dir:
            runs.append(("nmpc", "paper lambda", {"lambda_file": str(dp_dir / "lambda_quadratic.json")}))
    if "dnn" in c.strategies and train_dir:
        runs += [
            ("dnn", f"seed {seed}", {"policy_dir": str(train_dir / f"{POLICY_DIR}_seed{seed}")})
            for seed in policy_seeds(ctx.config, train_dir)
        ]
    jobs = []
    for cycle, drive_set_name in cycles:
        for strategy, variant, overrides in runs:
            job = {
                **common,
                "cycle": cycle,
                "drive_set": drive_set_name,
                "strategy": strategy,
                "trace_dir": str(traces),
                "variant": variant,
                **overrides,
            }
            jobs.append(EvalJob(**job))
    results = _run_stored(ctx, jobs, scratch, traces)
    return {"runs": len(results)}


PREVIEW_STRATEGIES = ("nmpc", "dnn")
"""The study's strategies that read a preview (the A-ECMS, the ECMS and the rule read none; the
DP knows the whole drive)."""
PREDICTORS_DIR = "predictors"
RMSE_JSON = "rmse.json"


def preview_strategies(config: StudyConfig) -> list[str]:
    """The strategies the preview stage runs on a forecast: the study's NMPC and DNN."""
    return [s for s in PREVIEW_STRATEGIES if s in config.evaluate.strategies]


FIT_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""The forecasters' fit (``hevmpc predict fit``) with its BLAS on one thread: the network's
full-batch products are small, and on the loaded 2-core machine two BLAS threads made 30
iterations on four drives take 22 s against 2.3 s on one."""


def _fitted_predictors(ctx: StageContext, scratch: Path) -> dict[str, str | None]:
    """Each ``[preview] forecasters`` kind's predictor folder: the fitted kinds fitted on the
    trained drives by ``hevmpc predict fit`` in a process of its own (``FIT_ENV``), kept in the
    scratch (a resumed stage does not fit them again); None for ``constant``."""
    import subprocess
    import sys

    from hevmpc.outputs import TMP_INFIX, remove_stale, replace_dir
    from hevmpc.preview.predictor import FITTED_KINDS, PREDICTOR_FILE

    c = ctx.config.preview
    drives = (ctx.inputs["drives"] / DRIVES_DIR).resolve()
    paths: dict[str, str | None] = {}
    for kind in c.forecasters:
        if kind not in FITTED_KINDS:
            paths[kind] = None
            continue
        folder = scratch / PREDICTORS_DIR / kind
        if not (folder / PREDICTOR_FILE).is_file():
            folder.parent.mkdir(parents=True, exist_ok=True)
            prefix = f".{kind}{TMP_INFIX}"
            remove_stale(folder.parent, prefix)  # one a killed run left
            tmp = folder.parent / f"{prefix}{os.getpid()}"
            command = [sys.executable, "-m", "hevmpc", "predict", "fit", "--kind", kind]
            command += ["--drives", str(drives), "--horizon", str(ctx.config.nmpc.horizon)]
            command += ["--iterations", str(c.nn_iterations), "--out", str(tmp), "--force"]
            done = subprocess.run(
                command, capture_output=True, text=True, env={**os.environ, **FIT_ENV}, check=False
            )
            if done.returncode != 0:
                raise RuntimeError(f"fitting the {kind} forecaster failed: {done.stderr.strip()}")
            replace_dir(tmp, folder)
        paths[kind] = str(folder.resolve())
    return paths


FORECAST_POLICIES_DIR = "policies"
"""The preview stage's networks trained on forecast data: ``policies/KIND`` (``[preview] dnn_trained_on``)."""


def _forecast_trained_policy(ctx: StageContext, scratch: Path, kind: str, predictor: str | None) -> Path:
    """The study's collection and training (``_collected``, ``_trained``, with the seed of the
    study's policy: ``[train] seed`` or the one ``choose_seed`` chose) again with the NMPC
    previewing the ``kind`` forecast: the network its deployment with that forecast would get.
    Both kept in the scratch (a resumed stage goes on from the dataset or the policy)."""
    out = scratch / FORECAST_POLICIES_DIR / kind
    if (out / "policy.json").is_file():
        return out
    data = scratch / f"{DATASET_DIR}_{kind}"
    if not ctx.quiet:
        ctx.log(f"preview: collecting with the {kind} forecast, then training the DNN on it")
    _collected(ctx, data, kind, predictor)
    out.parent.mkdir(parents=True, exist_ok=True)
    seed = None
    if "train" in ctx.inputs:
        meta = json.loads((ctx.inputs["train"] / POLICY_DIR / "policy.json").read_text())
        seed = int(meta["hyperparameters"]["seed"])
    _trained(ctx, data, out, scratch / f"training_{kind}", seed)
    return out


def _preview(ctx: StageContext) -> dict[str, Any]:
    """The study's NMPC and DNN on every drive of ``[preview] drive_sets`` with each ``[preview]``
    forecast, each run with its equal-final-SOC DP reference (``results.json``; the perfect
    preview's runs are the evaluate stage's), and the DNN trained on each ``[preview]
    dnn_trained_on`` forecast's data run with that forecast (``policies/KIND``); the fitted
    forecasters (``predictors/KIND``) and
    each forecast's speed RMSE by horizon step on the trained and untrained drives and the
    standard cycles (``rmse.json``)."""
    from hevmpc.cycles.route import DriveSet
    from hevmpc.cycles.standard import standard_cycle
    from hevmpc.experiments.evaluate import EvalJob
    from hevmpc.preview import make_forecaster, pooled_rmse_mps
    from hevmpc.reports.report import TRAINED_ON_FORECAST

    c = ctx.config.preview
    drive_set = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR)
    scratch = ctx.work_dir or ctx.out_dir / ".work"
    scratch.mkdir(parents=True, exist_ok=True)
    predictors = _fitted_predictors(ctx, scratch)
    horizon = ctx.config.nmpc.horizon
    sets = {
        "trained": drive_set.trained,
        "untrained": drive_set.untrained,
        "standard": [standard_cycle(name) for name in ctx.config.evaluate.standard_cycles],
    }
    rmse: dict[str, dict[str, list[float]]] = {}
    for name, cycles in sets.items():
        if cycles:
            rmse[name] = {}
            for kind in c.forecasters:
                forecaster = make_forecaster(kind, predictors[kind])
                assert forecaster is not None  # never perfect
                rmse[name][kind] = pooled_rmse_mps(forecaster, cycles, horizon)
    traces = _traces_dir(scratch)
    common = _job_inputs(ctx)
    runs = [(name, cycle) for name in c.drive_sets for cycle in sets[name]]

    def job(run: tuple[str, Any], strategy: str, kind: str, variant: str, inputs: dict[str, Any]) -> EvalJob:
        name, cycle = run
        return EvalJob(
            **inputs,
            cycle=cycle,
            drive_set=name,
            strategy=strategy,
            trace_dir=str(traces),
            variant=variant,
            preview=kind,
            predictor=predictors[kind],
        )

    strategies = preview_strategies(ctx.config)
    jobs = [job(r, s, k, f"preview {k}", common) for r in runs for s in strategies for k in c.forecasters]
    if "dnn" in strategies:
        for kind in c.dnn_trained_on:
            policy = str(_forecast_trained_policy(ctx, scratch, kind, predictors[kind]).resolve())
            variant = f"preview {kind} {TRAINED_ON_FORECAST}"
            jobs += [job(r, "dnn", kind, variant, {**common, "policy_dir": policy}) for r in runs]
    # kept with the stage (the scratch goes once it is done)
    for kept in (PREDICTORS_DIR, FORECAST_POLICIES_DIR):
        if (scratch / kept).is_dir():
            shutil.copytree(scratch / kept, ctx.out_dir / kept)
    results = _run_stored(ctx, jobs, scratch, traces)
    (ctx.out_dir / RMSE_JSON).write_text(json.dumps({"horizon": horizon, "rmse_mps": rmse}, indent=2) + "\n")
    return {"runs": len(results), "forecasters": list(c.forecasters)}


def _workers(ctx: StageContext) -> int:
    """The local worker processes of a stage's jobs: ``hevmpc run --workers``, else the study
    file's ``[collect] workers`` up to the machine's CPUs."""
    if ctx.workers is not None:
        return ctx.workers
    return max(1, min(ctx.config.collect.workers, os.cpu_count() or 1))


def _pil(ctx: StageContext) -> dict[str, Any]:
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.pil.run import run_pil

    c = ctx.config.pil
    full = resolve_cycle(c.cycle)
    n = min(c.steps, full.n_steps)
    cycle = Cycle.from_arrays(f"{full.name}-first-{n}s", full.time_s[: n + 1], full.speed_mps[: n + 1])
    strategies = [s for s in ("rule", "dnn", "nmpc") if s in ctx.config.evaluate.strategies]
    vehicle = study_vehicle(ctx.config)
    lam = None
    if "nmpc" in strategies and "dp" in ctx.inputs:  # the study's NMPC: its own lambda
        from hevmpc.dp.study import nmpc_lambda

        lam, _origin = nmpc_lambda(vehicle, ctx.inputs["dp"] / "lambda.json")
    report = run_pil(
        cycle,
        strategies,
        target=c.target,
        policy_dir=ctx.inputs["train"] / POLICY_DIR if "train" in ctx.inputs else None,
        count_steps=c.count_steps,
        vehicle=vehicle,
        nmpc_lambda=lam,
        output_dir=ctx.out_dir,
        progress=progress_enabled(ctx.quiet),
    )
    report.save(ctx.out_dir)
    return {"matches_host": report.to_json()["matches_host"]}


FRONT_POINTS = 9
"""Final SOCs at which the report's DP front is solved (the runs' own SOCs are added)."""
FRONT_MARGIN = 0.01
"""The front spans the runs' final SOCs widened by this much on each side."""


def _fronts(ctx: StageContext, results: list[dict[str, Any]]) -> dict[str, tuple[str, Any, Any]]:
    """The DP front (the DP to several final SOCs) of the first trained and untrained drive."""
    import numpy as np

    from hevmpc.cycles.route import DriveSet
    from hevmpc.dp.reference import dp_references
    from hevmpc.dp.settings import default_dp_settings, with_overrides

    vehicle = study_vehicle(ctx.config)
    battery = vehicle.params.battery
    grid = with_overrides(
        default_dp_settings(), soc_points=ctx.config.dp.soc_points, split_points=ctx.config.dp.split_points
    )
    drives = DriveSet.from_dir(ctx.inputs["drives"] / DRIVES_DIR)
    fronts = {}
    for drive_set, cycles in (("trained", drives.trained), ("untrained", drives.untrained)):
        if not cycles:
            continue
        cycle = cycles[0]
        runs = [r for r in results if r["cycle"] == cycle.name]
        if not runs:
            continue
        finals = [r["soc_final"] for r in runs]
        lo = max(battery.soc_lower, min(finals) - FRONT_MARGIN)
        hi = min(battery.soc_upper, max(finals) + FRONT_MARGIN)
        targets = sorted({*np.linspace(lo, hi, FRONT_POINTS).tolist(), *finals})
        refs = dp_references(vehicle, cycle, ctx.config.evaluate.soc0, targets, settings=grid)
        solved = [(t, r.fuel_kg) for t, r in zip(targets, refs, strict=True) if r is not None]
        if solved:
            fronts[drive_set] = (
                cycle.name,
                np.array([t for t, _ in solved]),
                np.array([f for _, f in solved]),
            )
    return fronts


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
    info: dict[str, Any] = {
        "code version": code_version(),
        "strategies": ", ".join(ctx.config.evaluate.strategies),
    }
    if "dp" in ctx.inputs and (ctx.inputs["dp"] / "lambda.json").exists():
        lam = json.loads((ctx.inputs["dp"] / "lambda.json").read_text())
        info["NMPC lambda"] = (
            f"{lam['form']}: lambda0 {lam['lambda0']:.1f} g/SOC, kb {lam['kb']:.0f}, ka {lam['ka']:.0f} "
            f"at SOC_ref {lam['soc_ref']} ({lam.get('source', {}).get('method', 'average_drive')})"
        )
    preview_results, preview_rmse = None, None
    if "preview" in ctx.inputs:
        preview_results = json.loads((ctx.inputs["preview"] / "results.json").read_text())
        preview_rmse = json.loads((ctx.inputs["preview"] / RMSE_JSON).read_text())
    index = build_report(
        ctx.out_dir / "report",
        results,
        evaluation / "traces",
        extra_figures=figures,
        policy=policy,
        pil=pil,
        run_info=info,
        fronts=_fronts(ctx, results),
        vehicle=study_vehicle(ctx.config),
        quick=ctx.config.budget == "quick",
        preview_results=preview_results,
        preview_rmse=preview_rmse,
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
                lambda c: {**c.dp.model_dump(), "vehicle": _vehicle_key(c)},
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
                lambda c: {
                    **c.collect.model_dump(exclude={"workers"}),
                    "horizon": c.nmpc.horizon,
                    "vehicle": _vehicle_key(c),
                },
                _collect,
                "NMPC data collection",
            )
        )
        stages.append(
            Stage(
                "train",
                ("collect", "drives"),
                lambda c: {**c.train.model_dump(), "dnn_seeds": c.ablation.dnn_seeds},
                _train,
                "network training",
            )
        )
        upstream.append("train")
    stages.append(
        Stage(
            "evaluate",
            tuple(upstream),
            lambda c: {
                **c.evaluate.model_dump(),
                "horizon": c.nmpc.horizon,
                "ablation": c.ablation.model_dump(),
                "vehicle": _vehicle_key(c),
            },
            _evaluate,
            "every strategy on every drive",
        )
    )
    report_inputs = ["evaluate", *upstream]
    if config.preview.forecasters and preview_strategies(config):
        stages.append(
            Stage(
                "preview",
                tuple(upstream),
                lambda c: {
                    **c.preview.model_dump(),
                    "strategies": preview_strategies(c),
                    "soc0": c.evaluate.soc0,
                    "dp_reference": c.evaluate.dp_reference,
                    "standard_cycles": c.evaluate.standard_cycles,
                    "horizon": c.nmpc.horizon,
                    "grid": [c.dp.soc_points, c.dp.split_points],
                    "vehicle": _vehicle_key(c),
                    # the forecast-trained networks are the study's collection and training again
                    **(
                        {"collect": c.collect.model_dump(exclude={"workers"}), "train": c.train.model_dump()}
                        if c.preview.dnn_trained_on
                        else {}
                    ),
                },
                _preview,
                "the NMPC and the DNN on a forecast preview",
            )
        )
        report_inputs.append("preview")
    if config.pil.enabled and strategies & {"rule", "dnn", "nmpc"}:
        pil_inputs = tuple(n for n in ("dp", "train") if n in upstream)
        stages.append(
            Stage(
                "pil",
                pil_inputs,
                lambda c: {
                    **c.pil.model_dump(),
                    "strategies": c.evaluate.strategies,
                    "vehicle": _vehicle_key(c),
                },
                _pil,
                f"processor-in-the-loop on {config.pil.target}",
            )
        )
        report_inputs.append("pil")
    stages.append(
        Stage(
            "report",
            tuple(report_inputs),
            lambda c: {
                "budget": c.budget,
                "vehicle": _vehicle_key(c),
                "soc0": c.evaluate.soc0,
                "grid": [c.dp.soc_points, c.dp.split_points],
            },
            _report,
            "tables and figures",
        )
    )
    return stages
