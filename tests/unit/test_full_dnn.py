"""DNN-MPC in full-hybrid operation (issue 16): the safety layer makes every mode feasible (any
network, even a random one, drives with zero violations and overrides), the engine-state labels
of a full-operation dataset, and a mode network trained beside the split network."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pandas as pd
import pytest
from tests.conftest import urban_cycle
from tests.unit.test_full_strategies import assert_minimum_on_time

from hevmpc.data.collect import CollectionConfig, collect, default_features
from hevmpc.errors import InputError
from hevmpc.learn.dataset import engine_names, load_dataset
from hevmpc.learn.train import train_policy
from hevmpc.policies import make_policy
from hevmpc.policies.network import random_network
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.policies.neural_full import (
    MODE_DIR,
    MODE_OUTPUT_KEY,
    MODE_SOC_GAIN_KEY,
    MODE_THRESHOLDS_KEY,
    FullNeuralPolicy,
    ModeThresholds,
    on_output,
)
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.registry import resolve_vehicle
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 10


@pytest.fixture(scope="module")
def full() -> Vehicle:
    return resolve_vehicle("full")


def random_full_policy(folder, full: Vehicle, seed: int, mode_bias: float = 0.0):
    """A policy folder with random split and mode networks over wide input ranges."""
    names = default_features(HORIZON, full=True)
    ranges = np.array([[0.0, 1.0] if n == "soc" else [-1e4, 1e4] for n in names])
    rng = np.random.default_rng(seed)
    info = {"vehicle": {"name": full.params.name, "content_sha256": full.content_hash}}
    random_network(names, HORIZON, (8,), ranges, rng, info).save(folder)
    mode = random_network(names, HORIZON, (8,), ranges, rng, info)
    mode = type(mode)(**{**mode.__dict__, "y_center": np.full(HORIZON, 0.5 + mode_bias)})
    (folder / MODE_DIR).mkdir()
    mode.save(folder / MODE_DIR)
    return folder


@pytest.mark.parametrize(("seed", "bias"), [(1, 0.0), (2, 0.6), (3, -0.6)])
def test_any_network_drives_feasibly(tmp_path, full, urban, seed, bias):
    """Random networks (engine mostly on, mostly off, or either): the safety layer keeps every
    request admissible, so the plant overrides nothing."""
    folder = random_full_policy(tmp_path, full, seed, bias)
    policy = make_policy("dnn", full, policy_dir=folder)
    assert isinstance(policy, FullNeuralPolicy)
    t = simulate(urban, policy, soc0=0.6)
    s = t.summary()
    assert s["constraint_violations"] == 0 and s["overrides"] == 0
    assert not t["engine_on"][t["speed_mps"] <= 0].any()
    assert_minimum_on_time(t, full)
    traction = (t["demand_torque_nm"] > 0) & (t["speed_mps"] > 0)
    assert np.allclose(
        t["u"][traction & t["engine_on"]], t["u_request"][traction & t["engine_on"]], atol=1e-9
    )
    if bias < 0:  # a network that asks for the engine off is overruled where the motor cannot drive
        assert policy.describe()["mode_overrides"] > 0


def test_a_full_policy_needs_a_full_vehicle(tmp_path, full):
    folder = random_full_policy(tmp_path, full, 4)
    with pytest.raises(InputError, match="full-operation vehicle"):
        FullNeuralPolicy(resolve_vehicle("paper"), folder, allow_other_vehicle=True)
    assert isinstance(make_policy("dnn", full, policy_dir=folder), FullNeuralPolicy)


def test_mode_thresholds_decide_the_engine_state(tmp_path, full, urban):
    """The thresholds move the engine state the networks' scores give, in either back end, and
    come from the policy's own policy.json unless given."""
    folder = random_full_policy(tmp_path, full, 1)
    engine_on = {}
    for scores in ((-1e9, -1e9), (1e9, 1e9)):
        thresholds = ModeThresholds(*scores)
        traces = [
            simulate(urban, FullNeuralPolicy(full, folder, backend=b, mode_thresholds=thresholds), soc0=0.6)
            for b in ("numpy", "auto")
        ]
        assert np.array_equal(traces[0]["engine_on"], traces[1]["engine_on"])
        assert np.allclose(traces[0]["u"], traces[1]["u"], rtol=0, atol=1e-9)  # C and NumPy sums
        engine_on[scores] = int(traces[0]["engine_on"].sum())
    assert engine_on[(1e9, 1e9)] < engine_on[(-1e9, -1e9)]
    # braking: the engine idles on for the share of the break-even time, in either back end (a
    # network that asks for the engine mostly on)
    (tmp_path / "on").mkdir()
    on_mostly = random_full_policy(tmp_path / "on", full, 2, 0.6)
    idle = {}
    for share in (0.0, 1.0):
        traces = [
            simulate(
                urban,
                FullNeuralPolicy(
                    full, on_mostly, backend=b, mode_thresholds=ModeThresholds(braking_idle_share=share)
                ),
                soc0=0.6,
            )
            for b in ("numpy", "auto")
        ]
        assert np.array_equal(traces[0]["engine_on"], traces[1]["engine_on"])
        braking = (traces[0]["demand_torque_nm"] <= 0) & (traces[0]["speed_mps"] > 0)
        idle[share] = int((traces[0]["engine_on"] & braking).sum())
    assert idle[0.0] < idle[1.0]
    assert FullNeuralPolicy(full, folder).thresholds == ModeThresholds()
    meta = json.loads((folder / "policy.json").read_text())
    meta[MODE_THRESHOLDS_KEY] = {"start_at": 0.8, "stop_below": 0.85, "braking_idle_share": 0.5, "grid": []}
    (folder / "policy.json").write_text(json.dumps(meta))
    policy = FullNeuralPolicy(full, folder)
    assert (policy.start_at, policy.stop_below) == (0.8, 0.85)
    assert policy.break_even_idle_s == pytest.approx(
        0.5 * FullNeuralPolicy(full, folder, mode_thresholds=ModeThresholds()).break_even_idle_s
    )
    assert policy.describe()["mode_network"]["braking_idle_share"] == 0.5
    for bad in ({"start_at": "high"}, {"braking_idle_share": 2.0}):
        with pytest.raises(InputError, match="mode_thresholds"):
            ModeThresholds.of_policy({MODE_THRESHOLDS_KEY: bad})


