"""Collection on a forecast preview (issue 17): the NMPC, and so the recorded features, see the
forecast the network will be deployed with, made once on the whole drive (a reset segment reads
the drive's forecast, not one made from the segment's own start); DAgger's expert previews what
the collection previewed; a bad kind or predictor is refused before any episode."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from tests.conftest import urban_cycle

from hevmpc.cli import main
from hevmpc.data.collect import CollectionConfig, collect
from hevmpc.errors import InputError
from hevmpc.learn.dataset import load_dataset
from hevmpc.learn.train import dagger_expert
from hevmpc.policies.base import PREVIEW_FIELDS
from hevmpc.policies.features import FeatureExtractor
from hevmpc.preview import ForecastPreview, fit_neural, forecast_preview, make_forecaster
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 5
STEPS = 150


def _config(**kw):
    base = {"soc0": [0.6], "min_samples": 1, "horizon": HORIZON, "seed": 1}
    return CollectionConfig(**{**base, **kw})


def _samples(folder):
    return pd.read_parquet(folder / "samples.parquet")


def _preview_columns(frame):
    """The recorded features that come from the preview alone (not from the SOC or the plan)."""
    return [c for c in frame.columns if c.startswith(("accel_", "speed_", "demand_torque_"))]


@pytest.fixture(scope="module")
def drive():
    return urban_cycle(STEPS, 13.0, "seg0")


@pytest.fixture(scope="module")
def nn_predictor(tmp_path_factory, drive):
    """A small nn forecaster (it reads the speed history: a segment's own start would change it)."""
    from hevmpc.preview import save_predictor

    folder = tmp_path_factory.mktemp("nn")
    save_predictor(fit_neural([drive, urban_cycle(300, 11.0, "other")], HORIZON, iterations=30), folder)
    return folder


def test_a_forecast_collection_records_the_forecast_not_the_truth(tmp_path, drive):
    meta = collect([drive], _config(preview="constant"), tmp_path / "data")
    frame = _samples(tmp_path / "data")
    assert meta["config"]["config"]["preview"] == "constant"
    # the speed held: no acceleration after this step's (exact) one, where the truth has some
    later = [f"accel_{i}" for i in range(1, HORIZON)]
    assert np.all(frame[later].to_numpy() == 0.0)
    truth = collect([drive], _config(), tmp_path / "perfect")
    assert truth["config"]["config"]["preview"] == "perfect"
    true_frame = _samples(tmp_path / "perfect")
    assert np.abs(true_frame[later].to_numpy()).max() > 0.1
    np.testing.assert_array_equal(frame["accel_0"].to_numpy(), true_frame["accel_0"].to_numpy())


def test_reset_segments_read_the_whole_drives_forecast(tmp_path, drive, nn_predictor):
    common = {"preview": "nn", "predictor": str(nn_predictor), "soc_range": (0.45, 0.75)}
    collect([drive], _config(**common), tmp_path / "once")
    collect([drive], _config(**common, soc_reset_steps=40), tmp_path / "reset")
    once, reset = _samples(tmp_path / "once"), _samples(tmp_path / "reset")
    assert not np.allclose(once["soc"], reset["soc"])  # the resets happened
    columns = _preview_columns(once)
    assert len(columns) >= 3 * HORIZON
    common_steps = sorted(set(once["step"]) & set(reset["step"]))
    assert len(common_steps) > 50
    a = once.set_index("step").loc[common_steps, columns].to_numpy()
    b = reset.set_index("step").loc[common_steps, columns].to_numpy()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    # and they are the forecast the simulator makes on the whole drive
    vehicle = Vehicle.default()
    forecaster = make_forecaster("nn", nn_predictor)
    windows = forecast_preview(vehicle, drive, forecaster, HORIZON, PREVIEW_FIELDS).windows
    k = common_steps[10]
    speeds = [f"speed_{i}" for i in range(HORIZON)]
    np.testing.assert_allclose(once.set_index("step").loc[k, speeds].to_numpy(float), windows["speed_mps"][k])


def test_a_precomputed_forecast_simulates_as_its_forecaster(drive):
    from hevmpc.policies.rule import RulePolicy

    vehicle = Vehicle.default()
    forecaster = make_forecaster("markov")
    made = forecast_preview(vehicle, drive, forecaster, HORIZON, PREVIEW_FIELDS)
    seen = []

    class Spy(RulePolicy):
        extract = FeatureExtractor([f"speed_{i}" for i in range(HORIZON)])

        @property
        def preview_steps(self):
            return HORIZON

        def decide(self, obs):
            seen.append(self.extract(obs, np.empty(HORIZON)).copy())
            return super().decide(obs)

    a = simulate(drive, Spy(vehicle), horizon=HORIZON, preview=forecaster)
    first = np.array(seen)
    seen.clear()
    b = simulate(drive, Spy(vehicle), horizon=HORIZON, preview=made)
    np.testing.assert_array_equal(first, np.array(seen))
    assert a.summary()["fuel_kg"] == b.summary()["fuel_kg"] and b.preview == "markov"
    with pytest.raises(InputError, match="windows for"):
        simulate(drive, Spy(vehicle), horizon=HORIZON, preview=made.rows(0, 20))
    assert isinstance(made.rows(3, 9), ForecastPreview) and made.rows(3, 9).windows["speed_mps"].shape == (
        6,
        5,
    )


def test_dagger_s_expert_previews_what_the_collection_did(tmp_path, drive, nn_predictor):
    collect([drive], _config(preview="nn", predictor=str(nn_predictor)), tmp_path / "data")
    expert = dagger_expert(load_dataset(tmp_path / "data"), None, None)
    assert (expert.preview, expert.predictor) == ("nn", str(nn_predictor))
    collect([drive], _config(), tmp_path / "perfect")
    assert dagger_expert(load_dataset(tmp_path / "perfect"), None, None).preview == "perfect"


def test_bad_preview_is_refused_before_any_episode(tmp_path, drive, capsys):
    with pytest.raises(InputError, match="preview 'psychic'"):
        collect([drive], _config(preview="psychic"), tmp_path / "a")
    with pytest.raises(InputError, match=r"no predictor\.json"):
        collect([drive], _config(preview="nn", predictor=str(tmp_path)), tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    folder = tmp_path / "cycles"
    folder.mkdir()
    drive.to_csv(folder / "seg0.csv")
    config = tmp_path / "collect.toml"
    config.write_text(f"[collect]\nsoc0 = [0.6]\nmin_samples = 1\nhorizon = {HORIZON}\nseed = 1\n")
    with pytest.raises(SystemExit) as done:
        args = ["--config", str(config), "--drives", str(folder), "--preview", "psychic"]
        main(["collect", *args, "--out", str(tmp_path / "c"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2 and len(err) == 1 and err[0].startswith("error: preview 'psychic'")
    assert not (tmp_path / "c").exists()
