"""DAgger (issue 14): the labels are the NMPC's on the states the network visited, rounds are
counted and aggregated, K = 0 is the plain training, a kept round is resumed, bad input is exit 2."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from tests.conftest import urban_cycle

from hevmpc.cli import main
from hevmpc.data.collect import CollectionConfig, Episode, run_episode
from hevmpc.errors import InputError
from hevmpc.learn.config import default_train_config
from hevmpc.learn.dagger import (
    EPISODE_BASE,
    LABELS_FILE,
    Expert,
    aggregate,
    best_policy,
    closed_loop_figures,
    kept_round,
    nmpc_sample,
    run_dagger,
    with_structure,
)
from hevmpc.learn.dataset import load_dataset, write_dataset
from hevmpc.learn.train import dagger_expert, split_like, train_network, train_policy, write_policy
from hevmpc.policies.base import Decision, Policy
from hevmpc.policies.features import FeatureExtractor
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 4
DRIVES = [urban_cycle(75, 9.0 + 2.0 * i, f"d{i}") for i in range(3)]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A tiny NMPC dataset: three 75 s drives from SOC 0.6."""
    config = CollectionConfig(soc0=[0.6], min_samples=1, horizon=HORIZON, seed=1)
    frames = [run_episode(Episode(i, d, 0.6), config) for i, d in enumerate(DRIVES)]
    out = tmp_path_factory.mktemp("dagger") / "data"
    frame = pd.concat(frames, ignore_index=True)
    features = [
        c for c in frame.columns if c not in ("drive_id", "step", "episode", "soc0", "status", "solve_us")
    ]
    features = [f for f in features if not f.startswith("u_")]
    write_dataset(
        out,
        frame,
        {
            "features": features,
            "horizon": HORIZON,
            "vehicle": {"name": "paper", "content_sha256": Vehicle.default().content_hash},
        },
    )
    return out


def tiny(rounds: int):
    c = default_train_config()
    return c.model_copy(
        update={
            "structure": c.structure.model_copy(
                update={
                    "initial_hidden": (4, 3),
                    "growth_step": (0, 0),
                    "max_growth": 0,
                    "trainings_per_structure": 1,
                }
            ),
            "training": c.training.model_copy(update={"max_epochs": 5, "first_action_weight": 1.0}),
            "dagger": c.dagger.model_copy(update={"rounds": rounds, "workers": 1, "dp_reference": False}),
        }
    )


def fit(data, config, split, label, fixed):
    return train_network(
        data, config if fixed is None else with_structure(config, fixed["split"]), split_drives=split
    )


def weights(folder):
    with np.load(folder / "weights.npz") as w:
        return {k: w[k] for k in w.files}


@pytest.fixture(scope="module")
def two_rounds(data_dir, tmp_path_factory):
    dataset = load_dataset(data_dir)
    scratch = tmp_path_factory.mktemp("scratch")
    expert = dagger_expert(dataset, None, None)
    outcome = run_dagger(dataset, tiny(2), DRIVES, expert, scratch, train=fit, write=write_policy)
    return dataset, expert, scratch, outcome


class _Asking(Policy):
    """The network decides; an NMPC of its own is asked at every traction step (the test's copy)."""

    name = "dnn"

    def __init__(self, network: NeuralPolicy, nmpc: NmpcPolicy, features) -> None:
        super().__init__(network.vehicle)
        self.network, self.nmpc = network, nmpc
        self.extract = FeatureExtractor(features)
        self.rows: list = []

    @property
    def preview_steps(self) -> int:
        return HORIZON

    def decide(self, obs) -> Decision:
        if obs.moving and obs.demand_torque_nm > 0:
            u, status, _, _ = nmpc_sample(self.nmpc.step(obs), HORIZON)
            self.rows.append(
                (obs.step, obs.soc, self.extract(obs, np.empty(len(self.extract.names))), u, status)
            )
        return self.network.decide(obs)