def test_a_logit_mode_network_compares_its_thresholds_as_logits(tmp_path, full, urban):
    """A mode network trained on the cross-entropy (``mode_output`` "logit"): its probability
    thresholds decide as a score network's at their logits, in either back end, also at 0 and 1
    (always start, never stay on: infinite logits in the C)."""
    assert on_output(0.7, "score") == 0.7 and on_output(0.5, "logit") == 0.0
    assert (on_output(0.0, "logit"), on_output(1.0, "logit")) == (-math.inf, math.inf)
    (tmp_path / "score").mkdir()
    score = random_full_policy(tmp_path / "score", full, 1)
    logit = shutil.copytree(score, tmp_path / "logit")
    meta = json.loads((logit / "policy.json").read_text())
    (logit / "policy.json").write_text(json.dumps({**meta, MODE_OUTPUT_KEY: "logit"}))
    p, q = 0.8, 0.3
    as_logits = ModeThresholds(math.log(p / (1 - p)), math.log(q / (1 - q)))
    reference = simulate(urban, FullNeuralPolicy(full, score, mode_thresholds=as_logits), soc0=0.6)
    for backend in ("numpy", "auto"):
        policy = FullNeuralPolicy(full, logit, backend=backend, mode_thresholds=ModeThresholds(p, q))
        assert policy.start_at == pytest.approx(as_logits.start_at)
        assert policy.describe()["mode_network"]["start_at"] == p  # the thresholds as given
        trace = simulate(urban, policy, soc0=0.6)
        assert np.array_equal(trace["engine_on"], reference["engine_on"])
    extremes = [
        simulate(
            urban,
            FullNeuralPolicy(full, logit, backend=b, mode_thresholds=ModeThresholds(0.0, 1.0)),
            soc0=0.6,
        )
        for b in ("numpy", "auto")
    ]
    assert np.array_equal(extremes[0]["engine_on"], extremes[1]["engine_on"])
    assert extremes[0]["engine_start"].sum() > reference["engine_start"].sum()
    (logit / "policy.json").write_text(json.dumps({**meta, MODE_OUTPUT_KEY: "probability"}))
    with pytest.raises(InputError, match="mode_output 'probability'"):
        FullNeuralPolicy(full, logit)


