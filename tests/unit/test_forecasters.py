"""Forecasters of the preview (SPEC "Preview"): the perfect preview is today's exactly, every
forecast is causal and well shaped, the chain is a proper one, sampling is seeded, a bad
predictor is refused in one line, and an NMPC on a forecast keeps the constraints."""

from __future__ import annotations

import json

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.cli import main
from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.policies.base import PREVIEW_FIELDS, Decision, Observation, Policy
from hevmpc.preview import (
    ConstantForecaster,
    DecayForecaster,
    MarkovForecaster,
    NeuralForecaster,
    fit_markov,
    fit_neural,
    forecast_drive,
    forecast_preview,
    load_predictor,
    make_forecaster,
    shipped_predictor,
)
from hevmpc.preview.predictor import PREDICTOR_FILE, predictor_data
from hevmpc.sim.simulator import preview_windows, simulate

HORIZON = 6


class Recorder(Policy):
    """Records every preview it is shown; always the engine alone."""

    name = "recorder"

    def __init__(self, vehicle, horizon: int) -> None:
        super().__init__(vehicle)
        self._horizon = horizon
        self.seen: list[dict[str, np.ndarray]] = []

    @property
    def preview_steps(self) -> int:
        return self._horizon

    def reset(self) -> None:
        self.seen = []

    def decide(self, obs: Observation) -> Decision:
        self.seen.append({name: np.array(getattr(obs.preview, name)) for name in PREVIEW_FIELDS})
        return Decision(1.0)


def forecasters() -> list:
    return [
        ConstantForecaster(),
        DecayForecaster(),
        shipped_predictor(),
        shipped_predictor(sample=True, seed=3),
        make_forecaster("nn"),
    ]


def ids(forecaster) -> str:
    return f"{forecaster.kind}-{getattr(forecaster, 'sample', '')}"


def test_perfect_is_todays_preview_exactly(vehicle):
    cycle = urban_cycle(150)
    windows = preview_windows(vehicle.demand(cycle), HORIZON)
    for preview in ("perfect", None):
        policy = Recorder(vehicle, HORIZON)
        trajectory = simulate(cycle, policy) if preview is None else simulate(cycle, policy, preview=preview)
        assert trajectory.summary()["preview"] == "perfect"
        assert "preview_rmse_mps" not in trajectory.summary()
        for k, seen in enumerate(policy.seen):
            for name in PREVIEW_FIELDS:
                assert np.array_equal(seen[name], windows[name][k]), (k, name)


@pytest.mark.parametrize("forecaster", forecasters(), ids=ids)
def test_forecast_shape_element_zero_and_summary(vehicle, forecaster):
    cycle = urban_cycle(150)
    speed, accel = forecast_drive(forecaster, cycle, HORIZON)
    assert speed.shape == accel.shape == (cycle.n_steps, HORIZON)
    assert np.isfinite(speed).all() and (speed >= 0).all()
    # element 0 is the step the driver now demands: exact
    assert np.array_equal(speed[:, 0], cycle.mean_speed_mps)
    assert np.array_equal(accel[:, 0], cycle.accel_mps2)
    forecast = forecast_preview(vehicle, cycle, forecaster, HORIZON, PREVIEW_FIELDS)
    windows = preview_windows(vehicle.demand(cycle), HORIZON)
    for name in PREVIEW_FIELDS:
        assert forecast.windows[name].shape == (cycle.n_steps, HORIZON)
        assert np.array_equal(forecast.windows[name][:, 0], windows[name][:, 0]), name
    policy = Recorder(vehicle, HORIZON)
    summary = simulate(cycle, policy, preview=forecaster).summary()
    assert summary["preview"] == forecaster.kind
    rmse = summary["preview_rmse_mps"]
    assert len(rmse) == HORIZON and rmse[0] == 0.0 and rmse[-1] > 0.0
    assert np.array_equal(policy.seen[40]["speed_mps"], forecast.windows["speed_mps"][40])


