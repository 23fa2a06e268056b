"""``--strategy dp`` through the one simulator: the replay is the DP's own trajectory, and no
other strategy beats the DP (STYLE: NMPC never beats DP)."""

from __future__ import annotations

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.dp.policy import DpPolicy
from hevmpc.dp.settings import default_dp_settings, with_overrides
from hevmpc.dp.solver import solve_dp
from hevmpc.errors import InputError
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate


def first_seconds(name: str, seconds: int) -> Cycle:
    c = standard_cycle(name)
    return Cycle.from_arrays(f"{name}-{seconds}s", c.time_s[: seconds + 1], c.speed_mps[: seconds + 1])


CYCLES = {
    "udds-300s": lambda: first_seconds("udds", 300),
    "udds": lambda: standard_cycle("udds"),
    "wltc3": lambda: standard_cycle("wltc3"),
}


@pytest.fixture(scope="module", params=list(CYCLES))
def replay(request, vehicle):
    cycle = CYCLES[request.param]()
    policy = make_policy("dp", vehicle, cycle=cycle, soc0=0.6)
    return cycle, policy, simulate(cycle, policy, soc0=0.6)


def test_replay_is_the_dp_trajectory(replay):
    """Same physics, re-minimised at the actual SOC: the closed loop is the DP's forward pass, and
    both match the DP's own estimate J_0(soc0) to within its grid error."""
    _, policy, t = replay
    r = policy.result
    s = t.summary()
    assert s["fuel_kg"] == pytest.approx(r.fuel_kg, rel=1e-12)
    assert np.allclose(t["soc"], r.soc[:-1], rtol=0, atol=1e-12)
    assert s["constraint_violations"] == 0 and s["fallbacks"] == 0 and s["overrides"] == 0
    estimate_g = r.cost_to_go_start_g
    closed_loop_g = s["fuel_kg"] * 1000 + r.terminal_cost_g
    assert abs(estimate_g - closed_loop_g) < 2e-3 * closed_loop_g
    assert abs(s["soc_final"] - 0.6) < 2e-3  # charge-sustaining to within the grid


@pytest.mark.parametrize("strategy", ["rule", "ecms"])
def test_no_strategy_beats_the_dp(vehicle, replay, strategy):
    cycle, _, t = replay
    other = simulate(cycle, make_policy(strategy, vehicle), soc0=0.6).summary()
    dp = t.summary()
    assert dp["fuel_kg_soc_corrected"] <= other["fuel_kg_soc_corrected"]


def test_dp_on_the_control_model_replays_on_the_plant(vehicle):
    cycle = first_seconds("udds", 300)
    settings = with_overrides(default_dp_settings(), model="control", soc_points=201, split_points=51)
    policy = DpPolicy(vehicle, cycle=cycle, settings=settings)
    t = simulate(cycle, policy)
    assert policy.describe()["model"] == "control"
    assert np.isfinite(t.summary()["fuel_kg"]) and t.summary()["fallbacks"] == 0
    # the polynomial fuel model differs from the maps: the model's fuel is not the plant's
    assert policy.result.fuel_kg != pytest.approx(t.summary()["fuel_kg"], rel=1e-6)


def test_policy_is_bound_to_its_cycle(vehicle):
    a, b = urban_cycle(150, 12.0, "a"), urban_cycle(150, 18.0, "b")
    policy = make_policy("dp", vehicle, cycle=a)
    first = simulate(a, policy)
    again = simulate(a, policy)
    assert np.array_equal(first["u_request"], again["u_request"])
    assert np.all((first["u_request"] >= 0) & (first["u_request"] <= 1))
    with pytest.raises(InputError, match="solved for cycle 'a'"):
        simulate(b, policy)
    with pytest.raises(InputError, match="needs the cycle"):
        make_policy("dp", vehicle)


@pytest.mark.parametrize("strategy", ["rule", "ecms"])
def test_dp_at_equal_final_soc_is_a_lower_bound(vehicle, strategy):
    """The strict form: the DP held to end at (or above) another strategy's final SOC burns no
    more fuel. NEDC, where rule and ECMS end well above SOC_ref and the SOC correction's rate
    exceeds what the charge is worth to the DP, so the corrected comparison alone is not enough."""
    cycle = standard_cycle("nedc")
    other = simulate(cycle, make_policy(strategy, vehicle)).summary()
    hard = with_overrides(default_dp_settings(), final_soc_method="hard")
    dp = solve_dp(vehicle, cycle, soc_target=other["soc_final"], settings=hard)
    assert dp.soc_final >= other["soc_final"] - 1e-9
    assert dp.fuel_kg <= other["fuel_kg"]
