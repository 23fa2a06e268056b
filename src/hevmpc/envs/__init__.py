"""The energy-management problem as a Gymnasium environment, and its scoring against the DP.

``import hevmpc.envs`` registers ``hevmpc/HevEnergy-v0``::

    import gymnasium as gym
    import hevmpc.envs

    env = gym.make("hevmpc/HevEnergy-v0", vehicle="paper", cycles="trained", horizon=10, soc0=0.6)

An episode is one whole drive (it ends, ``terminated``, at the drive's last step; ``gym.make(...,
max_episode_steps=M)`` truncates earlier). ``evaluate(policy, cycles)`` scores a callable or a
Stable-Baselines3 model against the rule and the DP held to the same final SOC. docs/envs.md.
"""

from __future__ import annotations

import gymnasium as gym

from hevmpc.envs.env import HevEnergyEnv, default_soc_price_g, resolve_drives
from hevmpc.envs.evaluate import CycleScore, evaluate

ENV_ID = "hevmpc/HevEnergy-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="hevmpc.envs.env:HevEnergyEnv")

__all__ = ["ENV_ID", "CycleScore", "HevEnergyEnv", "default_soc_price_g", "evaluate", "resolve_drives"]
