"""The study's preview stage on a tiny case (issue 17): two short route drives (a trained and an
untrained one), the NMPC on each forecast with its DP reference, the forecasters fitted on the
trained drive, their RMSE by horizon step; the report gets the preview table and figure."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from importlib import resources

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.route.builtin import _builtin_set
from hevmpc.cycles.route.drives import DriveSet
from hevmpc.experiments.config import load_study
from hevmpc.experiments.pipeline import StageContext
from hevmpc.experiments.stages import DRIVES_DIR, study_stages
from hevmpc.reports.report import build_report

pytestmark = pytest.mark.slow  # some 20 s: six NMPC runs with their DP references

STEPS = 80
KINDS = ["constant", "markov", "nn"]


def _short(cycle: Cycle, steps: int) -> Cycle:
    short = Cycle.from_arrays(
        cycle.name, cycle.time_s[: steps + 1], cycle.speed_mps[: steps + 1], cycle.grade_pct[: steps + 1]
    )
    return replace(short, source=cycle.source, metadata=cycle.metadata)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The preview stage of a study of the NMPC alone, its drives and dp stages written by hand:
    the first trained and untrained built-in drive cut to ``STEPS`` steps, the shipped lambda."""
    full = _builtin_set()
    picked = [full.info.index(next(i for i in full.info if i["set"] == s)) for s in ("trained", "untrained")]
    drives = DriveSet(
        full.route,
        full.seed,
        [_short(full.drives[i], STEPS) for i in picked],
        [full.info[i] for i in picked],
        full.untrained_fraction,
        full.generator,
    )
    study = load_study()
    study = study.model_copy(
        update={
            "dp": study.dp.model_copy(update={"soc_points": 101, "split_points": 41}),
            "evaluate": study.evaluate.model_copy(update={"strategies": ["nmpc"], "standard_cycles": []}),
            "preview": study.preview.model_copy(update={"forecasters": KINDS, "nn_iterations": 20}),
        }
    )
    stages = [s for s in study_stages(study) if s.name == "preview"]
    assert stages and stages[0].depends == ("drives", "dp")
    root = tmp_path_factory.mktemp("study")
    drives.to_dir(root / "drives" / DRIVES_DIR)
    (root / "dp").mkdir()
    shutil.copyfile(
        str(resources.files("hevmpc.dp").joinpath("default_lambda.json")), root / "dp" / "lambda.json"
    )
    stage = root / "preview"
    stage.mkdir()
    ctx = StageContext(study, stage, {"drives": root / "drives", "dp": root / "dp"}, quiet=True, workers=1)
    summary = stages[0].run(ctx)
    return stage, summary, drives


def test_every_forecast_runs_the_nmpc_on_every_drive_against_its_dp(tiny_run):
    stage, summary, drives = tiny_run
    assert summary == {"runs": 2 * len(KINDS), "forecasters": KINDS}
    results = json.loads((stage / "results.json").read_text())
    assert [(r["cycle"], r["set"], r["preview"]) for r in results] == [
        (c.name, s, k) for c, s in zip(drives.drives, ("trained", "untrained"), strict=True) for k in KINDS
    ]
    for r in results:
        assert r["strategy"] == "nmpc" and r["label"] == f"nmpc preview {r['preview']}"
        # against the DP held to the run's final SOC (on 80 s and a coarse grid: no bound on it)
        assert r["dp_eq_fuel_kg"] > 0 and np.isfinite(r["vs_dp_eq_pct"])
        assert r["constraint_violations"] == 0
        assert r["preview_rmse_mps"][0] == 0.0  # element 0 is the current step, exact
        assert (stage / "traces" / r["trace"]).is_file()
    # the fitted kinds fitted on the trained drive, kept with the stage
    for kind in ("markov", "nn"):
        fitted = json.loads((stage / "predictors" / kind / "predictor.json").read_text())
        assert fitted["drives"] == [drives.trained[0].name] and fitted["route"] == drives.route.name
    assert not (stage / "predictors" / "constant").exists()
    rmse = json.loads((stage / "rmse.json").read_text())
    assert rmse["horizon"] == 10 and set(rmse["rmse_mps"]) == {"trained", "untrained"}
    for by_kind in rmse["rmse_mps"].values():
        assert list(by_kind) == KINDS
        for values in by_kind.values():
            assert len(values) == 10 and values[0] == 0.0 and np.all(np.isfinite(values))
    assert not (stage / ".work").exists()  # the scratch is gone once done