@pytest.mark.parametrize("forecaster", forecasters(), ids=ids)
def test_forecast_is_causal(forecaster):
    base = urban_cycle(150)
    cut = 80  # samples 0 .. cut agree, the future after differs
    changed_speed = base.speed_mps.copy()
    changed_speed[cut + 1 :] = np.minimum(changed_speed[cut + 1 :] * 0.5 + 1.0, 14.0)
    changed = Cycle.from_arrays("changed", base.time_s, changed_speed)
    a, _ = forecast_drive(forecaster, base, HORIZON)
    b, _ = forecast_drive(forecaster, changed, HORIZON)
    assert np.array_equal(a[:cut], b[:cut])  # row k reads samples 0 .. k+1
    assert not np.array_equal(a, b)


def test_markov_rows_sum_to_one():
    chain = shipped_predictor().chain
    p = chain.transition
    assert (p >= 0).all()
    np.testing.assert_allclose(p.sum(axis=2), 1.0, rtol=0, atol=1e-12)
    fitted = fit_markov([urban_cycle(300)])  # most states unvisited: the prior keeps rows proper
    np.testing.assert_allclose(fitted.transition.sum(axis=2), 1.0, rtol=0, atol=1e-12)
    assert np.isfinite(fitted.mean_next_accel).all()


def test_seeded_sampling_is_reproducible():
    cycle = urban_cycle(150)
    first, _ = forecast_drive(shipped_predictor(sample=True, seed=7), cycle, HORIZON)
    again, _ = forecast_drive(shipped_predictor(sample=True, seed=7), cycle, HORIZON)
    other, _ = forecast_drive(shipped_predictor(sample=True, seed=8), cycle, HORIZON)
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)
    forecaster = shipped_predictor(sample=True, seed=7)
    forecast_drive(forecaster, cycle, HORIZON)
    repeat, _ = forecast_drive(forecaster, cycle, HORIZON)  # reset re-seeds
    assert np.array_equal(first, repeat)


def test_nn_reads_the_route_position_and_round_trips(tmp_path):
    drives = [urban_cycle(150, 10.0, name="a"), urban_cycle(150, 14.0, name="b")]
    fitted = fit_neural(drives, HORIZON, route="somewhere", iterations=30)
    samples = drives[0].speed_mps[:50]
    on_route = fitted.forecast(samples, HORIZON, 1.0, 400.0)
    elsewhere = fitted.forecast(samples, HORIZON, 1.0, 900.0)
    assert not np.array_equal(on_route[0], elsewhere[0])
    (tmp_path / PREDICTOR_FILE).write_text(json.dumps(predictor_data(fitted)))
    loaded = load_predictor(tmp_path)
    assert isinstance(loaded, NeuralForecaster) and loaded.route == "somewhere"
    np.testing.assert_allclose(loaded.forecast(samples, HORIZON, 1.0, 400.0)[0], on_route[0], atol=1e-5)
    longer = loaded.forecast(samples, HORIZON + 4, 1.0, None)[0]
    assert longer.shape == (HORIZON + 4,)


def test_predictor_round_trip(tmp_path):
    forecaster = MarkovForecaster(fit_markov([urban_cycle(300)], route="somewhere"))
    (tmp_path / PREDICTOR_FILE).write_text(json.dumps(predictor_data(forecaster)))
    loaded = load_predictor(tmp_path)
    assert isinstance(loaded, MarkovForecaster)
    assert np.array_equal(loaded.chain.counts, forecaster.chain.counts)
    assert loaded.route == "somewhere" and loaded.sample_time_s == 1.0


