"""Reinforcement-learning baselines on ``HevEnergyEnv``: Stable-Baselines3's SAC, TD3 and PPO
trained on one drive set and scored with ``evaluate`` on another (issue 18, docs/envs.md
"Baselines").

The observation is normalised by SB3's ``VecNormalize`` (running mean and variance, frozen for
scoring; the environment's observation is in physical units); PPO's reward is normalised too
(its value loss wants unit-scale returns), SAC's and TD3's are not (a step's reward is already
about a gram). Seeded: the same seed, settings and machine give the same model (SB3's
``set_random_seed`` seeds Python, NumPy and torch, and the environment's first reset).

Needs the extra ``hevmpc[rl]`` (Stable-Baselines3); imported lazily so that ``hevmpc.envs`` does
not.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.envs.env import DEFAULT_SOC0, HevEnergyEnv
from hevmpc.envs.evaluate import CycleScore, evaluate
from hevmpc.errors import InputError
from hevmpc.sim.simulator import DEFAULT_HORIZON
from hevmpc.vehicle.vehicle import Vehicle

ALGORITHMS = ("sac", "td3", "ppo")

TRAIN_SOC0_RANGE = (0.5, 0.7)
"""Initial SOC of a training episode, drawn uniformly: the learner sees the SOC it must recover
from on both sides of the scoring's 0.6 (a fixed 0.6 shows it one SOC per drive start)."""

OFF_POLICY_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 1_000_000,
    "batch_size": 256,
    "gamma": 0.99,
    "tau": 0.005,
    "learning_starts": 5_000,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": [64, 64]},
}
"""SAC's and TD3's settings: SB3's (batch 256, one gradient step per environment step), with 5,000
random steps (about five drives) before learning, and two hidden layers of 64 instead of SB3's 256:
on the shared 2-core machine a SAC step with 256 x 256 cost 13 ms of CPU against 6 ms, so at a
fixed wall-time budget the smaller networks see twice the drives (23 inputs, 2 outputs)."""

PPO_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "n_steps": 2048,
    "batch_size": 64,
    "n_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "policy_kwargs": {"net_arch": [64, 64]},
}
"""PPO's settings: SB3's defaults (those of its MuJoCo benchmarks)."""

SOC_REF = DEFAULT_SOC0
"""The SOC the training shaping restores towards (the scoring's initial SOC)."""

TD3_ACTION_NOISE_STD = 0.1
"""TD3's Gaussian exploration noise, in units of the action's half range (the TD3 paper's 0.1)."""


@dataclass(frozen=True)
class BaselineSettings:
    """What one baseline run trains: algorithm, budget, seed, vehicle and drives."""

    algo: str = "sac"
    """``sac``, ``td3`` or ``ppo``."""
    steps: int = 100_000
    """Environment steps of training (the budget)."""
    seed: int = 0
    vehicle: str = "full"
    """Vehicle name or file (``paper`` or ``full`` operation)."""
    train_cycles: str | tuple[str, ...] = "trained"
    """The drive set trained on (``resolve_drives``)."""
    horizon: int = DEFAULT_HORIZON
    """The observation's preview, N steps counting the current one."""
    train_soc0: tuple[float, float] = TRAIN_SOC0_RANGE
    """The range of a training episode's initial SOC."""
    soc_price_g: float | None = None
    """Training only: the environment's ``soc_price_g`` (g per unit SOC; None: its default, the
    paper operation's co-state 292.2; the ``full`` vehicle's DP co-state is 392.2, docs/nmpc.md)."""
    soc_restoring_g: float = 0.0
    """Training only: the slope, g per unit SOC^2, of a potential-based shaping of the reward
    towards ``SOC_REF`` (``SocRestoringShaping``); 0: the environment's reward as it is."""
    violation_penalty_g: float = 0.0
    """Training only: grams subtracted from the reward of each step the plant overrides the request
    (``info["violation"]``, ``TrainingReward``); 0: none."""
    reward_scale: float = 1.0
    """Training only: the factor the (shaped, penalised) reward is multiplied by before the learner
    sees it (``TrainingReward``; a step's fuel is some 0.3 g, small beside SAC's entropy bonus)."""
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    """Overrides of the algorithm's defaults (``OFF_POLICY_DEFAULTS``, ``PPO_DEFAULTS``)."""

    def __post_init__(self) -> None:
        """Reject an unknown algorithm or a budget below one step."""
        if self.algo not in ALGORITHMS:
            raise InputError(f"algo {self.algo!r}: one of {', '.join(ALGORITHMS)}")
        if self.steps < 1:
            raise InputError(f"steps {self.steps}: at least 1")
        if self.reward_scale <= 0.0:
            raise InputError(f"reward_scale {self.reward_scale}: must be positive")
        if self.violation_penalty_g < 0.0:
            raise InputError(f"violation_penalty_g {self.violation_penalty_g}: must not be negative")


