"""NeuralPolicy's compiled back end: the same decisions as NumPy to 1e-12, and the fallback to it."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.policies import nmpc_compiled
from hevmpc.policies.base import PREVIEW_FIELDS, Decision, Observation, Preview
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import minmax_normalisation, random_network
from hevmpc.policies.neural import BACKEND_ENV, NeuralPolicy
from hevmpc.sim.simulator import preview_windows, simulate
from hevmpc.vehicle.plant import Plant

HORIZON = 10
TOLERANCE = 1e-12
ALL_FEATURES = [
    *paper_features(HORIZON),
    "speed_mps",
    *(f"demand_torque_{i}" for i in range(HORIZON)),
    *(f"speed_{i}" for i in range(HORIZON)),
]
"""The default study's 32 inputs (``hevmpc.data.collect.default_features``)."""


def _ranges(features: list[str], soc_range: tuple[float, float]) -> np.ndarray:
    spans = {
        "soc": soc_range,
        "accel": (-3.0, 3.0),
        "speed": (0.0, 30.0),
        "demand": (-50.0, 250.0),
        "engine": (0.0, 500.0),
        "motor": (0.0, 800.0),
    }
    return np.array([spans[name.split("_")[0]] for name in features])


def save_policy(path, features, hidden=(25, 25, 15), seed=0, mahalanobis=False, soc_range=(0.42, 0.78)):
    """A random network over plausible ranges; with the Mahalanobis detector fitted to random
    inputs in those ranges (its threshold then refuses a share of them)."""
    rng = np.random.default_rng(seed)
    ranges = _ranges(features, soc_range)
    info: dict = {"ood_margin": 0.1}
    network = random_network(features, HORIZON, hidden, ranges, rng, info)
    if mahalanobis:
        center, gain = minmax_normalisation(ranges.T)
        x = rng.uniform(ranges[:, 0], ranges[:, 1], size=(400, len(features)))
        z = (x - center) * gain
        precision = np.linalg.inv(np.cov(z.T) + 0.01 * np.eye(len(features)))
        network = dataclasses.replace(
            network,
            ood_mean=z.mean(axis=0),
            ood_precision=precision,
            info={**info, "ood": {"method": "mahalanobis", "threshold": float(len(features))}},
        )
    path.mkdir(parents=True, exist_ok=True)
    network.save(path)
    return path


def pair(vehicle, path, **kwargs) -> tuple[NeuralPolicy, NeuralPolicy]:
    numpy_policy = NeuralPolicy(vehicle, policy_dir=path, horizon=HORIZON, backend="numpy", **kwargs)
    c_policy = NeuralPolicy(vehicle, policy_dir=path, horizon=HORIZON, backend="auto", **kwargs)
    if c_policy.backend != "c":
        pytest.skip(f"no compiled back end here: {c_policy.compiled}")
    return numpy_policy, c_policy