def test_labels_are_the_nmpc_s_on_the_states_the_network_visited(two_rounds):
    dataset, expert, scratch, _ = two_rounds
    labels = pd.read_parquet(scratch / "round-00" / LABELS_FILE)
    vehicle = expert.vehicle
    for i, drive in enumerate(DRIVES):
        network = NeuralPolicy(vehicle, policy_dir=scratch / "round-00" / "policy", horizon=HORIZON)
        nmpc = NmpcPolicy(vehicle, horizon=HORIZON, equivalence_factor=expert.equivalence_factor)
        asking = _Asking(network, nmpc, dataset.features)
        trace = simulate(drive, asking, soc0=0.6, horizon=HORIZON)
        mine = labels[labels["drive_id"] == drive.name].sort_values("step")
        assert set(mine["episode"]) == {EPISODE_BASE + i}
        assert list(mine["step"]) == [r[0] for r in asking.rows]
        # the states are the network's closed loop (its SOC trace), not the NMPC's own
        np.testing.assert_array_equal(mine["soc"], trace["soc"][[r[0] for r in asking.rows]])
        np.testing.assert_array_equal(
            mine[list(dataset.features)].to_numpy(), np.array([r[2] for r in asking.rows])
        )
        np.testing.assert_array_equal(
            mine[[f"u_{j}" for j in range(HORIZON)]].to_numpy(), [r[3] for r in asking.rows]
        )
        own = dataset.inputs[dataset.drive_id == drive.name, dataset.features.index("soc")]
        assert not np.array_equal(np.sort(own), np.sort(mine["soc"].to_numpy()))


def test_rounds_aggregate_and_keep_the_split(two_rounds):
    dataset, _, scratch, outcome = two_rounds
    assert [r["round"] for r in outcome.rounds] == [0, 1, 2]
    assert not (scratch / "round-02" / LABELS_FILE).exists()  # the last round is only measured
    added = [r["samples_labelled"] for r in outcome.rounds]
    assert added[0] > 0 and added[1] > 0 and added[2] == 0
    assert [r["samples"] for r in outcome.rounds] == [
        dataset.n_samples,
        dataset.n_samples + added[0],
        dataset.n_samples + added[0] + added[1],
    ]
    assert outcome.dataset.n_samples == outcome.rounds[-1]["samples"]
    for r in outcome.rounds:
        assert np.isfinite(r["fuel_gap_pct"]) and len(r["runs"]) == r["rollouts"] == len(DRIVES)
    first = json.loads((scratch / "round-00" / "policy" / "policy.json").read_text())
    later = json.loads((scratch / "round-02" / "policy" / "policy.json").read_text())
    assert later["training_data"]["drives"] == first["training_data"]["drives"]
    split = split_like(outcome.dataset, first["training_data"]["drives"])
    for name, rows in (("train", split.train), ("validation", split.validation), ("test", split.test)):
        assert set(outcome.dataset.drive_id[rows]) <= set(first["training_data"]["drives"][name])
    frame = pd.read_parquet(scratch / "round-00" / LABELS_FILE)
    assert aggregate(dataset, [frame]).n_samples == dataset.n_samples + int((frame["status"] == "ok").sum())


def test_each_rollout_carries_its_net_energy_change_and_the_count_agrees(two_rounds):
    _, _, _, outcome = two_rounds
    for r in outcome.rounds:
        runs = r["runs"]
        assert all(np.isfinite(a["nec_pct"]) for a in runs)
        assert [a["charge_sustaining"] for a in runs] == [abs(a["nec_pct"]) <= 1.0 for a in runs]
        assert r["charge_sustaining"] == sum(abs(a["nec_pct"]) <= 1.0 for a in runs)


def test_a_kept_round_is_resumed(two_rounds):
    dataset, expert, scratch, outcome = two_rounds
    lines: list[str] = []
    again = run_dagger(dataset, tiny(2), DRIVES, expert, scratch, train=None, write=None, log=lines.append)  # type: ignore[arg-type]
    assert [r["fuel_gap_pct"] for r in again.rounds] == [r["fuel_gap_pct"] for r in outcome.rounds]
    assert all("kept from an earlier run" in line for line in lines)


def test_the_best_round_is_the_most_charge_sustaining_then_the_least_fuel():
    rounds = [
        {"charge_sustaining": 3, "vs_dp_eq_gap_points": 2.0},
        {"charge_sustaining": 4, "vs_dp_eq_gap_points": 3.0},
        {"charge_sustaining": 4, "vs_dp_eq_gap_points": 1.5},
        {"charge_sustaining": 2, "vs_dp_eq_gap_points": 0.1},
    ]
    assert kept_round(rounds, "best") == 2 and kept_round(rounds, "last") == 3
    no_dp = [{"charge_sustaining": 1, "fuel_gap_soc_corrected_pct": g} for g in (0.4, 0.2, 0.3)]
    assert kept_round(no_dp, "best") == 1


def _trained_meta(rounds, kept, calibrated=None):
    """A policy.json's DAgger entries: its rounds' records, the kept one, a calibration's choice."""
    meta = {"dagger": {"per_round": rounds, "kept_round": kept}}
    if calibrated is not None:
        chosen, grid = calibrated
        meta["mode_thresholds"] = {**chosen, "grid": grid}
    return meta


