"""Coverage of the collected data (issue 14): SOC resets within a drive and speed-scaled drives."""

from __future__ import annotations

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.data.collect import CollectionConfig, Episode, plan_episodes, run_episode, scaled_drive
from hevmpc.errors import InputError

HORIZON = 5


def config(**kw: object) -> CollectionConfig:
    return CollectionConfig.model_validate(
        {"soc0": [0.6], "min_samples": 1, "horizon": HORIZON, "seed": 3, **kw}
    )


def test_resets_are_drawn_in_the_window_and_deterministic():
    drives = [urban_cycle(150, 12.0, "a"), urban_cycle(120, 15.0, "b")]
    c = config(soc_range=(0.42, 0.78), soc_reset_steps=40)
    episodes = plan_episodes(drives, c)
    assert [len(e.resets) for e in episodes] == [3, 2]
    assert [s for s, _ in episodes[0].resets] == [40, 80, 120]
    socs = [soc for e in episodes for _, soc in e.resets]
    assert all(0.42 <= s <= 0.78 for s in socs)
    assert plan_episodes(drives, c) == episodes
    assert all(not e.resets for e in plan_episodes(drives, config()))


def test_a_reset_restarts_the_soc_and_keeps_the_drive_s_features():
    drive = urban_cycle(150, 12.0, "a")
    c = config(soc_range=(0.42, 0.78))
    plain = run_episode(Episode(0, drive, 0.6), c)
    reset = run_episode(Episode(0, drive, 0.6, ((60, 0.45), (110, 0.75))), c)
    assert reset["step"].is_unique and list(reset["step"]) == list(plain["step"])
    features = [f"accel_{i}" for i in range(HORIZON)] + ["speed_mps"]
    features += [f"demand_torque_{i}" for i in range(HORIZON)]
    # the preview of every recorded step is the drive's own, also just before a reset
    np.testing.assert_array_equal(reset[features].to_numpy(), plain[features].to_numpy())
    before = reset["step"] < 60
    np.testing.assert_allclose(reset.loc[before, "soc"], plain.loc[before, "soc"])
    first_after = reset.loc[reset["step"] >= 60, "soc"].iloc[0]
    assert first_after == pytest.approx(0.45, abs=0.01)
    assert reset.loc[reset["step"] >= 110, "soc"].iloc[0] == pytest.approx(0.75, abs=0.01)


def test_scaled_drives_reach_the_speed_and_keep_accelerations_valid():
    drive = urban_cycle(150, 20.0, "a")
    scaled = scaled_drive(drive, 1.65)
    assert scaled.name == "a-x1.65"
    assert scaled.speed_mps.max() == pytest.approx(1.65 * drive.speed_mps.max(), rel=1e-6)
    assert np.abs(scaled.accel_mps2).max() <= np.sqrt(1.65) * np.abs(drive.accel_mps2).max() + 1e-9
    assert scaled.duration_s == pytest.approx(np.sqrt(1.65) * drive.duration_s, abs=1.0)
    episodes = plan_episodes([drive], config(speed_scales=[1.65]))
    assert [e.drive.name for e in episodes] == ["a", "a-x1.65"]
    with pytest.raises(InputError, match="above"):
        scaled_drive(drive, 30.0)  # the cycle validator checks the scaled drive
