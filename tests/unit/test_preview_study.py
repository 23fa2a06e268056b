"""The study's preview setting and table (issue 17): ``[preview] forecasters`` is typed (an unknown
or doubled kind is refused naming the key), ships enabled, has a quick value; the report's table
sets each forecast beside the perfect preview on the same drive and the A-ECMS."""

from __future__ import annotations

from importlib import resources

import pytest

from hevmpc.errors import InputError
from hevmpc.experiments.config import load_study
from hevmpc.experiments.stages import preview_strategies, study_stages
from hevmpc.reports.report import forecast_rmse_table, preview_table


def _study_text(name: str = "default_study.toml") -> str:
    return resources.files("hevmpc.experiments").joinpath(name).read_text()


def test_both_shipped_studies_run_the_causal_forecasters():
    for name in ("default", "full_hybrid"):
        study = load_study(name)
        assert {"constant", "markov", "nn"} <= set(study.preview.forecasters)
        assert [s.name for s in study_stages(study)].index("preview") > 0
        assert preview_strategies(study) == ["nmpc", "dnn"]
        quick = study.quick_version()
        assert quick.preview.forecasters == study.quick.preview_forecasters
        assert quick.preview.nn_iterations == study.quick.preview_nn_iterations
        assert study.preview.drive_sets == ["trained", "untrained"]
        assert quick.preview.drive_sets == study.quick.preview_drive_sets


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ('["constant", "kalman"]', r"preview\.forecasters\.1: Input should be 'constant'"),
        ('["perfect"]', r"preview\.forecasters\.0"),  # the study's own runs are the perfect preview
        ('["markov", "markov"]', "markov listed twice"),
    ],
)
def test_a_bad_forecaster_is_refused_naming_the_key(tmp_path, value, match):
    text = _study_text().replace('forecasters = ["constant", "markov", "nn"]', f"forecasters = {value}", 1)
    assert f"forecasters = {value}" in text
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        load_study(path)


def test_the_forecast_trained_dnn_needs_its_forecaster_unless_there_is_no_preview(tmp_path):
    for name in ("default", "full_hybrid"):
        study = load_study(name)
        assert study.preview.dnn_trained_on == ["nn"] and study.quick_version().preview.dnn_trained_on == []
    text = _study_text().replace('dnn_trained_on = ["nn"]', 'dnn_trained_on = ["decay"]', 1)
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=r"preview: .*dnn_trained_on: decay not among the forecasters"):
        load_study(path)
    # no forecasters: no preview stage, the forecast-trained network is not asked for
    path.write_text(
        _study_text().replace('forecasters = ["constant", "markov", "nn"]', "forecasters = []", 1)
    )
    study = load_study(path)
    assert "preview" not in [s.name for s in study_stages(study)]


def test_a_bad_drive_set_is_refused_naming_the_key(tmp_path):
    text = _study_text().replace('drive_sets = ["trained", "untrained"]', 'drive_sets = ["standard"]')
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=r"preview\.drive_sets\.0: Input should be 'trained' or 'untrained'"):
        load_study(path)


def test_no_forecaster_or_no_previewing_strategy_means_no_preview_stage(tmp_path):
    study = load_study()
    none = study.model_copy(update={"preview": study.preview.model_copy(update={"forecasters": []})})
    assert "preview" not in [s.name for s in study_stages(none)]
    rule_only = study.model_copy(
        update={"evaluate": study.evaluate.model_copy(update={"strategies": ["rule", "aecms"]})}
    )
    assert "preview" not in [s.name for s in study_stages(rule_only)]


def _run(drive_set, cycle, strategy, gap, *, preview="perfect", cs=True, soc=0.6, fallbacks=0):
    label = strategy if preview == "perfect" else f"{strategy} preview {preview}"
    return {
        "set": drive_set,
        "cycle": cycle,
        "strategy": strategy,
        "label": label,
        "variant": "" if preview == "perfect" else f"preview {preview}",
        "preview": preview,
        "vs_dp_eq_pct": gap,
        "charge_sustaining": cs,
        "soc_final": soc,
        "constraint_violations": 0,
        "fallbacks": fallbacks,
        "fuel_kg": 0.4,
    }


