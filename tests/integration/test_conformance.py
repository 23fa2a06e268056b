"""Every strategy passes the same conformance checks (Gymnasium's check_env, for policies)."""

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.errors import InputError
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate

CONFORMING = ["rule", "ecms", "aecms", "nmpc", "dnn", "dp"]
_DNN_DIR: list = []


def build(name, vehicle, cycle=None):
    """The strategy for a drive: DP is solved for the drive it replays; the DNN is a tiny network
    trained on ECMS runs of the conformance cycles (the ``dnn_policy`` fixture)."""
    if name == "dp":
        return make_policy(name, vehicle, cycle=cycle)
    if name == "dnn":
        return make_policy(name, vehicle, policy_dir=_DNN_DIR[0])
    return make_policy(name, vehicle)


@pytest.fixture(scope="module")
def cycles():
    return urban_cycle(225, 12.0, "a"), urban_cycle(150, 18.0, "b")


@pytest.fixture(scope="module", autouse=True)
def dnn_policy(cycles, tmp_path_factory):
    """A small network (the quick budget, one structure) on ECMS runs of both cycles from SOC
    0.45 to 0.75, so every conformance input lies inside its training ranges."""
    from hevmpc.learn.dataset import write_dataset
    from hevmpc.learn.synthetic import ecms_dataset
    from hevmpc.learn.train import train_policy

    root = tmp_path_factory.mktemp("dnn")
    frame, meta = ecms_dataset(list(cycles), [0.45, 0.55, 0.65, 0.75], horizon=10)
    write_dataset(root / "data", frame, meta)
    config = root / "small.toml"
    config.write_text(
        "[structure]\ninitial_hidden = [6, 5, 4]\nmax_growth = 0\ntrainings_per_structure = 1\n"
    )
    train_policy(root / "data", root / "policy", config=config, quick=True, features="paper")
    _DNN_DIR[:] = [root / "policy"]
    yield
    _DNN_DIR.clear()


@pytest.mark.parametrize("name", CONFORMING)
def test_deterministic(vehicle, cycles, name):
    a = simulate(cycles[0], build(name, vehicle, cycles[0]))
    b = simulate(cycles[0], build(name, vehicle, cycles[0]))
    assert np.array_equal(a["u_request"], b["u_request"])
    assert np.array_equal(a["soc"], b["soc"])


@pytest.mark.parametrize("name", CONFORMING)
def test_outputs_in_range_and_no_fallbacks(vehicle, cycles, name):
    t = simulate(cycles[1], build(name, vehicle, cycles[1]), soc0=0.45)
    assert np.all(np.isfinite(t["u_request"]))
    assert np.all((t["u_request"] >= 0) & (t["u_request"] <= 1))
    assert int(t["fallback"].sum()) == 0


@pytest.mark.parametrize("name", CONFORMING)
def test_no_state_across_reset(vehicle, cycles, name):
    if name == "dp":  # a DP policy belongs to its drive: it refuses another, and replays its own again
        policy = build(name, vehicle, cycles[0])
        first = simulate(cycles[0], policy)
        with pytest.raises(InputError):
            simulate(cycles[1], policy)
        assert np.array_equal(simulate(cycles[0], policy)["u_request"], first["u_request"])
        return
    policy = build(name, vehicle)
    simulate(cycles[0], policy, soc0=0.7)
    reused = simulate(cycles[1], policy)
    fresh = simulate(cycles[1], build(name, vehicle))
    assert np.array_equal(reused["u_request"], fresh["u_request"])
