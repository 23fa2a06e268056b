"""Simulator overhead per step: the loop without the strategy's own decision time.

Runs a constant-split policy (whose decision costs ~0.1 us) through `simulate` on WLTC class 3
and reports the median over repeats of (wall time - decision time) / steps, plus rule and ECMS
for scale. Goal: under 20 us a step, so a network's microseconds are not hidden by the loop.

    .venv/bin/python benchmarks/bench_simulator.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies import make_policy
from hevmpc.policies.base import Decision, Policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle


class ConstantSplit(Policy):
    name = "constant"
    _decision = Decision(0.8)

    def decide(self, obs):
        return self._decision


def per_step_us(cycle, policy, repeats):
    loop, decide = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj = simulate(cycle, policy)
        wall = time.perf_counter() - t0
        decision = float(traj["compute_us"].sum()) * 1e-6
        loop.append((wall - decision) / traj.steps * 1e6)
        decide.append(float(traj.summary()["compute_us"]["median"]))
    return statistics.median(loop), statistics.median(decide)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    vehicle = Vehicle.default()
    cycle = standard_cycle("wltc3")
    simulate(cycle, ConstantSplit(vehicle))  # warm-up
    print(f"WLTC class 3, {cycle.n_steps} steps, median of {args.repeats} runs")
    print(f"{'policy':<10} {'loop us/step':>13} {'decision median us':>19}")
    for policy in (ConstantSplit(vehicle), make_policy("rule", vehicle), make_policy("ecms", vehicle)):
        loop, decide = per_step_us(cycle, policy, args.repeats)
        print(f"{policy.name:<10} {loop:>13.2f} {decide:>19.2f}")


if __name__ == "__main__":
    main()
