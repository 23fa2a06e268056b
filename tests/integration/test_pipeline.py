"""The paper's study end to end on the --quick budget: every stage, table and figure."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "run"
    r = subprocess.run(
        [sys.executable, "-m", "hevmpc.cli", "run", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return out, r.stdout


def test_every_stage_ran_and_the_report_is_there(quick_run):
    out, stdout = quick_run
    stages = sorted(p.name for p in (out / "stages").iterdir())
    assert stages == ["collect", "dp", "drives", "evaluate", "pil", "preview", "report", "train"]
    index = out / "report" / "index.html"
    assert f"report: {index}" in stdout
    page = index.read_text()
    for title in (
        "Table I",
        "Table II",
        "Table III",
        "Headline",
        "Beside the paper",
        "PIL cortex-a9",
        "p99",
        "Preview: the NMPC and the DNN on a forecast",
        "Forecast quality",
    ):
        assert title in page
    assert "QUICK RUN" in page  # a --quick report says so
    assert page.index("Headline") < page.index("Table I")  # results before hyper-parameters
    assert "<img src='data:image/png;base64," in page  # self-contained
    report = out / "report"
    for figure in (
        "drives.png",
        "costtogo.png",
        "lambda.png",
        "fig_drive_trained.png",
        "fig_drive_untrained.png",
        "fig_engine_points_trained.png",
        "fig_fuel_rate_boxplot.png",
        "fig_fuel_vs_soc_trained.png",
        "fig_forecast_rmse.png",
    ):
        assert (report / figure).exists(), figure
    assert (report / "report.md").exists()


def test_results_cover_every_strategy_and_set(quick_run):
    out, _ = quick_run
    results = json.loads((out / "stages" / "evaluate" / "results.json").read_text())
    assert {r["strategy"] for r in results} == {"rule", "ecms", "aecms", "nmpc", "dnn", "dp"}
    assert {r["set"] for r in results} == {"trained", "untrained", "standard"}
    assert not any(r["variant"] for r in results)  # --quick runs no ablations
    for r in results:
        # against the DP held to the run's own final SOC, on the quick run's coarse 101 x 41 grid
        assert r["vs_dp_eq_pct"] is not None, (r["cycle"], r["strategy"])
        assert r["vs_dp_eq_pct"] >= -0.2, (r["cycle"], r["strategy"], r["vs_dp_eq_pct"])
        assert {"nec_pct", "charge_sustaining", "dp_eq_fuel_kg"} <= set(r)
        assert r["constraint_violations"] == 0, (r["cycle"], r["strategy"])
    # the NMPC and the DNN again on each forecast of [quick] preview_forecasters, on the drives
    # of [quick] preview_drive_sets (the untrained ones)
    preview = json.loads((out / "stages" / "preview" / "results.json").read_text())
    kinds = ["constant", "markov", "nn"]
    drives = sorted({r["cycle"] for r in results if r["set"] == "untrained"})
    assert drives
    assert sorted((r["cycle"], r["strategy"], r["preview"]) for r in preview) == sorted(
        (d, s, k) for d in drives for s in ("nmpc", "dnn") for k in kinds
    )
    for r in preview:
        assert r["vs_dp_eq_pct"] >= -0.2, (r["cycle"], r["label"], r["vs_dp_eq_pct"])
        assert r["constraint_violations"] == 0, (r["cycle"], r["label"])
    pil = json.loads((out / "stages" / "pil" / "pil.json").read_text())
    assert pil["target"] == "cortex-a9" and pil["matches_host"] is True
    assert set(pil["strategies"]) == {"rule", "dnn", "nmpc"}
    # the study's NMPC on the target: the study's own lambda (the dp stage's), not a default one
    assert pil["strategies"]["nmpc"]["controller"]["lambda_origin"] == "given"


def test_rerun_reuses_every_stage(quick_run):
    out, _ = quick_run
    r = subprocess.run(
        [sys.executable, "-m", "hevmpc.cli", "run", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("up to date") == 8
