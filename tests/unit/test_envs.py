"""The Gymnasium environment: API conformance, seeding, the plant's limits, the reward's sum, and
``evaluate`` against the one simulator."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from tests.conftest import urban_cycle

from hevmpc.envs import ENV_ID, HevEnergyEnv, evaluate
from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.registry import resolve_vehicle

CYCLES = [urban_cycle(150, name="urban-a"), urban_cycle(225, peak_mps=18.0, name="urban-b")]


def run_episode(env: gym.Env, seed: int, actions: np.random.Generator | None = None):
    obs, info = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], [info]
    terminated = truncated = False
    while not (terminated or truncated):
        action = env.action_space.sample() if actions is None else actions.random(env.action_space.shape)
        obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
    return np.array(observations), np.array(rewards), infos


@pytest.mark.parametrize("vehicle", ["paper", "full"])
def test_check_env_passes(vehicle):
    env = gym.make(ENV_ID, vehicle=vehicle, cycles=CYCLES, horizon=5)
    check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("vehicle", ["paper", "full"])
def test_same_seed_same_episode_byte_for_byte(vehicle):
    env = HevEnergyEnv(vehicle=vehicle, cycles=CYCLES, soc0=(0.5, 0.7))
    first = run_episode(env, 7, np.random.default_rng(3))
    again = run_episode(env, 7, np.random.default_rng(3))
    assert first[0].tobytes() == again[0].tobytes()
    assert first[1].tobytes() == again[1].tobytes()
    assert first[2][-1]["summary"] == again[2][-1]["summary"]
    starts = {run_episode(env, seed)[2][0]["soc"] for seed in range(4)}
    assert len(starts) == 4  # the initial SOC is drawn from its range, seeded


@pytest.mark.parametrize("vehicle", ["paper", "full"])
def test_random_policy_keeps_soc_in_bounds_and_counts_violations(vehicle):
    env = HevEnergyEnv(vehicle=vehicle, cycles=CYCLES)
    battery = env.vehicle.params.battery
    violations = 0
    for seed in range(3):
        observations, _, infos = run_episode(env, seed)
        socs = np.array([i["soc"] for i in infos])
        assert np.all(socs >= battery.soc_lower - 1e-9) and np.all(socs <= battery.soc_upper + 1e-9)
        assert all(obs in env.observation_space for obs in observations)
        steps = sum(i["violation"] for i in infos[1:])
        assert infos[-1]["summary"]["constraint_violations"] == steps
        violations += steps
    assert violations > 0  # a random split asks more of the engine than it has; the plant says so


def test_out_of_box_action_is_counted_not_clipped():
    env = HevEnergyEnv(cycles=CYCLES)
    env.reset(seed=0, options={"cycle": 0})
    for _ in range(20):  # drive off: the demand is positive
        _, _, _, _, info = env.step(np.array([1.5], np.float32))
    assert info["violation"]
    assert env.trajectory()["u_request"][-1] == 1.5


def test_reset_options_and_the_episode_end():
    env = HevEnergyEnv(cycles=CYCLES)
    _, info = env.reset(seed=0, options={"cycle": 1, "soc0": 0.55})
    assert info == {"cycle": "urban-b", "soc": 0.55}
    with pytest.raises(InputError, match="outside the SOC bounds"):
        env.reset(options={"soc0": 1.5})
    env.reset(options={"cycle": 0})
    terminated = False
    while not terminated:
        _, _, terminated, _, info = env.step(np.array([0.5]))
    assert info["summary"]["steps"] == CYCLES[0].n_steps
    with pytest.raises(RuntimeError, match="reset first"):
        env.step(np.array([0.5]))


@pytest.mark.parametrize("vehicle", ["paper", "full"])
def test_reward_sums_to_minus_fuel_and_priced_soc_change(vehicle):
    env = HevEnergyEnv(vehicle=vehicle, cycles=CYCLES, soc0=0.45)
    _, rewards, infos = run_episode(env, 1, np.random.default_rng(0))
    summary = infos[-1]["summary"]
    soc0, soc_final = summary["soc_initial"], summary["soc_final"]
    fuel_g = sum(i["fuel_g"] for i in infos[1:])
    assert fuel_g == pytest.approx(summary["fuel_kg"] * 1000.0, rel=1e-12)
    drain = max(0.0, soc0 - soc_final)
    expected = -fuel_g - env.soc_price_g * (soc0 - soc_final) - env.terminal_price_g * drain
    assert rewards.sum() == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert env.soc_price_g == pytest.approx(292.1981143173808)


def test_make_vec_sync_and_async():
    for mode in ("sync", "async"):
        envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, cycles=CYCLES, horizon=3)
        obs, _ = envs.reset(seed=5)
        assert obs.shape == (2, *envs.single_observation_space.shape)
        for _ in range(10):
            obs, rewards, *_ = envs.step(envs.action_space.sample())
        assert rewards.shape == (2,) and np.all(np.isfinite(rewards))
        envs.close()


def test_forecast_preview_replaces_the_true_future_only():
    perfect, _ = HevEnergyEnv(cycles=CYCLES, horizon=4).reset(seed=0, options={"cycle": 0})
    env = HevEnergyEnv(cycles=CYCLES, horizon=4, preview="constant")
    forecast, _ = env.reset(seed=0, options={"cycle": 0})
    table = HevEnergyEnv(cycles=CYCLES, horizon=4).drive(0).table
    assert np.array_equal(env.drive(0).table[:, :4], table[:, :4])  # this step's values are exact
    assert not np.array_equal(env.drive(0).table, table)
    assert forecast.shape == perfect.shape


class ConstantSplit(Policy):
    name = "constant"

    def __init__(self, vehicle, u: float) -> None:
        super().__init__(vehicle)
        self.u = u

    def decide(self, obs: Observation) -> Decision:
        return Decision(self.u)


def test_evaluate_matches_simulate_of_the_same_actions(tmp_path, monkeypatch):
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path))
    cycle = CYCLES[0]
    (score,) = evaluate(lambda obs: [0.4], [cycle])
    run = simulate(cycle, ConstantSplit(resolve_vehicle("paper"), 0.4), soc0=0.6)
    assert abs(score.fuel_kg - run.fuel_kg) <= 1e-12
    assert score.soc_final == run.soc_final
    assert score.nec_pct == pytest.approx(run.summary()["nec_pct"], rel=1e-12)
    assert score.vs_dp_eq_pct is not None and score.vs_dp_eq_pct > -0.025  # DP grid tolerance
    assert score.rule_vs_dp_eq_pct is not None and score.dp_saving_captured_pct is not None
    (model_score,) = evaluate(ConstantModel(), [cycle])  # an SB3-like model: .predict
    assert model_score.fuel_kg == score.fuel_kg and model_score.summary == score.summary


class ConstantModel:
    """What ``evaluate`` reads of a Stable-Baselines3 model."""

    def predict(self, obs, deterministic: bool = False):
        assert deterministic
        return np.array([0.4]), None