def drive_observations(vehicle, cycle_name: str, soc: float):
    demand = vehicle.demand(standard_cycle(cycle_name))
    drive = Plant(vehicle).prepare(demand)
    windows = preview_windows(demand, HORIZON)
    for k in range(demand.n_steps):
        yield Observation(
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


def random_observations(vehicle, n: int, seed: int):
    """Observations of random states: in and far outside the training ranges, near the SOC bounds,
    demands beyond both machines, NaN in a scalar or a preview element now and then."""
    rng = np.random.default_rng(seed)
    model = vehicle.control_model
    windows = {
        "accel_mps2": rng.normal(0.0, 1.5, (n, HORIZON)),
        "speed_mps": rng.uniform(-2.0, 40.0, (n, HORIZON)),
        "demand_torque_nm": rng.uniform(-100.0, 400.0, (n, HORIZON)),
        "motor_speed_radps": rng.uniform(0.0, 600.0, (n, HORIZON)),
        "engine_speed_radps": rng.uniform(0.0, 600.0, (n, HORIZON)),
    }
    for name in PREVIEW_FIELDS[5:]:
        windows[name] = np.ones((n, HORIZON))
    nan_rows = rng.random(n) < 0.03
    windows["accel_mps2"][nan_rows, rng.integers(0, HORIZON, nan_rows.sum())] = math.nan
    socs = rng.choice([model.soc_lower, model.soc_lower + 1e-4, 0.45, 0.6, 0.77, model.soc_upper], n)
    for k in range(n):
        soc = float(socs[k]) if rng.random() > 0.02 else math.nan
        td = float(windows["demand_torque_nm"][k, 0])
        yield Observation(
            k,
            soc,
            float(windows["speed_mps"][k, 0]),
            float(windows["accel_mps2"][k, 0]),
            td,
            float(windows["motor_speed_radps"][k, 0]),
            float(windows["engine_speed_radps"][k, 0]),
            float(rng.uniform(20.0, 200.0)),
            float(rng.uniform(20.0, 150.0)),
            bool(rng.random() > 0.1),
            Preview(windows, k),
        )


def assert_same_decisions(numpy_policy, c_policy, observations) -> int:
    n = 0
    for obs in observations:
        a, b = numpy_policy.decide(obs), c_policy.decide(obs)
        assert a.fallback == b.fallback, obs
        assert abs(a.u - b.u) <= TOLERANCE, (obs.step, a.u, b.u)
        n += 1
    assert numpy_policy.fallbacks == c_policy.fallbacks
    assert numpy_policy.fallbacks_by_cause == c_policy.fallbacks_by_cause
    assert numpy_policy.projections == c_policy.projections
    return n


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    root = tmp_path_factory.mktemp("compiled")
    return {
        "paper": save_policy(root / "paper", paper_features(HORIZON), hidden=(6, 5, 4), soc_range=(0.5, 0.7)),
        "all": save_policy(root / "all", ALL_FEATURES),
        "mahalanobis": save_policy(root / "maha", ALL_FEATURES, seed=1, mahalanobis=True),
        "scalars": save_policy(  # no preview at all, the step's scalars in another order
            root / "scalars",
            ["engine_speed_radps", "soc", "accel_mps2", "motor_speed_radps"],
            hidden=(7, 3),
            soc_range=(0.5, 0.7),
        ),
    }


@pytest.mark.parametrize("kind", ["paper", "all", "mahalanobis", "scalars"])
def test_real_observations_decide_the_same(vehicle, policies, kind) -> None:
    numpy_policy, c_policy = pair(vehicle, policies[kind])
    model = vehicle.control_model
    for cycle in ("udds", "wltc3"):
        for soc in (model.soc_lower + 1e-4, 0.45, 0.6, 0.79, model.soc_upper):
            assert_same_decisions(numpy_policy, c_policy, drive_observations(vehicle, cycle, soc))
    # the data covers the cases: the guard refused steps, the safety layer moved others
    assert c_policy.fallbacks > 0 and c_policy.projections > 0
    if kind == "mahalanobis":
        assert c_policy.fallbacks_by_cause["distance"] > 0


@pytest.mark.parametrize("kind", ["paper", "all", "mahalanobis", "scalars"])
def test_random_observations_decide_the_same(vehicle, policies, kind) -> None:
    # a wide margin lets the network decide far outside its ranges too (and the clamps act)
    numpy_policy, c_policy = pair(vehicle, policies[kind], ood_margin=3.0)
    assert assert_same_decisions(numpy_policy, c_policy, random_observations(vehicle, 4000, seed=7)) == 4000
    assert c_policy.fallbacks > 0 and c_policy.projections > 0
    numpy_policy, c_policy = pair(vehicle, policies[kind])
    assert_same_decisions(numpy_policy, c_policy, random_observations(vehicle, 2000, seed=8))


@pytest.mark.parametrize("raw", [-1e6, -0.3, 0.0, 0.4, 1.0, 1.7, 1e9, math.nan, math.inf, -math.inf])
def test_the_compiled_safety_layer_clamps_as_numpy_does(vehicle, policies, raw) -> None:
    numpy_policy, c_policy = pair(vehicle, policies["paper"])
    model = vehicle.control_model
    assert c_policy._step is not None
    counts = bytearray(8)
    for soc in (model.soc_lower, model.soc_lower + 2e-4, 0.6, model.soc_upper - 2e-4, model.soc_upper):
        for obs in list(drive_observations(vehicle, "wltc3", soc))[::5]:
            expected = numpy_policy.safe_split(raw, obs)
            assert abs(c_policy._step.safe_split(raw, obs, counts) - expected) <= TOLERANCE
    assert int.from_bytes(counts, "little" if np.little_endian else "big") == numpy_policy.projections


def test_closed_loop_runs_agree(vehicle, policies) -> None:
    numpy_policy, c_policy = pair(vehicle, policies["all"], ood_margin=0.5)
    for soc0 in (0.45, 0.75):
        a = simulate(standard_cycle("udds"), numpy_policy, soc0=soc0, horizon=HORIZON)
        b = simulate(standard_cycle("udds"), c_policy, soc0=soc0, horizon=HORIZON)
        np.testing.assert_allclose(b.to_dataframe()["u"], a.to_dataframe()["u"], rtol=0, atol=TOLERANCE)
        assert a.summary()["fallbacks"] == b.summary()["fallbacks"]
    assert c_policy.describe()["safety_projections"] == numpy_policy.describe()["safety_projections"]
    described = c_policy.describe()
    assert described["backend"] == "c" and described["backend_requested"] == "auto"
    assert str(described["compiled"]).startswith(("built:", "cache:"))
    assert numpy_policy.describe()["backend"] == "numpy"


def test_decisions_made_in_c_are_decisions(vehicle, policies) -> None:
    numpy_policy, c_policy = pair(vehicle, policies["all"], ood_margin=3.0)
    assert c_policy._step is not None and c_policy._step.decisions_in_c
    obs = next(o for o in drive_observations(vehicle, "udds", 0.6) if o.moving and o.demand_torque_nm > 0)
    made = c_policy.decide(obs)
    assert type(made) is Decision and made == Decision(made.u)
    assert not made.fallback and made.engine_on is None
    assert abs(made.u - numpy_policy.decide(obs).u) <= TOLERANCE
    with pytest.raises(dataclasses.FrozenInstanceError):
        made.u = 0.5  # type: ignore[misc]


def test_a_pickled_policy_loads_its_step_again(vehicle, policies) -> None:
    numpy_policy, c_policy = pair(vehicle, policies["all"])
    observations = list(drive_observations(vehicle, "udds", 0.45))
    assert_same_decisions(numpy_policy, c_policy, observations[:300])
    data = pickle.dumps(c_policy)
    assert b"_hevmpc_dnn_" not in data  # the extension module is not pickled by name
    restored = pickle.loads(data)
    assert restored.backend == "c" and restored.fallbacks == c_policy.fallbacks
    assert restored.projections == c_policy.projections
    assert_same_decisions(numpy_policy, restored, observations[300:])


def test_a_second_policy_loads_the_cached_library(vehicle, policies) -> None:
    _, first = pair(vehicle, policies["paper"])
    second = NeuralPolicy(vehicle, policy_dir=policies["paper"], horizon=HORIZON, backend="c")
    assert second.compiled.startswith("cache:") and second.compiled.endswith(first.compiled.split(":", 1)[1])


def test_without_a_compiler_auto_falls_back_and_c_is_a_clear_error(
    vehicle, tmp_path, monkeypatch, policies
) -> None:
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path / "empty-cache"))
    monkeypatch.setattr(nmpc_compiled, "find_compiler", lambda: None)
    policy = NeuralPolicy(vehicle, policy_dir=policies["paper"], horizon=HORIZON)
    assert policy.backend == "numpy" and policy.backend_requested == "auto"
    assert "no C compiler" in str(policy.describe()["compiled"])
    obs = next(o for o in drive_observations(vehicle, "udds", 0.6) if o.moving and o.demand_torque_nm > 0)
    assert 0.0 <= policy.decide(obs).u <= 1.0
    with pytest.raises(InputError, match=r"backend 'c' unavailable \(CompileError: no C compiler") as error:
        NeuralPolicy(vehicle, policy_dir=policies["paper"], horizon=HORIZON, backend="c")
    assert "\n" not in str(error.value)


def test_backend_choice(vehicle, monkeypatch, policies) -> None:
    with pytest.raises(InputError, match="backend 'fortran': one of auto, numpy, c"):
        NeuralPolicy(vehicle, policy_dir=policies["paper"], backend="fortran")
    monkeypatch.setenv(BACKEND_ENV, "numpy")
    policy = NeuralPolicy(vehicle, policy_dir=policies["paper"])
    assert policy.backend == "numpy" and policy.compiled == "not requested"
    assert NeuralPolicy(vehicle, policy_dir=policies["paper"], backend="auto").backend_requested == "auto"
