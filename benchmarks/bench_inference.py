"""Decision time of the DNN-MPC: the NumPy policy against the exported C called through ctypes.

A policy of the paper's largest searched structure ({25, 25, 15}, 11 inputs, 10 outputs; random
weights, timing does not depend on their values) is saved, exported to C and compiled with gcc
-O2. Timed per call, median over all traction steps of WLTC class 3b at SOC 0.6:

- ``decide``: ``NeuralPolicy.decide`` (features from the observation, range guard, network u(k),
  safety layer), what the simulator's ``compute_us`` measures;
- ``network``: ``NeuralPolicy.network_u0`` alone (NumPy, folded normalisation);
- ``c (ctypes)``: ``hevmpc_policy_eval`` through ctypes, buffers prepared (the call overhead
  of ctypes, ~1 us, dominates);
- ``c (native)``: the same function timed in a C loop (clock_gettime), what a controller pays.

Goals: under 10 us in Python, under 1 us in C.

    .venv/bin/python benchmarks/bench_inference.py [--hidden 25,25,15] [--repeats 5]
"""

from __future__ import annotations

import argparse
import ctypes
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from hevmpc.cycles.standard import standard_cycle
from hevmpc.export.c_code import write_c
from hevmpc.export.parity import CPolicy, compile_c, random_inputs
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import random_network
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.sim.simulator import preview_windows
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 10
NATIVE_LOOP = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "hevmpc_policy.h"
int main(int argc, char **argv) {
    long n = argc > 1 ? atol(argv[1]) : 1000000, k;
    double in[HEVMPC_POLICY_N_IN], out[HEVMPC_POLICY_N_OUT], sink = 0.0;
    struct timespec t0, t1;
    int i;
    for (i = 0; i < HEVMPC_POLICY_N_IN; ++i) in[i] = 0.01 * i;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (k = 0; k < n; ++k) {
        in[0] = 0.5 + 1e-9 * (double)(k & 1023);
        hevmpc_policy_eval(in, out);
        sink += out[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%.6f %g\n", ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / n / 1e3, sink);
    return 0;
}
"""


def observations(vehicle: Vehicle, soc: float) -> list[Observation]:
    demand = vehicle.demand(standard_cycle("wltc3"))
    drive = Plant(vehicle).prepare(demand)
    windows = preview_windows(demand, HORIZON)
    obs = []
    for k in range(demand.n_steps):
        if drive.moving[k] and drive.td[k] > 0:
            obs.append(
                Observation(
                    k,
                    soc,
                    float(demand.speed_mps[k]),
                    float(demand.accel_mps2[k]),
                    drive.td[k],
                    drive.wm[k],
                    drive.we[k],
                    float(demand.engine_max_torque_nm[k]),
                    float(demand.motor_max_torque_nm[k]),
                    True,
                    Preview(windows, k),
                )
            )
    return obs


def per_call_us(function, items, repeats: int) -> float:
    """Median over repeats of the median per-call time over the items."""
    medians = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        times = []
        for item in items:
            t0 = clock()
            function(item)
            times.append(clock() - t0)
        medians.append(statistics.median(times) / 1000.0)
    return statistics.median(medians)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", default="25,25,15")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    hidden = tuple(int(n) for n in args.hidden.split(","))
    vehicle = Vehicle.default()
    ranges = np.array([(0.3, 0.9)] + [(-4.0, 4.0)] * HORIZON)
    network = random_network(paper_features(HORIZON), HORIZON, hidden, ranges, np.random.default_rng(0))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        network.save(root)
        policy = NeuralPolicy(vehicle, policy_dir=root, horizon=HORIZON)
        obs = observations(vehicle, 0.6)
        xs = [policy.features(o, np.empty(network.n_inputs)).copy() for o in obs]
        write_c(network, root, "benchmark")
        c_policy = CPolicy(compile_c(root, root), network.n_inputs, network.horizon)
        rows = random_inputs(network, len(xs), np.random.default_rng(1))
        buffers = [(ctypes.c_double * network.n_inputs)(*row) for row in rows]
        out = c_policy.out_buffer
        evaluate = c_policy.eval
        (root / "loop.c").write_text(NATIVE_LOOP)
        exe = root / "loop"
        sources = [str(root / "loop.c"), str(root / "hevmpc_policy.c")]
        subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(exe), *sources, "-lm"], check=True)
        native = [
            float(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()[0])
            for _ in range(3)
        ]

        decide_us = per_call_us(policy.decide, obs, args.repeats)
        network_us = per_call_us(policy.network_u0, xs, args.repeats)
        ctypes_us = per_call_us(lambda b: evaluate(b, out), buffers, args.repeats)
    native_us = min(native)
    print(f"structure {list(hidden)}, {network.n_inputs} inputs, {network.horizon} outputs, {len(obs)} steps")
    print(f"  NeuralPolicy.decide      {decide_us:8.2f} us  (goal < 10 us)")
    print(f"  network u(k), NumPy      {network_us:8.2f} us")
    print(f"  C through ctypes         {ctypes_us:8.2f} us")
    print(f"  C native loop            {native_us:8.3f} us  (goal < 1 us)")
    print(
        f"  speed-up of the network, NumPy / C native: {network_us / native_us:.0f}x, "
        f"NumPy / C through ctypes: {network_us / ctypes_us:.1f}x"
    )


if __name__ == "__main__":
    main()
