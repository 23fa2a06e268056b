"""Every strategy passes the same conformance checks (Gymnasium's check_env, for policies)."""

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.errors import InputError
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate

CONFORMING = ["rule", "ecms", "aecms", "nmpc", "dp"]


def build(name, vehicle, cycle):
    """The strategy for a drive: DP is solved for the drive it replays."""
    return make_policy(name, vehicle, **({"cycle": cycle} if name == "dp" else {}))


@pytest.fixture(scope="module")
def cycles():
    return urban_cycle(225, 12.0, "a"), urban_cycle(150, 18.0, "b")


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
    policy = make_policy(name, vehicle)
    simulate(cycles[0], policy, soc0=0.7)
    reused = simulate(cycles[1], policy)
    fresh = simulate(cycles[1], make_policy(name, vehicle))
    assert np.array_equal(reused["u_request"], fresh["u_request"])