def test_the_report_has_the_preview_table_and_the_forecast_figure(tiny_run, tmp_path):
    stage, _, _ = tiny_run
    forecast = json.loads((stage / "results.json").read_text())
    perfect = [
        dict(r, variant="", label="nmpc", preview="perfect") for r in forecast if r["preview"] == "constant"
    ]
    index = build_report(
        tmp_path / "report",
        perfect,
        stage / "traces",
        preview_results=forecast,
        preview_rmse=json.loads((stage / "rmse.json").read_text()),
    )
    page = index.read_text()
    assert "Preview: the NMPC and the DNN on a forecast" in page and "Forecast quality" in page
    assert (tmp_path / "report" / "fig_forecast_rmse.png").stat().st_size > 0
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| trained | nmpc | markov | 1 |" in md and "fig_forecast_rmse.png" in md


@pytest.fixture(scope="module")
def forecast_trained_run(tmp_path_factory):
    """The preview stage of a DNN study on three short trained drives (quick training, a small
    collection; splitting by drive needs three), with the DNN also trained on the constant
    forecast's data."""
    from hevmpc.data.collect import CollectionConfig, collect
    from hevmpc.learn.train import train_policy

    full = _builtin_set()
    picked = [i for i, info in enumerate(full.info) if info["set"] == "trained"][:3]
    drives = DriveSet(
        full.route,
        full.seed,
        [_short(full.drives[i], STEPS) for i in picked],
        [full.info[i] for i in picked],
        0.0,
        full.generator,
    )
    study = load_study()
    study = study.model_copy(
        update={
            "dp": study.dp.model_copy(update={"soc_points": 101, "split_points": 41}),
            "collect": study.collect.model_copy(
                update={"soc0": [0.6], "min_samples": 1, "speed_scales": [], "soc_reset_steps": None}
            ),
            "train": study.train.model_copy(update={"quick": True}),
            "evaluate": study.evaluate.model_copy(update={"strategies": ["dnn"], "standard_cycles": []}),
            "preview": study.preview.model_copy(
                update={
                    "forecasters": ["constant"],
                    "drive_sets": ["trained"],
                    "dnn_trained_on": ["constant"],
                }
            ),
        }
    )
    root = tmp_path_factory.mktemp("study")
    drives.to_dir(root / "drives" / DRIVES_DIR)
    (root / "dp").mkdir()
    shutil.copyfile(
        str(resources.files("hevmpc.dp").joinpath("default_lambda.json")), root / "dp" / "lambda.json"
    )
    config = CollectionConfig(
        soc0=[0.6], min_samples=1, horizon=10, seed=1, lambda_file=str(root / "dp" / "lambda.json")
    )
    collect(drives.trained, config, root / "data")
    train_policy(root / "data", root / "train" / "policy", quick=True, seed=3, features="all", dagger=0)
    stage = root / "preview"
    stage.mkdir()
    inputs = {"drives": root / "drives", "dp": root / "dp", "train": root / "train"}
    preview = next(s for s in study_stages(study) if s.name == "preview")
    summary = preview.run(StageContext(study, stage, inputs, quiet=True, workers=1))
    return stage, summary


def test_the_dnn_trained_on_a_forecast_runs_on_it_beside_the_study_s(forecast_trained_run, tmp_path):
    stage, summary = forecast_trained_run
    assert summary["runs"] == 6
    results = json.loads((stage / "results.json").read_text())
    assert sorted({(r["strategy"], r["variant"], r["preview"]) for r in results}) == [
        ("dnn", "preview constant", "constant"),
        ("dnn", "preview constant trained on it", "constant"),
    ]
    assert all(r["constraint_violations"] == 0 for r in results)
    ours = json.loads((stage / "policies" / "constant" / "policy.json").read_text())
    assert ours["training_config"] is not None
    assert not (stage / ".work").exists()
    perfect = [
        dict(r, variant="", label="dnn", preview="perfect")
        for r in results
        if r["variant"] == "preview constant"
    ]
    build_report(tmp_path / "report", perfect, stage / "traces", preview_results=results)
    md = (tmp_path / "report" / "report.md").read_text()
    assert (
        "| trained | dnn | constant | 3 |" in md and "| trained | dnn | constant, trained on it | 3 |" in md
    )
