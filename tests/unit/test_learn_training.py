"""Training: the Jacobian, both optimisers, the structure search, seeds and the POLICY_DIR."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
import torch

from hevmpc.errors import InputError
from hevmpc.learn.cli import train_command
from hevmpc.learn.config import TrainConfig, default_train_config, load_train_config
from hevmpc.learn.dataset import Dataset, load_dataset, write_dataset
from hevmpc.learn.synthetic import smooth_dataset
from hevmpc.learn.train import train_network, train_policy
from hevmpc.learn.training import Layout, forward, init_params, jacobian
from hevmpc.policies.network import Network

HORIZON = 3
SMALL = """
[inputs]
features = "paper"

[structure]
initial_hidden = [3, 3, 2]
growth_step = [2, 2, 1]
max_growth = 2
trainings_per_structure = 2

[training]
optimizer = "lm"
max_epochs = 40

[quick]
max_epochs = 15
max_growth = 1
trainings_per_structure = 1
max_train_samples = 200
"""


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "ds"
    frame, meta = smooth_dataset(9, 60, HORIZON, np.random.default_rng(7))
    write_dataset(path, frame, meta)
    return path


@pytest.fixture(scope="module")
def dataset(dataset_dir) -> Dataset:
    return load_dataset(dataset_dir)


@pytest.fixture(scope="module")
def small_config_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.fixture(scope="module")
def small(small_config_file) -> TrainConfig:
    return load_train_config(small_config_file)


@pytest.fixture(scope="module")
def lm_result(dataset, small):
    return train_network(dataset, small)


def test_jacobian_equals_autograd() -> None:
    layout = Layout((4, 3, 5, 2, 3))
    theta = init_params(layout, torch.Generator().manual_seed(0))
    noise = torch.randn(layout.n_params, generator=torch.Generator().manual_seed(1), dtype=theta.dtype)
    theta = theta + 0.1 * noise
    x = torch.randn(6, 4, generator=torch.Generator().manual_seed(2), dtype=theta.dtype)
    out, jac = jacobian(layout, theta, x)
    expected = torch.autograd.functional.jacobian(lambda t: forward(layout, t, x).reshape(-1), theta)
    torch.testing.assert_close(out, forward(layout, theta, x))
    torch.testing.assert_close(jac, expected)


def test_default_config_is_the_papers() -> None:
    config = default_train_config()
    assert config.structure.structures() == [(5, 5, 3), (10, 10, 6), (15, 15, 9), (20, 20, 12), (25, 25, 15)]
    assert config.structure.trainings_per_structure == 3
    assert config.training.max_epochs == 500
    assert config.training.optimizer in ("lm", "adam")


def test_config_rejects_unknown_keys_and_bad_values(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[training]\nmax_epoch = 3\n")
    with pytest.raises(InputError, match=r"training\.max_epoch: unknown key"):
        load_train_config(path)
    path.write_text("[structure]\ninitial_hidden = [5, 5]\n")
    with pytest.raises(InputError, match="one entry per hidden layer"):
        load_train_config(path)
    path.write_text("[training]\noptimizer = 'sgd'\n")
    with pytest.raises(InputError, match=r"training\.optimizer"):
        load_train_config(path)
    with pytest.raises(InputError, match="does not exist"):
        load_train_config(tmp_path / "absent.toml")


def test_lm_beats_the_mean_predictor(lm_result) -> None:
    e = lm_result.errors
    assert e["validation_mse"] < 0.1 * e["validation_mse_mean_predictor"]
    assert e["test_mse"] < 0.1 * e["test_mse_mean_predictor"]
    curve = lm_result.curves["validation"]
    assert min(curve) < curve[0]


def test_adam_beats_the_mean_predictor(dataset, small) -> None:
    config = small.model_copy(
        update={
            "training": small.training.model_copy(update={"optimizer": "adam", "max_epochs": 30}),
            "structure": small.structure.model_copy(update={"max_growth": 0, "trainings_per_structure": 1}),
        }
    )
    e = train_network(dataset, config).errors
    assert e["validation_mse"] < 0.3 * e["validation_mse_mean_predictor"]


def test_structure_search_visits_the_documented_structures(lm_result, small) -> None:
    search = lm_result.structure_search
    assert [s["hidden_layers"] for s in search] == [[3, 3, 2], [5, 5, 3], [7, 7, 4]]
    assert all(len(s["trainings"]) == 2 for s in search)
    best = min(search, key=lambda s: s["best_validation_mse"])
    assert lm_result.network.hidden_layers == best["hidden_layers"]
    for s in search:
        assert s["best_validation_mse"] == min(t["validation_mse"] for t in s["trainings"])


def test_same_seed_same_network_other_seed_other(dataset, small) -> None:
    quick = small.quick_variant()
    a = train_network(dataset, quick).network
    b = train_network(dataset, quick).network
    c = train_network(dataset, quick.with_seed(5)).network
    for wa, wb in zip(a.weights, b.weights, strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert not np.array_equal(a.weights[0], c.weights[0])


def _train(data, out, config, force=False) -> None:
    train_command(data=data, out=out, config=config, quick=True, seed=3, force=force, quiet=True)


def test_train_command_writes_the_policy_folder(dataset_dir, small_config_file, tmp_path) -> None:
    out = tmp_path / "policy"
    _train(dataset_dir, out, small_config_file)
    assert {p.name for p in out.iterdir()} == {
        "policy.json",
        "weights.npz",
        "error_histogram.png",
        "learning_curves.png",
        "structure_search.png",
    }
    meta = json.loads((out / "policy.json").read_text())
    dataset_meta = json.loads((dataset_dir / "dataset.json").read_text())
    assert meta["features"] == dataset_meta["features"]
    assert meta["horizon"] == HORIZON
    assert meta["outputs"] == ["u_0", "u_1", "u_2"]
    assert meta["training_data"]["hash"] == dataset_meta["hash"]
    assert meta["training_config"]["training"]["seed"] == 3
    assert meta["training_config"]["training"]["max_epochs"] == 15  # --quick
    table = meta["hyperparameters"]  # the paper's Table I
    assert table["initial_neurons"] == [3, 3, 2] and table["maximum_structure_change"] == 1
    assert (
        table["training_times_for_one_nn"] == 1 and table["epochs"] == 15 and table["number_of_layers"] == 3
    )
    assert meta["validation_error"] == meta["errors"]["validation_mse"]
    assert meta["test_error"] == meta["errors"]["test_mse"]
    assert {"validation_mse", "test_mse", "train_mse"} <= set(meta["errors"])
    assert len(meta["structure_search"]) == 2
    # input_ranges are the training rows' [min, max]
    ds = load_dataset(dataset_dir)
    train_rows = np.isin(ds.drive_id, meta["training_data"]["drives"]["train"])
    ranges = np.asarray(meta["input_ranges"])
    assert ranges.shape == (len(ds.features), 2)
    assert np.all(ranges[:, 0] >= ds.inputs[train_rows].min(axis=0) - 1e-12)
    assert np.all(ranges[:, 1] <= ds.inputs[train_rows].max(axis=0) + 1e-12)
    net = Network.load(out)
    assert net.features == ds.features
    # an existing output folder is refused, then replaced whole with --force
    with pytest.raises(InputError, match="exists"):
        _train(dataset_dir, out, small_config_file)
    (out / "stale.txt").write_text("old")
    _train(dataset_dir, out, small_config_file, force=True)
    assert not (out / "stale.txt").exists()


def test_train_command_bad_inputs_write_nothing(tmp_path, small_config_file) -> None:
    out = tmp_path / "policy"
    with pytest.raises(InputError, match="does not exist"):
        _train(tmp_path / "nope", out, None)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_shipped_toml_documents_every_key() -> None:
    from importlib import resources

    data = tomllib.loads(resources.files("hevmpc.learn").joinpath("default_train.toml").read_text())
    TrainConfig.model_validate(data)


def test_hevmpc_train_then_export_as_the_program_runs_them(
    dataset_dir, small_config_file, tmp_path, capsys
) -> None:
    """``hevmpc train`` and ``hevmpc export`` through the program's own entry point: a policy
    folder that loads, then its network as ONNX that passed its parity check."""
    from hevmpc.cli import main

    out = tmp_path / "p"
    train = ["train", "--data", str(dataset_dir), "--config", str(small_config_file), "--quick"]
    with pytest.raises(SystemExit) as done:
        main([*train, "--out", str(out)])
    assert done.value.code == 0
    assert "trained" in capsys.readouterr().out
    assert Network.load(out).horizon == HORIZON
    onnx = tmp_path / "onnx"
    with pytest.raises(SystemExit) as done:
        main(["export", "--policy", str(out), "--format", "onnx", "--out", str(onnx)])
    assert done.value.code == 0
    report = json.loads((onnx / "export.json").read_text())
    assert report["files"] == ["policy.onnx"] and report["parity"]["passed"] is True


def test_train_policy_selects_the_papers_inputs(tmp_path, small_config_file) -> None:
    frame, meta = smooth_dataset(5, 40, HORIZON, np.random.default_rng(2))
    frame["speed_mps"] = np.abs(frame["accel_0"]) * 3.0
    meta["features"] = [*meta["features"], "speed_mps"]
    write_dataset(tmp_path / "ds", frame, meta)
    paper = train_policy(tmp_path / "ds", tmp_path / "paper", config=small_config_file, quick=True)
    assert paper["features"] == ["soc", "accel_0", "accel_1", "accel_2"]
    assert isinstance(paper["validation_error"], float) and isinstance(paper["test_error"], float)
    everything = load_train_config(small_config_file)
    everything = everything.model_copy(
        update={"inputs": everything.inputs.model_copy(update={"features": "all"})}
    )
    full = train_policy(tmp_path / "ds", tmp_path / "all", config=everything, quick=True)
    assert full["features"] == meta["features"]
    named = everything.model_copy(
        update={"inputs": everything.inputs.model_copy(update={"features": ["warp"]})}
    )
    with pytest.raises(InputError, match="unknown feature 'warp'"):
        train_policy(tmp_path / "ds", tmp_path / "bad", config=named, quick=True)
    assert not (tmp_path / "bad").exists()
    # the --features option: "all", "paper" or comma-separated names over any config
    picked = train_policy(
        tmp_path / "ds", tmp_path / "picked", config=small_config_file, quick=True, features="soc, accel_1"
    )
    assert picked["features"] == ["soc", "accel_1"]


def _classes(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two inputs, two 0 / 1 outputs: a line's side and its complement (a little label noise)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n, 2))
    side = (x[:, 0] + 0.5 * x[:, 1] > 0.1).astype(float)
    flip = rng.random(n) < 0.03
    side[flip] = 1.0 - side[flip]
    return x, np.stack([side, 1.0 - side], axis=1)


@pytest.mark.parametrize("optimizer", ["lm", "adam"])
def test_logistic_loss_classifies_and_reports_its_cross_entropy(optimizer) -> None:
    """Either optimiser on the weighted cross-entropy: logits that classify the validation rows,
    curves that are the loss itself (output 0 weighted as given), and LM's training loss never up."""
    from hevmpc.learn.training import Problem, train_one

    weight = np.array([10.0, 1.0])
    problem = Problem.from_numpy(
        _classes(600, 1), _classes(300, 2), np.ones(2), loss="logistic", output_weight=weight
    )
    config = default_train_config().training
    lm = config.lm.model_copy(update={"patience": 10})
    adam = config.adam.model_copy(update={"learning_rate": 0.02})
    run = train_one(optimizer, [2, 6, 2], problem, lm, adam, 120, seed=3)
    out = forward(run.layout, run.theta, problem.x_val)
    accuracy = float(((out >= 0.0) == (problem.y_val == 1.0)).double().mean())
    assert accuracy > 0.9
    p = torch.sigmoid(out).numpy()
    y = problem.y_val.numpy()
    ce = -(y * np.log(p) + (1.0 - y) * np.log(1.0 - p)) * weight
    assert run.validation_mse == pytest.approx(float(ce.mean()), rel=1e-9)
    assert run.validation_mse < 0.5 * run.curves["validation"][0]
    if optimizer == "lm":
        train = np.array(run.curves["train"])
        assert (np.diff(train) <= 1e-12).all()
    with pytest.raises(ValueError, match="unknown loss"):
        Problem.from_numpy(_classes(10, 1), _classes(10, 2), np.ones(2), loss="hinge")


def test_a_logistic_network_is_trained_on_its_targets_as_they_are(dataset, small) -> None:
    """train_network(loss="logistic"): outputs are logits (no output normalisation), errors those
    of the sigmoids; targets that are not 0 / 1 are refused."""
    from dataclasses import replace

    labels = (dataset.targets > np.median(dataset.targets, axis=0)).astype(float)
    binary = replace(dataset, targets=labels)
    config = small.model_copy(
        update={
            "structure": small.structure.model_copy(update={"max_growth": 0, "trainings_per_structure": 1})
        }
    )
    result = train_network(binary, config, loss="logistic")
    net = result.network
    assert np.array_equal(net.y_center, np.zeros(HORIZON)) and np.array_equal(net.y_gain, np.ones(HORIZON))
    e = result.errors
    assert 0.0 <= e["test_mae"] <= 1.0 and e["test_mse"] < e["test_mse_mean_predictor"]
    with pytest.raises(InputError, match="0 / 1 targets"):
        train_network(dataset, config, loss="logistic")