def test_a_soc_gain_makes_the_mode_network_read_a_larger_deviation(tmp_path, full, urban):
    """``mode_soc_gain`` k: at every traction step the mode network reads soc_ref + (1 + k)(SOC -
    soc_ref) and the split network the SOC itself; the C port decides as NumPy; it comes from
    policy.json unless given, absent is 0, and anything but a number of at least 0 is refused."""
    from hevmpc.policies.c_sources import dnn_full_data_text

    folder = random_full_policy(tmp_path, full, 1)
    plain = FullNeuralPolicy(full, folder, backend="numpy")
    assert plain.mode_soc_gain == 0.0 and plain.mode_soc_feedback[0] == -1
    assert "#define PIL_DNN_MODE_SOC_INDEX -1" in dnn_full_data_text(plain, HORIZON)
    ref = full.params.battery.soc_reference
    policy = FullNeuralPolicy(full, folder, backend="numpy", mode_soc_gain=3.0)
    i_mode, i_split = policy.mode.features.index("soc"), policy.split.features.names.index("soc")
    assert policy.mode_soc_feedback == (i_mode, ref, 4.0)
    assert f"#define PIL_DNN_MODE_SOC_INDEX {i_mode}" in dnn_full_data_text(policy, HORIZON)
    seen = []
    features = policy._features

    def spy(obs):
        x, xm = features(obs)
        seen.append((obs.soc, x[i_split], xm[i_mode]))
        return x, xm

    policy._features = spy  # type: ignore[method-assign]
    trace = simulate(urban, policy, soc0=0.55)
    soc, split_read, mode_read = np.array(seen).T
    assert len(seen) > 50 and np.ptp(soc) > 0.0
    assert np.array_equal(split_read, soc)
    assert np.allclose(mode_read, ref + 4.0 * (soc - ref), rtol=0, atol=1e-15)
    assert not np.array_equal(trace["engine_on"], simulate(urban, plain, soc0=0.55)["engine_on"])
    meta = json.loads((folder / "policy.json").read_text())
    (folder / "policy.json").write_text(json.dumps({**meta, MODE_SOC_GAIN_KEY: 3.0}))
    for backend in ("numpy", "auto"):
        again = simulate(urban, FullNeuralPolicy(full, folder, backend=backend), soc0=0.55)
        assert np.array_equal(again["engine_on"], trace["engine_on"])
        assert np.allclose(again["u"], trace["u"], rtol=0, atol=1e-9)  # C and NumPy sums
    assert FullNeuralPolicy(full, folder).describe()["mode_network"]["soc_gain"] == 3.0
    for bad in (-1.0, "high", True, float("nan")):
        (folder / "policy.json").write_text(json.dumps({**meta, MODE_SOC_GAIN_KEY: bad}))
        with pytest.raises(InputError, match=r"policy\.json mode_soc_gain"):
            FullNeuralPolicy(full, folder)
    with pytest.raises(InputError, match=r"mode_soc_gain -0\.5"):
        FullNeuralPolicy(full, folder, mode_soc_gain=-0.5)
    # a mode network that reads no SOC cannot take a gain on it
    (folder / "policy.json").write_text(json.dumps({**meta, MODE_SOC_GAIN_KEY: 1.0}))
    names = [n for n in default_features(HORIZON, full=True) if n != "soc"]
    shutil.rmtree(folder / MODE_DIR)
    (folder / MODE_DIR).mkdir()
    no_soc = random_network(
        names, HORIZON, (8,), np.full((len(names), 2), [-1e4, 1e4]), np.random.default_rng(0)
    )
    no_soc.save(folder / MODE_DIR)
    with pytest.raises(InputError, match="reads no SOC"):
        FullNeuralPolicy(full, folder)
    assert FullNeuralPolicy(full, folder, mode_soc_gain=0.0).mode_soc_feedback[0] == -1


