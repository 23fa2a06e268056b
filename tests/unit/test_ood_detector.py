"""The Mahalanobis out-of-distribution detector: its calibration to a false-alarm rate, that it
sees combinations the per-feature box cannot, its storage in POLICY_DIR, the policy's takeovers by
cause, and the PIL's C port deciding as the Python policy does."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.learn.train import fit_distance_detector
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.features import FeatureExtractor, paper_features
from hevmpc.policies.network import Network, random_network
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.sim.simulator import preview_windows, simulate
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 10
RATE = 0.005


def correlated(rng: np.random.Generator, n: int) -> np.ndarray:
    """Two strongly correlated inputs and a free one, inside [-1, 1]."""
    a = rng.uniform(-0.9, 0.9, n)
    return np.column_stack([a, a + rng.normal(0, 0.03, n), rng.uniform(-1, 1, n)])


def test_threshold_gives_the_stated_false_alarm_rate() -> None:
    rng = np.random.default_rng(0)
    detector = fit_distance_detector(correlated(rng, 4000), correlated(rng, 4000), 1e-4, RATE)
    assert detector.info["validation_alarm_rate"] <= RATE
    assert detector.info["validation_alarm_rate"] > RATE / 2
    z = correlated(rng, 20000) - detector.mean
    fresh = np.mean(np.einsum("ij,jk,ik->i", z, detector.precision, z) > detector.threshold)
    assert fresh == pytest.approx(RATE, abs=0.004)


def test_a_combination_inside_the_box_is_flagged() -> None:
    rng = np.random.default_rng(1)
    detector = fit_distance_detector(correlated(rng, 4000), correlated(rng, 1000), 1e-4, RATE)
    inside = np.array([0.5, 0.5, 0.0])  # the training inputs' pattern
    crossed = np.array([0.5, -0.5, 0.0])  # each feature within its range, the pair never seen
    for x, far in ((inside, False), (crossed, True)):
        z = x - detector.mean
        assert bool(z @ detector.precision @ z > detector.threshold) is far


def feature_rows(vehicle: Vehicle, socs: tuple[float, ...]) -> np.ndarray:
    """Paper features of the traction steps of UDDS at the given SOCs."""
    demand = vehicle.demand(standard_cycle("udds"))
    drive = Plant(vehicle).prepare(demand)
    windows = preview_windows(demand, HORIZON)
    extract = FeatureExtractor(paper_features(HORIZON))
    rows = []
    for soc in socs:
        for k in range(demand.n_steps):
            if drive.moving[k] and drive.td[k] > 0:
                obs = Observation(
                    k,
                    soc,
                    float(demand.speed_mps[k]),
                    float(demand.accel_mps2[k]),
                    drive.td[k],
                    drive.wm[k],
                    drive.we[k],
                    float(demand.engine_max_torque_nm[k]),
                    float(demand.motor_max_torque_nm[k]),
                    drive.moving[k],
                    Preview(windows, k),
                )
                rows.append(extract(obs, np.empty(len(extract.names))))
    return np.array(rows)


@pytest.fixture(scope="module")
def vehicle() -> Vehicle:
    return Vehicle.default()


@pytest.fixture(scope="module")
def policy_dir(vehicle, tmp_path_factory):
    """A random network with a detector fitted on UDDS features (the box is wide: every
    takeover on UDDS is the distance's)."""
    x = feature_rows(vehicle, (0.5, 0.6, 0.7))
    ranges = np.array([(0.3, 0.9)] + [(-4.0, 4.0)] * HORIZON)
    network = random_network(paper_features(HORIZON), HORIZON, (8, 6), ranges, np.random.default_rng(2))
    x_n = network.normalise(x)
    detector = fit_distance_detector(x_n[::2], x_n[1::2], 1e-2, RATE)
    network = Network(
        **{
            **network.__dict__,
            "info": {"ood_margin": 0.1, "ood": {"method": "mahalanobis", **detector.info}},
        },
    )
    network = Network(**{**network.__dict__, "ood_mean": detector.mean, "ood_precision": detector.precision})
    path = tmp_path_factory.mktemp("ood") / "policy"
    path.mkdir()
    network.save(path)
    return path


def test_the_detector_is_stored_and_the_folded_distance_equals_it(vehicle, policy_dir) -> None:
    network = Network.load(policy_dir)
    assert network.ood_mean is not None and network.ood_precision is not None
    policy = NeuralPolicy(vehicle, policy_dir=policy_dir)
    assert policy.ood_method == "mahalanobis"
    x = feature_rows(vehicle, (0.45,))[::17]
    expected = network.distance_sq(x)
    got = np.array([policy.distance_sq(row) for row in x])
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10)