class SocRestoringShaping(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Adds ``phi(soc_next) - phi(soc)`` to each step's reward, ``phi(s) = -slope/2 (s - ref)^2``:
    the step's SOC price rises by ``slope (ref - s)`` below the reference and falls above it, the
    NMPC's restoring slope (docs/dp.md) as a shaping of the training reward. Over an episode the
    terms add up to ``phi(s_final) - phi(s_0)``; the policy is scored on the environment's own
    reward (``evaluate``)."""

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], slope_g: float, soc_ref: float = SOC_REF):
        super().__init__(env)
        self.slope_g, self.soc_ref = float(slope_g), float(soc_ref)
        self._soc = soc_ref

    def _phi(self, soc: float) -> float:
        return -0.5 * self.slope_g * (soc - self.soc_ref) ** 2

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the wrapped environment and remember its initial SOC."""
        obs, info = self.env.reset(**kwargs)
        self._soc = float(info["soc"])
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """The wrapped step, its reward shaped (class docstring)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        soc_next = float(info["soc"])
        shaped = float(reward) + self._phi(soc_next) - self._phi(self._soc)
        self._soc = soc_next
        return obs, shaped, terminated, truncated, info


class TrainingReward(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """The learner's reward: ``scale * (reward - penalty_g * violation)``, with ``violation`` the
    step's ``info["violation"]`` (the plant overrode the request). Training only: the policy is
    scored on the environment's own reward (``evaluate``)."""

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], penalty_g: float = 0.0, scale: float = 1.0):
        super().__init__(env)
        self.penalty_g, self.scale = float(penalty_g), float(scale)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """The wrapped step, its reward penalised and scaled (class docstring)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        penalised = float(reward) - self.penalty_g * float(bool(info["violation"]))
        return obs, self.scale * penalised, terminated, truncated, info


@dataclass
class TrainedBaseline:
    """A trained model, the observation normalisation it was trained with, and its cost."""

    settings: BaselineSettings
    model: Any
    """The SB3 model (``SAC``, ``TD3`` or ``PPO``)."""
    normalizer: Any
    """The ``VecNormalize`` of training, frozen (``training = False``)."""
    train_wall_s: float
    steps: int
    """Environment steps actually taken (SB3 may round PPO's up to whole rollouts)."""
    episodes: int

    def policy(self) -> Callable[[np.ndarray], np.ndarray]:
        """The deterministic policy obs -> action, on raw (unnormalised) observations."""
        normalize, predict = self.normalizer.normalize_obs, self.model.predict

        def act(obs: np.ndarray) -> np.ndarray:
            return np.asarray(predict(normalize(obs), deterministic=True)[0])

        return act

    def save(self, folder: Path) -> None:
        """``model.zip`` and ``vecnormalize.pkl`` in ``folder`` (SB3's own formats)."""
        folder.mkdir(parents=True, exist_ok=True)
        self.model.save(folder / "model.zip")
        self.normalizer.save(str(folder / "vecnormalize.pkl"))


def _hyperparameters(settings: BaselineSettings) -> dict[str, Any]:
    base = PPO_DEFAULTS if settings.algo == "ppo" else OFF_POLICY_DEFAULTS
    params = {**base, **settings.hyperparameters}
    if settings.algo != "ppo":
        params["buffer_size"] = min(int(params["buffer_size"]), settings.steps)
    return params


def train_baseline(
    settings: BaselineSettings,
    *,
    cycles: Sequence[str | Path | Cycle] | None = None,
    verbose: int = 0,
) -> TrainedBaseline:
    """Train ``settings.algo`` for ``settings.steps`` environment steps on ``settings.train_cycles``
    (or ``cycles``, e.g. ``Cycle`` objects), seeded by ``settings.seed`` (module docstring)."""
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    drives = cycles if cycles is not None else settings.train_cycles
    drive_set: str | Sequence[str | Path | Cycle] = list(drives) if not isinstance(drives, str) else drives

    def make_env() -> Monitor:
        env: gym.Env[np.ndarray, np.ndarray] = HevEnergyEnv(
            vehicle=settings.vehicle,
            cycles=drive_set,
            horizon=settings.horizon,
            soc0=settings.train_soc0,
            soc_price_g=settings.soc_price_g,
        )
        if settings.soc_restoring_g:
            env = SocRestoringShaping(env, settings.soc_restoring_g)
        if settings.violation_penalty_g or settings.reward_scale != 1.0:
            env = TrainingReward(env, settings.violation_penalty_g, settings.reward_scale)
        return Monitor(env)

    ppo = settings.algo == "ppo"
    venv = VecNormalize(DummyVecEnv([make_env]), norm_obs=True, norm_reward=ppo, gamma=0.99)
    params = _hyperparameters(settings)
    if ppo:
        model: Any = PPO("MlpPolicy", venv, seed=settings.seed, verbose=verbose, device="cpu", **params)
    elif settings.algo == "sac":
        model = SAC("MlpPolicy", venv, seed=settings.seed, verbose=verbose, device="cpu", **params)
    else:
        n = int(np.prod(venv.action_space.shape or ()))
        # the action Box is [0, 1]: SB3 works in [-1, 1] internally, the noise is in that unit
        noise = NormalActionNoise(np.zeros(n), TD3_ACTION_NOISE_STD * np.ones(n))
        model = TD3(
            "MlpPolicy", venv, seed=settings.seed, verbose=verbose, device="cpu", action_noise=noise, **params
        )

    class _Episodes(BaseCallback):
        episodes = 0

        def _on_step(self) -> bool:
            self.episodes += int(np.sum(self.locals.get("dones", 0)))
            return True

    counter = _Episodes()
    t0 = time.perf_counter()
    model.learn(total_timesteps=settings.steps, callback=counter, progress_bar=False)
    wall_s = time.perf_counter() - t0
    venv.training = False
    return TrainedBaseline(
        settings=settings,
        model=model,
        normalizer=venv,
        train_wall_s=wall_s,
        steps=int(model.num_timesteps),
        episodes=counter.episodes,
    )


@dataclass(frozen=True)
class BaselineResult:
    """A trained baseline's scores on the drives it was not trained on, and its cost."""

    settings: BaselineSettings
    scores: list[CycleScore]
    train_wall_s: float
    eval_wall_s: float
    steps: int
    episodes: int

    def rows(self) -> list[dict[str, Any]]:
        """One flat row per scored drive (the ``CycleScore`` fields but its summary)."""
        head = {"algo": self.settings.algo, "seed": self.settings.seed, "vehicle": self.settings.vehicle}
        return [{**head, **{k: v for k, v in asdict(s).items() if k != "summary"}} for s in self.scores]

    def to_dict(self) -> dict[str, Any]:
        """Everything as plain data (for JSON): settings, costs, the per-drive scores."""
        return {
            "settings": asdict(self.settings),
            "train_wall_s": self.train_wall_s,
            "eval_wall_s": self.eval_wall_s,
            "steps": self.steps,
            "episodes": self.episodes,
            "scores": [asdict(s) for s in self.scores],
        }


def score_baseline(
    trained: TrainedBaseline,
    cycles: str | Sequence[str | Path | Cycle] = "untrained",
    *,
    soc0: float = DEFAULT_SOC0,
    vehicle: Vehicle | str | Path | None = None,
) -> BaselineResult:
    """Score ``trained`` with ``evaluate`` on ``cycles`` from ``soc0`` (deterministic actions)."""
    t0 = time.perf_counter()
    scores = evaluate(
        trained.policy(),
        cycles,
        vehicle=trained.settings.vehicle if vehicle is None else vehicle,
        horizon=trained.settings.horizon,
        soc0=soc0,
    )
    return BaselineResult(
        settings=trained.settings,
        scores=scores,
        train_wall_s=trained.train_wall_s,
        eval_wall_s=time.perf_counter() - t0,
        steps=trained.steps,
        episodes=trained.episodes,
    )
