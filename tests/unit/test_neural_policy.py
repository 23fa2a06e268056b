"""NeuralPolicy: torch-free loading, the NumPy fast path, the safety layer and the OOD guard."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.policies import Observation, Preview, make_policy
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import WEIGHTS_FILE, Network, random_network
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.policies.rule import RulePolicy
from hevmpc.sim.simulator import preview_windows, simulate
from hevmpc.vehicle.plant import Plant

HORIZON = 10


def save_random_policy(path, soc_range=(0.4, 0.8), accel_range=(-3.0, 3.0), seed=0, ood_margin=0.1):
    ranges = np.array([soc_range] + [accel_range] * HORIZON)
    network = random_network(
        paper_features(HORIZON),
        HORIZON,
        (6, 5, 4),
        ranges,
        np.random.default_rng(seed),
        {"ood_margin": ood_margin},
    )
    path.mkdir(parents=True, exist_ok=True)
    network.save(path)
    return path


def observations(vehicle, cycle_name: str, soc: float):
    """Observations of every step of a cycle at a given SOC, built as the simulator builds them."""
    cycle = standard_cycle(cycle_name)
    demand = vehicle.demand(cycle)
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


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return save_random_policy(tmp_path_factory.mktemp("policy") / "p")


def test_loading_and_deciding_need_no_torch(policy_dir) -> None:
    script = f"""