def test_policy_counts_takeovers_by_cause(vehicle, policy_dir) -> None:
    cycle = standard_cycle("udds")
    settings = simulate(cycle, NeuralPolicy(vehicle, policy_dir=policy_dir), soc0=0.6).policy_settings
    box_only = simulate(cycle, NeuralPolicy(vehicle, policy_dir=policy_dir, ood="box"), soc0=0.6)
    assert settings["ood"] == "mahalanobis"
    assert settings["fallbacks_box"] == 0
    # calibrated at 0.5 % on half of these very steps: a few alarms, not many
    distance = int(str(settings["fallbacks_distance"]))
    assert 0 < distance < 0.02 * cycle.n_steps
    assert settings["out_of_range_fallbacks"] == settings["fallbacks_distance"]
    assert box_only.policy_settings["fallbacks_distance"] == 0
    # far from the SOCs it was fitted on, the distance takes over
    low = simulate(cycle, NeuralPolicy(vehicle, policy_dir=policy_dir), soc0=0.42).policy_settings
    assert int(str(low["fallbacks_distance"])) > distance


def test_a_policy_without_the_detector_refuses_mahalanobis(vehicle, tmp_path) -> None:
    ranges = np.array([(0.3, 0.9)] + [(-4.0, 4.0)] * HORIZON)
    network = random_network(paper_features(HORIZON), HORIZON, (4,), ranges, np.random.default_rng(0))
    network.save(tmp_path)
    assert NeuralPolicy(vehicle, policy_dir=tmp_path).ood_method == "box"
    with pytest.raises(InputError, match="mahalanobis"):
        NeuralPolicy(vehicle, policy_dir=tmp_path, ood="mahalanobis")


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_the_pil_port_decides_as_the_python_policy(vehicle, policy_dir, tmp_path) -> None:
    from hevmpc.pil import toolchain
    from hevmpc.pil.controllers import controller
    from hevmpc.pil.process import ControllerProcess

    ctrl = controller("dnn", vehicle, policy_dir)
    assert "PIL_DNN_DISTANCE_GUARD 1" in ctrl.files["pil_dnn_data.h"]
    built = toolchain.build(
        toolchain.toolchain("host"), ctrl.files, tmp_path, ctrl.harness_sources, ctrl.controller_sources
    )
    python = ctrl.python_policy
    assert isinstance(python, NeuralPolicy)
    demand = vehicle.demand(standard_cycle("udds"))
    drive = Plant(vehicle).prepare(demand)
    windows = preview_windows(demand, ctrl.horizon)
    with ControllerProcess(
        [str(built.binary)], ctrl.layout, stderr_path=tmp_path / "stderr", cwd=tmp_path, timeout_s=20
    ) as process:
        process.reset()
        python.reset()
        for soc in (0.4, 0.6):
            for k in range(0, demand.n_steps, 3):
                obs = Observation(
                    k,
                    soc,
                    float(demand.speed_mps[k]),
                    float(demand.accel_mps2[k]),
                    drive.td[k],
                    drive.wm[k],
                    drive.we[k],
                    float(demand.engine_max_torque_nm[k]),
                    float(demand.motor_max_torque_nm[k]),
                    drive.moving[k],
                    Preview(windows, k),
                )
                reply = process.step(ctrl.layout.pack_observation(obs))
                decision = python.decide(obs)
                assert reply.fallback == decision.fallback, (soc, k)
                assert abs(reply.u - decision.u) <= ctrl.tolerance, (soc, k)
    assert python.fallbacks_by_cause["distance"] > 10