def _one_line(exc: pytest.ExceptionInfo[InputError]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("not json", "cannot read predictor"),
        ('{"format": "other"}', "not a predictor"),
        ('{"format": "hevmpc-predictor-1", "kind": "markov", "sample_time_s": 1.0}', "malformed predictor"),
        ('{"format": "hevmpc-predictor-1", "kind": "rnn", "sample_time_s": 1.0}', "kind 'rnn'"),
    ],
)
def test_bad_predictor_file_is_refused_in_one_line(tmp_path, text, match):
    (tmp_path / PREDICTOR_FILE).write_text(text)
    with pytest.raises(InputError, match=match) as exc:
        load_predictor(tmp_path)
    _one_line(exc)


def test_predictor_of_another_sample_time_or_route_is_refused(tmp_path, vehicle):
    data = predictor_data(shipped_predictor())
    data["sample_time_s"] = 0.5
    (tmp_path / PREDICTOR_FILE).write_text(json.dumps(data))
    forecaster = make_forecaster("markov", tmp_path)
    with pytest.raises(InputError, match=r"sample time of 0\.5 s") as exc:
        simulate(urban_cycle(150), Recorder(vehicle, HORIZON), preview=forecaster)
    _one_line(exc)
    other_route = Cycle.from_arrays(
        "elsewhere",
        urban_cycle(150).time_s,
        urban_cycle(150).speed_mps,
        source="SUMO drive of route other (seed 1)",
    )
    with pytest.raises(InputError, match="route 'other'") as exc:
        simulate(other_route, Recorder(vehicle, HORIZON), preview="markov")
    _one_line(exc)
    with pytest.raises(InputError, match="a decay predictor"):
        (tmp_path / PREDICTOR_FILE).write_text(json.dumps(predictor_data(DecayForecaster(sample_time_s=1.0))))
        make_forecaster("markov", tmp_path)


def test_cli_refuses_a_predictor_of_another_sample_time_with_exit_2(tmp_path, capsys):
    data = predictor_data(shipped_predictor())
    data["sample_time_s"] = 2.0
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / PREDICTOR_FILE).write_text(json.dumps(data))
    argv = ["simulate", "--cycle", "udds", "--strategy", "nmpc", "--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as done:
        main([*argv, "--preview", "markov", "--predictor", str(tmp_path / "pred")])
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and "sample time of 2.0 s" in err[0]
    assert not (tmp_path / "run").exists()


def test_cli_preview_only_for_strategies_that_read_one(tmp_path, capsys):
    argv = ["simulate", "--cycle", "udds", "--strategy", "rule", "--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as done:
        main([*argv, "--preview", "constant"])
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2 and len(err) == 1
    assert "--preview does not apply to --strategy rule" in err[0]


@pytest.mark.parametrize("kind", ["markov", "decay"])
def test_predict_fit_writes_a_predictor_simulate_reads(tmp_path, capsys, kind):
    drives = tmp_path / "drives"
    drives.mkdir()
    for i, peak in enumerate((10.0, 14.0)):
        urban_cycle(150, peak, name=f"d{i}").to_csv(drives / f"d{i}.csv")
    out = tmp_path / "pred"
    with pytest.raises(SystemExit) as done:
        main(["predict", "fit", "--kind", kind, "--drives", str(drives), "--out", str(out)])
    assert done.value.code == 0, capsys.readouterr().err
    forecaster = make_forecaster(kind, out)
    assert forecaster is not None and forecaster.kind == kind and forecaster.sample_time_s == 1.0
    if isinstance(forecaster, DecayForecaster):
        assert 0.25 <= forecaster.time_constant_s <= 60.0
    with pytest.raises(SystemExit) as done:
        main(["predict", "fit", "--kind", "constant", "--drives", str(drives), "--out", str(tmp_path / "x")])
    assert done.value.code == 2


def test_nmpc_on_a_constant_preview_keeps_the_constraints(vehicle):
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.policies import make_policy

    policy = make_policy("nmpc", vehicle, horizon=10)
    summary = simulate(resolve_cycle("udds"), policy, preview="constant").summary()
    assert summary["preview"] == "constant"
    assert summary["constraint_violations"] == 0
    assert summary["fallbacks"] <= 0.01 * summary["steps"]