import sys
sys.modules["torch"] = None  # any import of torch now fails
from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle
policy = make_policy("dnn", Vehicle.default(), policy_dir={str(policy_dir)!r}, horizon={HORIZON})
run = simulate(standard_cycle("udds"), policy, horizon={HORIZON})
assert run.steps > 1000
assert not any(name == "torch" or name.startswith("torch.") for name in sys.modules if sys.modules[name])
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_features_and_fast_path_match_the_network(vehicle, policy_dir) -> None:
    policy = NeuralPolicy(vehicle, policy_dir=policy_dir, horizon=HORIZON, ood_margin=10.0)
    network = Network.load(policy_dir)
    n = 0
    for obs in observations(vehicle, "udds", 0.61):
        if not obs.moving or obs.demand_torque_nm <= 0:
            continue
        x = policy.features(obs, np.empty(network.n_inputs)).copy()
        np.testing.assert_array_equal(x, [obs.soc, *obs.preview.accel_mps2[:HORIZON]])
        u_fast = policy.network_u0(x)
        np.testing.assert_allclose(u_fast, network.forward(x)[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(policy.network_output(x[None, :])[0], network.forward(x), atol=0)
        n += 1
    assert n > 500


def test_braking_and_standstill_do_not_call_the_network(vehicle, policy_dir) -> None:
    policy = NeuralPolicy(vehicle, policy_dir=policy_dir, horizon=HORIZON, backend="numpy")

    def fail(x):
        raise AssertionError("network called")

    policy.network_u0 = fail  # type: ignore[method-assign]
    idle = [o for o in observations(vehicle, "udds", 0.6) if not o.moving or o.demand_torque_nm <= 0]
    assert len(idle) > 100
    assert all(policy.decide(o).u == 1.0 and not policy.decide(o).fallback for o in idle)


@pytest.mark.parametrize("raw", [-1e6, -0.3, 0.0, 0.4, 1.0, 1.7, 1e9, math.nan, math.inf, -math.inf])
def test_safety_layer_keeps_model_soc_and_limits(vehicle, policy_dir, raw) -> None:
    model = vehicle.control_model
    policy = NeuralPolicy(vehicle, policy_dir=policy_dir, horizon=HORIZON, ood_margin=100.0, backend="numpy")
    policy.network_u0 = lambda x: raw  # type: ignore[method-assign]
    grid = np.linspace(0.0, 1.0, 401)
    checked = 0
    for soc in (
        model.soc_lower,
        model.soc_lower + 2e-4,
        0.41,
        0.6,
        0.79,
        model.soc_upper - 2e-4,
        model.soc_upper,
    ):
        for obs in list(observations(vehicle, "wltc3", soc))[::7]:
            td = obs.demand_torque_nm
            if not obs.moving or td <= 0:
                continue
            decision = policy.decide(obs)
            u = decision.u
            assert 0.0 <= u <= 1.0
            u_hi = min(1.0, obs.engine_max_torque_nm / td)
            u_lo = max(0.0, 1.0 - obs.motor_max_torque_nm / td)
            if u_lo <= u_hi:
                assert u_lo - 1e-12 <= u <= u_hi + 1e-12

            def admissible(v, td=td, obs=obs):
                pb = model.battery_power_w((1.0 - v) * td, obs.motor_speed_radps)
                s = model.soc_next(obs.soc, pb)
                return (np.abs(pb) <= model.power_limit_w) & (s >= model.soc_lower) & (s <= model.soc_upper)

            candidates = grid[(grid >= u_lo) & (grid <= u_hi)]
            if u_lo <= u_hi and np.any(admissible(candidates)):
                assert admissible(np.array([u]))[0], (soc, obs.step, raw, u)
                checked += 1
    assert checked > 300
    if not raw > 0.4:  # much motor torque at SOC_lower: the projection must have acted
        assert policy.projections > 0


def test_out_of_range_inputs_fall_back_to_the_rule(vehicle, tmp_path) -> None:
    path = save_random_policy(tmp_path / "narrow", soc_range=(0.55, 0.65), ood_margin=0.1)
    policy = NeuralPolicy(vehicle, policy_dir=path, horizon=HORIZON)
    rule = RulePolicy(vehicle)
    traction = [o for o in observations(vehicle, "udds", 0.70) if o.moving and o.demand_torque_nm > 0]
    for obs in traction[:50]:
        decision = policy.decide(obs)
        assert decision.fallback
        assert decision.u == policy.safe_split(rule.decide(obs).u, obs)
    assert policy.fallbacks == 50
    policy.reset()
    assert policy.fallbacks == 0
    # 0.655 is beyond the range [0.55, 0.65] but within its 10 % margin: the network decides
    inside = next(o for o in observations(vehicle, "udds", 0.655) if o.moving and o.demand_torque_nm > 0)
    assert not policy.decide(inside).fallback
    # in closed loop the simulator counts the same fallbacks
    run = simulate(standard_cycle("udds"), policy, soc0=0.75, horizon=HORIZON)
    summary = run.summary()
    assert summary["fallbacks"] == policy.fallbacks > 0
    assert policy.describe()["out_of_range_fallbacks"] == policy.fallbacks


def test_bad_policy_folders_are_input_errors(vehicle, tmp_path, policy_dir) -> None:
    with pytest.raises(InputError, match="needs a trained policy folder"):
        make_policy("dnn", vehicle, policy_dir=None, horizon=HORIZON)
    with pytest.raises(InputError, match="does not exist"):
        NeuralPolicy(vehicle, policy_dir=tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"policy\.json: missing"):
        NeuralPolicy(vehicle, policy_dir=tmp_path / "empty")
    with pytest.raises(InputError, match="reads a preview of 10 steps"):
        NeuralPolicy(vehicle, policy_dir=policy_dir, horizon=5)

    broken = save_random_policy(tmp_path / "no-weights")
    (broken / WEIGHTS_FILE).unlink()
    with pytest.raises(InputError, match=r"weights\.npz: missing"):
        NeuralPolicy(vehicle, policy_dir=broken)

    keyless = save_random_policy(tmp_path / "keyless")
    meta = json.loads((keyless / "policy.json").read_text())
    del meta["input_ranges"]
    (keyless / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"missing key.*input_ranges"):
        NeuralPolicy(vehicle, policy_dir=keyless)

    shapes = save_random_policy(tmp_path / "shapes")
    meta = json.loads((shapes / "policy.json").read_text())
    meta["features"] = meta["features"][:-1]
    meta["input_ranges"] = meta["input_ranges"][:-1]
    (shapes / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="do not chain"):
        NeuralPolicy(vehicle, policy_dir=shapes)

    (shapes / "policy.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        NeuralPolicy(vehicle, policy_dir=shapes)


def test_a_policy_for_another_vehicle_is_refused(vehicle, tmp_path) -> None:
    """policy.json names the vehicle whose NMPC labelled the data; another vehicle is refused."""
    path = save_random_policy(tmp_path / "p")
    meta = json.loads((path / "policy.json").read_text())
    meta["vehicle"] = {"name": "heavier", "content_sha256": "0" * 64}
    (path / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="trained for another vehicle"):
        NeuralPolicy(vehicle, path)
    assert NeuralPolicy(vehicle, path, allow_other_vehicle=True).network.info["vehicle"]["name"] == "heavier"
    meta["vehicle"]["content_sha256"] = vehicle.content_hash
    (path / "policy.json").write_text(json.dumps(meta))
    NeuralPolicy(vehicle, path)  # its own vehicle
