"""A short Stable-Baselines3 training through ``hevmpc.envs.baselines``: a few hundred SAC steps
on one short drive in full operation, then ``evaluate``'s scores are finite and within the plant's
bounds (the baselines' real budgets are in benchmarks/rl_baselines.py, docs/envs.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from tests.conftest import urban_cycle

pytest.importorskip("stable_baselines3")

from hevmpc.envs.baselines import BaselineSettings, score_baseline, train_baseline
from hevmpc.vehicle.registry import resolve_vehicle

STEPS = 400
DP_GRID_TOLERANCE_KG = 5e-5


def test_sac_trains_and_scores_within_bounds():
    import torch

    torch.set_num_threads(1)
    cycle = urban_cycle(150, name="urban-rl")
    settings = BaselineSettings(
        algo="sac",
        steps=STEPS,
        seed=3,
        vehicle="full",
        horizon=3,
        hyperparameters={"learning_starts": 100, "batch_size": 64},
    )
    trained = train_baseline(settings, cycles=[cycle])
    assert trained.steps == STEPS
    assert trained.episodes == STEPS // 150
    result = score_baseline(trained, [cycle])
    (score,) = result.scores
    battery = resolve_vehicle("full").params.battery
    assert battery.soc_lower <= score.soc_final <= battery.soc_upper
    assert 0.0 < score.fuel_kg < 1.0
    for value in (score.reward, score.nec_pct, score.vs_dp_eq_pct, score.rule_vs_dp_eq_pct):
        assert value is not None and math.isfinite(value)
    # no strategy beats the DP held to its own final SOC beyond the DP's grid error: on a drive of
    # 6 g that ends near the SOC floor an absolute one (0.05 g; a relative one is meaningless)
    assert score.dp_eq_fuel_kg is not None
    assert score.fuel_kg >= score.dp_eq_fuel_kg - DP_GRID_TOLERANCE_KG
    assert result.steps == STEPS and result.train_wall_s > 0.0
    rows = result.rows()
    assert rows[0]["cycle"] == "urban-rl" and rows[0]["algo"] == "sac"


def test_training_reward_penalises_overrides_and_scales():
    """``TrainingReward`` subtracts the penalty on exactly the steps the plant overrode, then
    scales; the environment under it is untouched."""
    from hevmpc.envs import HevEnergyEnv
    from hevmpc.envs.baselines import TrainingReward

    cycle = urban_cycle(150, name="urban-rl")
    raw, wrapped = HevEnergyEnv(cycles=[cycle]), TrainingReward(HevEnergyEnv(cycles=[cycle]), 5.0, 10.0)
    raw.reset(seed=1)
    wrapped.reset(seed=1)
    overrides, terminated = 0, False
    while not terminated:
        # u = 1: beyond the engine's full load on the peaks, the plant overrides (a violation)
        _, r_raw, terminated, _, info = raw.step(np.array([1.0], np.float32))
        _, r_wrapped, _, _, info_wrapped = wrapped.step(np.array([1.0], np.float32))
        assert info_wrapped["soc"] == info["soc"]
        overrides += bool(info["violation"])
        assert r_wrapped == pytest.approx(10.0 * (r_raw - 5.0 * bool(info["violation"])), abs=1e-12)
    assert overrides > 0