def test_the_preview_table_sets_each_forecast_beside_the_perfect_preview_and_the_aecms():
    results = [
        _run("trained", "a", "nmpc", 0.10),
        _run("trained", "b", "nmpc", 0.20),
        _run("trained", "a", "aecms", 0.15),
        _run("trained", "b", "aecms", 0.25),
        _run("untrained", "c", "nmpc", 0.30),
        _run("untrained", "c", "nmpc", 5.0) | {"variant": "N=1", "label": "nmpc N=1"},  # an ablation
        _run("standard", "udds", "nmpc", 0.4),
    ]
    forecast = [
        _run("trained", "a", "nmpc", 0.40, preview="markov", cs=False),
        _run("trained", "b", "nmpc", 0.30, preview="markov", fallbacks=2),
        _run("trained", "a", "nmpc", 0.50, preview="constant"),
        _run("trained", "b", "nmpc", 0.70, preview="constant"),
        _run("untrained", "c", "nmpc", 0.35, preview="markov"),
        _run("untrained", "c", "nmpc", 0.90, preview="constant"),
    ]
    rmse = {"horizon": 3, "rmse_mps": {"trained": {"markov": [0.0, 0.3, 0.8], "constant": [0.0, 0.5, 1.2]}}}
    table = preview_table(results, forecast, rmse)
    assert table is not None
    assert table.header[:3] == ["set", "strategy", "preview"] and table.header[-1] == "speed RMSE m/s (j=2)"
    rows = {(r[0], r[1], r[2]): r[3:] for r in table.rows}
    assert [(r[0], r[1], r[2]) for r in table.rows] == [
        ("trained", "nmpc", "perfect"),
        ("trained", "nmpc", "markov"),
        ("trained", "nmpc", "constant"),
        ("trained", "aecms", "none (reads no preview)"),
        ("untrained", "nmpc", "perfect"),
        ("untrained", "nmpc", "markov"),
        ("untrained", "nmpc", "constant"),
    ]  # the standard cycles have no forecast runs, the untrained set no A-ECMS run
    header = table.header[3:]
    markov = dict(zip(header, rows[("trained", "nmpc", "markov")], strict=True))
    # runs, mean gap, mean and max of (forecast - perfect) on the same drive: (0.3, 0.1)
    assert markov["runs"] == 2 and markov["vs DP eq. % (mean)"] == "+0.350"
    assert markov["vs perfect, pp (mean)"] == "+0.200" and markov["vs perfect, pp (max)"] == "+0.300"
    assert markov["J1711 CS"] == "1/2" and markov["fallbacks"] == 2
    assert markov["speed RMSE m/s (j=2)"] == "0.80"
    perfect = dict(zip(header, rows[("untrained", "nmpc", "perfect")], strict=True))
    assert perfect["runs"] == 1 and perfect["vs perfect, pp (mean)"] == "+0.000"  # the ablation left out
    assert rows[("untrained", "nmpc", "constant")][2] == "+0.600"
    assert rows[("untrained", "nmpc", "markov")][-1] == "-"  # no RMSE of that set
    aecms = dict(zip(header, rows[("trained", "aecms", "none (reads no preview)")], strict=True))
    assert aecms["vs DP eq. % (mean)"] == "+0.200" and aecms["vs perfect, pp (mean)"] == "-"
    assert "| trained | nmpc | markov | 2 |" in table.markdown()
    assert preview_table(results, []) is None


def test_the_forecast_rmse_table_has_one_column_a_horizon_step():
    rmse = {
        "horizon": 4,
        "rmse_mps": {"trained": {"nn": [0.0, 0.1, 0.2, 0.3]}, "untrained": {"nn": [0, 1, 2, 3]}},
    }
    table = forecast_rmse_table(rmse)
    assert table.header == ["set", "forecaster", "j=1", "j=2", "j=3"]
    assert table.rows == [
        ["trained", "nn", "0.10", "0.20", "0.30"],
        ["untrained", "nn", "1.00", "2.00", "3.00"],
    ]
