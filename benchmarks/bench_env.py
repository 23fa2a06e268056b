"""Steps per second of the Gymnasium environment, one environment and vectorised.

Drives the built-in trained route drives with uniformly random actions (the action space's own
sampler, seeded), the drives prepared beforehand (a drive is prepared once per environment, on
first use, some 0.1 s), episodes reset automatically. Reported: the raw ``HevEnergyEnv``, the
same through ``gymnasium.make`` (its order-enforcing and checking wrappers), the plant's steps
alone for scale (``Plant.step``, what ``simulate`` runs), and ``make_vec`` sync and async with
``--num-envs`` environments (steps counted over all of them). Goal: at least 20,000 steps/s for
one environment. The median of ``--repeats`` runs of ``--steps`` steps each.

    .venv/bin/python benchmarks/bench_env.py [--steps 20000] [--repeats 5] [--num-envs 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

from hevmpc.envs import ENV_ID, HevEnergyEnv


def env_rate(env: gym.Env, steps: int, seed: int) -> float:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def plant_rate(env: HevEnergyEnv, steps: int, seed: int) -> float:
    """``Plant.step`` alone on the same drives and actions: the physics' share of a step."""
    rng = np.random.default_rng(seed)
    actions = rng.random(steps).tolist()
    drives = [env.drive(i).prepared for i in range(len(env.cycles))]
    plant, soc, k, d = env.plant, 0.6, 0, 0
    t0 = time.perf_counter()
    for u in actions:
        soc = plant.step(drives[d], k, soc, u).soc_next
        k += 1
        if k == drives[d].n_steps:
            k, d, soc = 0, (d + 1) % len(drives), 0.6
    return steps / (time.perf_counter() - t0)


def vec_rate(envs: gym.vector.VectorEnv, steps: int, seed: int) -> float:
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    batches = [envs.action_space.sample() for _ in range(steps // envs.num_envs)]
    t0 = time.perf_counter()
    for action in batches:
        envs.step(action)
    return len(batches) * envs.num_envs / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--vehicle", default="paper", help="paper or full")
    args = parser.parse_args()

    def prepare_drives(env: gym.Env) -> None:
        base = env.unwrapped
        assert isinstance(base, HevEnergyEnv)
        for i in range(len(base.cycles)):
            base.drive(i)

    raw = HevEnergyEnv(vehicle=args.vehicle)
    made = gym.make(ENV_ID, vehicle=args.vehicle)
    prepare_drives(raw)
    prepare_drives(made)
    rows = {
        "Plant.step alone": lambda s: plant_rate(raw, args.steps, s),
        "HevEnergyEnv": lambda s: env_rate(raw, args.steps, s),
        "gymnasium.make": lambda s: env_rate(made, args.steps, s),
    }
    print(
        f"vehicle {args.vehicle}, {len(raw.cycles)} trained route drives, {args.steps} steps a run, "
        f"median of {args.repeats} runs"
    )
    print(f"{'what':<28} {'steps/s':>10}")
    for name, rate in rows.items():
        print(f"{name:<28} {statistics.median(rate(s) for s in range(args.repeats)):>10.0f}")
    for mode in ("sync", "async"):
        envs = gym.make_vec(ENV_ID, num_envs=args.num_envs, vectorization_mode=mode, vehicle=args.vehicle)
        for i in range(len(raw.cycles)):  # every environment prepares its drives beforehand
            envs.call("drive", i)
        vec = statistics.median(vec_rate(envs, args.steps, s) for s in range(args.repeats))
        print(f"{f'make_vec {mode} x{args.num_envs}':<28} {vec:>10.0f}")
        envs.close()


if __name__ == "__main__":
    main()