def test_paper_policies_stay_paper(tmp_path, full):
    folder = random_full_policy(tmp_path, full, 5)
    shutil.rmtree(folder / MODE_DIR)
    assert isinstance(make_policy("dnn", full, policy_dir=folder), NeuralPolicy)


@pytest.mark.slow
def test_collect_and_train_in_full_operation(tmp_path, full):
    """A full-operation dataset labels the plan's engine state (0/1 beside u, the engine-on time an
    input), and training writes a mode network that the policy drives with."""
    drives = [urban_cycle(150, peak, f"urban-{i}") for i, peak in enumerate((14.0, 17.0, 20.0))]
    config = CollectionConfig(soc0=[0.6], min_samples=100, horizon=HORIZON, seed=1)
    collect(drives, config, tmp_path / "data", vehicle=full)
    data = load_dataset(tmp_path / "data")
    assert data.engine_targets is not None and set(np.unique(data.engine_targets)) == {0.0, 1.0}
    assert "engine_on_time_s" in data.features
    # a sample's plan starts with the engine state the NMPC asked for: off means u has no effect
    off = data.engine_targets[:, 0] == 0.0
    assert off.any() and (data.targets[off, 0] == 0.0).all()
    # the mode network's structure fixed apart from the split network's search ([structure] mode_hidden)
    (tmp_path / "train.toml").write_text("[structure]\nmode_hidden = [4, 4, 2]\n")
    meta = train_policy(tmp_path / "data", tmp_path / "policy", quick=True, config=tmp_path / "train.toml")
    assert meta["operation"] == "full" and 0.0 <= meta["mode_test_agreement"] <= 1.0
    assert meta[MODE_SOC_GAIN_KEY] == 0.0  # [training] mode_soc_gain's default: none
    mode_meta = json.loads((tmp_path / "policy" / MODE_DIR / "policy.json").read_text())
    assert mode_meta["training_data"]["samples"] == data.n_samples
    assert mode_meta["hidden_layers"] == [4, 4, 2] != meta["hidden_layers"]
    t = simulate(drives[1], make_policy("dnn", full, policy_dir=tmp_path / "policy"), soc0=0.6)
    assert t.summary()["constraint_violations"] == 0
    # DAgger in full operation: the network (mode and split) rolled out, the collection's NMPC
    # (no integral feedback) labelling its states with u* and the plan's engine state
    meta = train_policy(
        tmp_path / "data",
        tmp_path / "dagger",
        quick=True,
        dagger=1,
        drives=drives,
        vehicle=full,
        work_dir=tmp_path / "scratch",
    )
    rounds = meta["dagger"]["per_round"]
    assert meta["operation"] == "full" and [r["round"] for r in rounds] == [0, 1]
    assert MODE_THRESHOLDS_KEY not in meta  # --quick calibrates no thresholds
    assert rounds[1]["samples"] > rounds[0]["samples"] == data.n_samples
    mode_meta = json.loads((tmp_path / "dagger" / MODE_DIR / "policy.json").read_text())
    assert mode_meta["training_data"]["samples"] == rounds[1]["samples"]
    assert mode_meta["hidden_layers"] == rounds[0]["mode_hidden_layers"]
    t = simulate(drives[1], make_policy("dnn", full, policy_dir=tmp_path / "dagger"), soc0=0.6)
    assert t.summary()["constraint_violations"] == 0