def test_a_policy_is_judged_by_its_calibrated_point_else_its_kept_round():
    rounds = [
        {"charge_sustaining": 9, "vs_dp_eq_gap_points": 1.4},
        {"charge_sustaining": 11, "vs_dp_eq_gap_points": 1.3},
    ]
    assert closed_loop_figures(_trained_meta(rounds, 1)) == rounds[1]
    point = {"start_at": 0.8, "stop_below": 0.85, "braking_idle_share": 0.5}
    grid = [
        {
            "start_at": 0.7,
            "stop_below": 0.85,
            "braking_idle_share": 0.5,
            "charge_sustaining": 12,
            "vs_dp_eq_gap_points": 2.0,
        },
        {**point, "charge_sustaining": 10, "vs_dp_eq_gap_points": 0.9},
    ]
    assert closed_loop_figures(_trained_meta(rounds, 1, (point, grid))) == grid[1]
    assert closed_loop_figures({"hidden_layers": [10]}) is None


def test_the_best_policy_is_the_most_charge_sustaining_then_the_least_fuel():
    def meta(cs, gap):
        return _trained_meta([{"charge_sustaining": cs, "vs_dp_eq_gap_points": gap}], 0)

    assert best_policy([meta(11, 0.99), meta(12, 1.95), meta(12, 0.95)]) == 2
    assert best_policy([meta(11, 0.99), meta(11, 0.99)]) == 0  # the first of equals
    with pytest.raises(InputError, match="DAgger"):
        best_policy([meta(11, 0.99), {"hidden_layers": [10]}])


def test_keeping_the_best_round_returns_its_network_and_data(data_dir, two_rounds, tmp_path):
    dataset, expert, _, outcome = two_rounds
    config = tiny(2)
    config = config.model_copy(update={"dagger": config.dagger.model_copy(update={"keep": "best"})})
    best = run_dagger(dataset, config, DRIVES, expert, tmp_path / "s", train=fit, write=write_policy)
    # the same rounds (keep only chooses among them), the best one's folder and training data
    assert [r["fuel_gap_pct"] for r in best.rounds] == [r["fuel_gap_pct"] for r in outcome.rounds]
    assert best.kept_round == kept_round(outcome.rounds, "best") and outcome.kept_round == 2
    assert best.policy_dir == tmp_path / "s" / f"round-{best.kept_round:02d}" / "policy"
    assert best.dataset.n_samples == best.rounds[best.kept_round]["samples"]
    # the last round made the worst (its record, as a rerun reads it): an earlier one is kept
    record = tmp_path / "s" / "round-02" / "round.json"
    worse = json.loads(record.read_text())
    worse["charge_sustaining"] = -1
    record.write_text(json.dumps(worse))
    earlier = run_dagger(dataset, config, DRIVES, expert, tmp_path / "s", train=None, write=None)  # type: ignore[arg-type]
    assert earlier.kept_round == kept_round(outcome.rounds[:2], "best") < 2
    assert earlier.policy_dir == tmp_path / "s" / f"round-{earlier.kept_round:02d}" / "policy"
    assert (
        earlier.dataset.n_samples == outcome.rounds[earlier.kept_round]["samples"] < outcome.dataset.n_samples
    )
    meta = train_policy(data_dir, tmp_path / "p", config=config, drives=DRIVES)
    assert meta["dagger"]["keep"] == "best" and meta["dagger"]["kept_round"] == best.kept_round
    assert meta["training_data"]["samples"] == best.dataset.n_samples
    for key, value in weights(tmp_path / "p").items():
        np.testing.assert_array_equal(value, weights(best.policy_dir)[key])


def test_zero_rounds_is_the_plain_training(data_dir, two_rounds, tmp_path):
    _, _, scratch, _ = two_rounds
    plain = train_policy(data_dir, tmp_path / "plain", config=tiny(0))
    zero = train_policy(data_dir, tmp_path / "zero", config=tiny(3), dagger=0, drives=DRIVES)
    lines: list[str] = []  # the settings' rounds without drives: the plain training, and a line says so
    undriven = train_policy(data_dir, tmp_path / "undriven", config=tiny(3), log=lines.append)
    assert "dagger" not in plain and "dagger" not in zero and "dagger" not in undriven
    assert len(lines) == 1 and "no --drives" in lines[0]
    for key, value in weights(tmp_path / "plain").items():
        np.testing.assert_array_equal(value, weights(tmp_path / "zero")[key])
        np.testing.assert_array_equal(value, weights(tmp_path / "undriven")[key])
        np.testing.assert_array_equal(value, weights(scratch / "round-00" / "policy")[key])