@pytest.mark.slow
def test_dagger_labels_full_operation_as_the_collection_does(tmp_path, full):
    """A round's labels on the network's own states: the plan's engine state (0/1, no NaN) and
    u* = 0 where the plan starts off, by the NMPC that collected (no integral SOC feedback);
    later rounds keep each network's structure."""
    from hevmpc.learn.config import default_train_config
    from hevmpc.learn.dagger import LABELS_FILE, labelling_nmpc, run_dagger
    from hevmpc.learn.train import dagger_expert, full_networks, write_full_policy

    drives = [urban_cycle(150, peak, f"urban-{i}") for i, peak in enumerate((14.0, 17.0, 20.0))]
    config = CollectionConfig(soc0=[0.6], min_samples=100, horizon=HORIZON, seed=1)
    collect(drives, config, tmp_path / "data", vehicle=full)
    dataset = load_dataset(tmp_path / "data")
    expert = dagger_expert(dataset, full, None)
    assert labelling_nmpc(expert).settings.full.lambda_integral_gain == 0.0
    settings = default_train_config().quick_variant().with_dagger(1)
    default = ModeThresholds()
    grid = {
        "calibrate_mode": True,
        "mode_start_at": [default.start_at, 2.0],
        "mode_stop_below": [default.stop_below],
        "mode_braking_idle_share": [default.braking_idle_share],
    }
    settings = settings.model_copy(
        update={"dagger": settings.dagger.model_copy(update={"dp_reference": False, **grid})}
    )
    outcome = run_dagger(
        dataset,
        settings,
        drives,
        expert,
        tmp_path / "scratch",
        train=lambda d, c, split, label, fixed: full_networks(d, c, split_drives=split, fixed=fixed),
        write=lambda folder, d, c, networks: write_full_policy(folder, c, networks),
    )
    labels = pd.read_parquet(tmp_path / "scratch" / "round-00" / LABELS_FILE)
    ok = labels[labels["status"] == "ok"]
    engine = ok[engine_names(HORIZON)].to_numpy()
    assert len(ok) > 50 and set(np.unique(engine)) <= {0.0, 1.0}
    assert (ok.loc[engine[:, 0] == 0.0, "u_0"] == 0.0).all()
    assert outcome.dataset.engine_targets is not None
    assert outcome.dataset.engine_targets.shape[0] == dataset.n_samples + len(ok)
    first, last = outcome.rounds
    assert last["hidden_layers"] == first["hidden_layers"]
    assert last["mode_hidden_layers"] == first["mode_hidden_layers"]
    # the mode thresholds calibrated on the grid: the policy's own reuse the last round's rollouts,
    # a start score out of reach (2.0) starts the engine only where the motor cannot drive
    calibration = outcome.calibration
    assert calibration is not None
    own, never = calibration["grid"]
    assert ModeThresholds(own["start_at"], own["stop_below"], own["braking_idle_share"]) == default
    assert own["fuel_gap_pct"] == last["fuel_gap_pct"] and own["rollouts"] == len(drives)
    assert never["soc_final_mean"] != own["soc_final_mean"]
    best = min(calibration["grid"], key=lambda p: (-p["charge_sustaining"], p["fuel_gap_soc_corrected_pct"]))
    assert all(calibration[k] == best[k] for k in ("start_at", "stop_below", "braking_idle_share"))


def test_engine_columns_are_named_by_step():
    assert engine_names(3) == ["engine_on_0", "engine_on_1", "engine_on_2"]


def test_the_split_networks_guard_takes_over_only_where_the_engine_runs(tmp_path, full, urban):
    """The split network (trained on engine-on samples) guards its own output: with its box
    missing every input and a mode network that asks for the engine off, the steps driven on the
    motor alone are the network's, and only engine-on steps go to the rule."""
    folder = random_full_policy(tmp_path, full, 5, mode_bias=-0.6)
    split = json.loads((folder / "policy.json").read_text())
    split["input_ranges"] = [[2.0, 3.0]] * len(split["input_ranges"])  # no input is inside
    (folder / "policy.json").write_text(json.dumps(split))
    policy = make_policy("dnn", full, policy_dir=folder)
    t = simulate(urban, policy, soc0=0.6)
    traction = (t["demand_torque_nm"] > 0) & (t["speed_mps"] > 0)
    off = traction & ~t["engine_on"]
    assert off.sum() > 20 and not t["fallback"][off].any()
    assert t["fallback"][traction & t["engine_on"]].any()
    assert policy.describe()["out_of_range_fallbacks"] == int(t["fallback"][traction].sum())