def test_train_policy_with_dagger_writes_the_rounds(data_dir, tmp_path):
    lines: list[str] = []
    meta = train_policy(data_dir, tmp_path / "p", config=tiny(1), drives=DRIVES, log=lines.append)
    assert [r["round"] for r in meta["dagger"]["per_round"]] == [0, 1]
    assert meta["dagger"]["rounds"] == 1 and len(meta["dagger"]["nmpc_fuel_kg"]) == len(DRIVES)
    assert sum("dagger round" in line for line in lines) == 2
    assert not (tmp_path / "p.dagger").exists()  # the scratch goes once the policy is in place


def test_hevmpc_train_marks_the_kept_round(data_dir, two_rounds, tmp_path, capsys):
    _, _, _, outcome = two_rounds
    (tmp_path / "drives").mkdir()
    for drive in DRIVES:
        drive.to_csv(tmp_path / "drives" / f"{drive.name}.csv")
    (tmp_path / "train.toml").write_text(
        "[structure]\ninitial_hidden = [4, 3]\ngrowth_step = [0, 0]\nmax_growth = 0\n"
        "trainings_per_structure = 1\n[training]\nmax_epochs = 5\nfirst_action_weight = 1.0\n"
        '[dagger]\nrounds = 2\nworkers = 1\ndp_reference = false\nkeep = "best"\n'
    )
    args = ["train", "--data", str(data_dir), "--drives", str(tmp_path / "drives")]
    with pytest.raises(SystemExit) as done:
        main([*args, "--config", str(tmp_path / "train.toml"), "--out", str(tmp_path / "p")])
    assert done.value.code == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "DAgger round" in line]
    assert [line.strip().split(":")[0] for line in lines] == [
        "DAgger round 0",
        "DAgger round 1",
        "DAgger round 2",
    ]
    assert [i for i, line in enumerate(lines) if line.endswith("(kept)")] == [
        kept_round(outcome.rounds, "best")
    ]


def test_negative_rounds_are_one_error_line(data_dir, tmp_path, capsys):
    with pytest.raises(SystemExit) as done:
        main(["train", "--data", str(data_dir), "--dagger", "-1", "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and "--dagger -1" in err[0], err
    assert not (tmp_path / "p").exists()


def test_rounds_without_drives_are_one_error_line(data_dir, tmp_path, capsys):
    with pytest.raises(SystemExit) as done:
        main(["train", "--data", str(data_dir), "--dagger", "2", "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2 and len(err) == 1 and "--drives" in err[0], err


def test_expert_is_the_vehicle_of_the_data(data_dir):
    expert = dagger_expert(load_dataset(data_dir), None, None)
    assert isinstance(expert, Expert) and expert.vehicle.content_hash == Vehicle.default().content_hash
    assert expert.horizon == HORIZON


def test_first_action_weight_scales_u0_s_normalisation_only(data_dir, tmp_path):
    base = tiny(0)
    heavy = base.model_copy(
        update={"training": base.training.model_copy(update={"first_action_weight": 9.0})}
    )
    train_policy(data_dir, tmp_path / "plain", config=base)
    train_policy(data_dir, tmp_path / "heavy", config=heavy)
    plain, weighted = weights(tmp_path / "plain"), weights(tmp_path / "heavy")
    np.testing.assert_allclose(weighted["y_gain"][0], 3.0 * plain["y_gain"][0])
    np.testing.assert_array_equal(weighted["y_gain"][1:], plain["y_gain"][1:])
    np.testing.assert_array_equal(weighted["y_center"], plain["y_center"])


def test_an_interrupted_run_resumes_after_its_last_complete_round(data_dir, tmp_path):
    import signal

    from hevmpc.interrupts import Interrupted

    dataset = load_dataset(data_dir)
    expert = dagger_expert(dataset, None, None)
    labels: list[str] = []

    def stop_in_round_1(data, config, split, label, fixed):
        labels.append(label)
        if len(labels) == 2:
            raise Interrupted(signal.SIGINT)
        return fit(data, config, split, label, fixed)

    with pytest.raises(Interrupted):
        run_dagger(dataset, tiny(1), DRIVES, expert, tmp_path, train=stop_in_round_1, write=write_policy)
    assert (tmp_path / "round-00" / "round.json").exists()
    assert not (tmp_path / "round-01" / "round.json").exists()
    lines: list[str] = []
    outcome = run_dagger(
        dataset, tiny(1), DRIVES, expert, tmp_path, train=fit, write=write_policy, log=lines.append
    )
    assert "kept from an earlier run" in lines[0] and [r["round"] for r in outcome.rounds] == [0, 1]
    with pytest.raises(InputError, match="other inputs or settings"):  # another K: not mixed in
        run_dagger(dataset, tiny(2), DRIVES, expert, tmp_path, train=fit, write=write_policy)
