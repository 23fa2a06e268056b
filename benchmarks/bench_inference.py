"""Decision time of the DNN-MPC: NumPy, C in-process, the exported C alone, and the NMPC.

A policy of the paper's largest searched structure ({25, 25, 15}, 10 outputs; random weights,
timing does not depend on their values) with the default study's 32 inputs (``--features all``:
SOC, 10 previewed accelerations, the speed, 10 previewed demands and speeds; ``paper``: SOC and
the accelerations, 11), or a trained one (``--policy DIR``), is saved, exported to C and compiled
with gcc -O2.

Closed loop (``--cycle``, default UDDS, from SOC 0.6), one run after the other in this process:
the simulator's ``compute_us`` per step (what the report's Table III shows), median over all
steps and over the traction steps (where the network decides), for

- ``dnn numpy``: ``NeuralPolicy(backend="numpy")``;
- ``dnn c``: ``NeuralPolicy(backend="c")``, one call a step into the compiled extension
  (``hevmpc.policies.neural_compiled``);
- ``nmpc``: the default NMPC (``default_nmpc.toml``; ``--nmpc-solvers``, e.g. ``sqp,sqp-c``), and
  the ratios NMPC / DNN.

Per call on prepared inputs, median over the traction steps of WLTC class 3b at SOC 0.6:

- ``decide``: ``NeuralPolicy.decide`` of either back end on prebuilt observations;
- ``network``: ``NeuralPolicy.network_u0`` alone (NumPy, folded normalisation);
- ``c (ctypes)``: ``hevmpc_policy_eval`` through ctypes, buffers prepared (the call overhead
  of ctypes dominates);
- ``c (native)``: the same function timed in a C loop (clock_gettime), what a controller pays.

Goals (issue 14): decide with the compiled path at most 3 us (median) and at least 100x faster
than the NMPC in the same run.

Full operation (``--operation full``, issue 16): ``FullNeuralPolicy`` on the full-operation
vehicle (``--vehicle``, default ``full``), its mode and split networks random over a trained
policy's input ranges (the default full-operation features, 33 inputs; ``--hidden``) or a trained
full-operation folder (``--policy DIR``), closed loop as above for ``dnn numpy`` and ``dnn c``
(``FullNeuralPolicy(backend="c")``: the PIL's port of the policy compiled in-process,
``hevmpc.policies.neural_full_compiled``), with the largest |u| difference and the steps whose
engine state or fallback differ between the two runs (0 expected), and ``decide`` per call on the
traction steps of WLTC class 3b (SOC 0.6, the engine on for 30 s). Measured on the host, one run
each (commit 6785c21, 2 cores shared with other work, load average 5.5-6.0; docs/learn.md, "Full
operation", "Compiled in-process"), UDDS ``compute_us`` median, all / traction steps:

- a trained policy of a ``full_hybrid`` study run (33 inputs, {10,10,6} both networks): NumPy
  161.5 / 211.0 us, C 4.31 / 4.58 us (37x); max |du| 1.0e-13, no step with another engine state
  or fallback; per call 597 us against 6.1 us;
- random, {25,25,15} both networks: NumPy 139.7 / 445.9 us, C 6.46 / 10.27 us (22x); max |du|
  4.6e-13; per call 240 us against 8.0 us.

    .venv/bin/python benchmarks/bench_inference.py [--hidden 25,25,15] [--features all|paper]
        [--policy DIR] [--cycle udds] [--nmpc-solvers sqp] [--repeats 5]
    .venv/bin/python benchmarks/bench_inference.py --operation full [--policy DIR] [--cycle udds]
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from hevmpc.cycles.standard import standard_cycle
from hevmpc.data.collect import default_features
from hevmpc.export.c_code import write_c
from hevmpc.export.parity import CPolicy, compile_c, random_inputs
from hevmpc.policies.base import Observation, Policy, Preview
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import Network, random_network
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.policies.neural_full import MODE_DIR, SPLIT_TARGET, FullNeuralPolicy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.sim.simulator import preview_windows, simulate
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.registry import resolve_vehicle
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


def all_features(horizon: int) -> list[str]:
    """The default study's inputs (``hevmpc.data.collect.default_features``)."""
    return [
        *paper_features(horizon),
        "speed_mps",
        *(f"demand_torque_{i}" for i in range(horizon)),
        *(f"speed_{i}" for i in range(horizon)),
    ]


def feature_ranges(features: list[str]) -> np.ndarray:
    spans = {"soc": (0.3, 0.9), "accel": (-4.0, 4.0), "speed": (0.0, 40.0), "demand": (-100.0, 400.0)}
    return np.array([spans[name.split("_")[0]] for name in features])


def closed_loop_us(policy: Policy, cycle_name: str, horizon: int) -> tuple[float, float, int]:
    """Median compute_us over all steps and over the traction steps of one closed-loop run, and
    the run's fallbacks."""
    run = simulate(standard_cycle(cycle_name), policy, soc0=0.6, horizon=horizon)
    frame = run.to_dataframe()
    traction = frame[(frame["demand_torque_nm"] > 0) & (frame["speed_mps"] > 0)]
    return (
        float(frame["compute_us"].median()),
        float(traction["compute_us"].median()),
        int(run.summary()["fallbacks"]),
    )


def observations(vehicle: Vehicle, soc: float, horizon: int = HORIZON) -> list[Observation]:
    demand = vehicle.demand(standard_cycle("wltc3"))
    drive = Plant(vehicle).prepare(demand)
    windows = preview_windows(demand, horizon)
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


def full_policy(folder: Path, vehicle: Vehicle, hidden: tuple[int, ...]) -> Path:
    """A full-operation policy folder: random split (engine torque, Nm) and mode networks over
    input ranges like a trained policy's (timing does not depend on the weights' values)."""
    names = default_features(HORIZON, full=True)
    span = {"soc": (0.4, 0.8), "speed_mps": (0.0, 30.0), "engine_on_time_s": (0.0, 60.0)}
    prefix = {"accel": (-2.0, 2.0), "demand_torque": (-150.0, 250.0), "speed": (0.0, 30.0)}
    ranges = np.array([span.get(n) or prefix[n.rsplit("_", 1)[0]] for n in names])
    rng = np.random.default_rng(0)
    made_for = {"vehicle": {"name": vehicle.params.name, "content_sha256": vehicle.content_hash}}
    split = random_network(names, HORIZON, hidden, ranges, rng, {**made_for, "split_target": SPLIT_TARGET})
    split = type(split)(
        **{**split.__dict__, "y_center": np.full(HORIZON, 60.0), "y_gain": np.full(HORIZON, 0.02)}
    )
    mode = random_network(names, HORIZON, hidden, ranges, rng, made_for)
    mode = type(mode)(**{**mode.__dict__, "y_center": np.full(HORIZON, 0.8)})
    split.save(folder)
    (folder / MODE_DIR).mkdir()
    mode.save(folder / MODE_DIR)
    return folder


def full_observations(vehicle: Vehicle, soc: float, on_time_s: float, horizon: int) -> list[Observation]:
    """The traction steps of WLTC 3b as the simulator builds them, at one SOC and engine-on time."""
    return [dataclasses.replace(o, engine_on_time_s=on_time_s) for o in observations(vehicle, soc, horizon)]


def main_full(args: argparse.Namespace) -> None:
    """``--operation full``: FullNeuralPolicy in NumPy and in C, closed loop and per call."""
    vehicle = resolve_vehicle(args.vehicle or "full")
    with tempfile.TemporaryDirectory() as tmp:
        hidden = tuple(int(n) for n in args.hidden.split(","))
        policy_dir = args.policy or full_policy(Path(tmp), vehicle, hidden)
        policy = FullNeuralPolicy(vehicle, policy_dir, backend="numpy")
        compiled = FullNeuralPolicy(vehicle, policy_dir, backend="c")
        horizon = policy.preview_steps
        runs, counts = {}, {}
        for name, p in (("dnn numpy", policy), ("dnn c", compiled)):
            runs[name] = simulate(standard_cycle(args.cycle), p, soc0=0.6, horizon=horizon).to_dataframe()
            d = p.describe()
            counts[name] = tuple(
                d[k] for k in ("mode_overrides", "safety_projections", "out_of_range_fallbacks")
            )
        obs = full_observations(vehicle, 0.6, 30.0, horizon)
        decide_us = per_call_us(policy.decide, obs, args.repeats)
        decide_c_us = per_call_us(compiled.decide, obs, args.repeats)
    a, b = runs["dnn numpy"], runs["dnn c"]
    du = float(np.max(np.abs(a["u"].to_numpy() - b["u"].to_numpy())))
    differ = int(((a["engine_on"] != b["engine_on"]) | (a["fallback"] != b["fallback"])).sum())
    origin = "random weights" if args.policy is None else str(args.policy)
    print(
        f"full operation ({vehicle.params.name}): split {policy.split.network.hidden_layers}, mode "
        f"{policy.mode.hidden_layers}, {policy.split.network.n_inputs} inputs ({origin}); "
        f"compiled step: {compiled.compiled}"
    )
    print(f"closed loop, {args.cycle} from SOC 0.6 (compute_us median, us):  all steps  traction  fallbacks")
    medians = {}
    for name, frame in runs.items():
        traction = frame[(frame["demand_torque_nm"] > 0) & (frame["speed_mps"] > 0)]
        medians[name] = (float(frame["compute_us"].median()), float(traction["compute_us"].median()))
        fallbacks = int(frame["fallback"].sum())
        print(f"  {name:24s} {medians[name][0]:10.2f} {medians[name][1]:9.2f} {fallbacks:10d}")
    print(
        f"  numpy / c: {medians['dnn numpy'][0] / medians['dnn c'][0]:.1f}x (all steps), "
        f"{medians['dnn numpy'][1] / medians['dnn c'][1]:.1f}x (traction)"
    )
    print(f"  numpy vs c: max |du| {du:.3g}, steps with another engine state or fallback {differ}")
    for name, (overrides, projections, taken) in counts.items():
        print(f"  {name}: mode overrides {overrides}, projections {projections}, fallbacks {taken}")
    print(f"per call, {len(obs)} traction steps of wltc3, engine on for 30 s (median, us):")
    print(f"  FullNeuralPolicy.decide, numpy {decide_us:8.2f}")
    print(f"  FullNeuralPolicy.decide, c     {decide_c_us:8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--operation", choices=("paper", "full"), default="paper")
    parser.add_argument(
        "--vehicle", default=None, help="full operation: a vehicle name or file (default full)"
    )
    parser.add_argument("--hidden", default="25,25,15")
    parser.add_argument("--features", choices=("all", "paper"), default="all")
    parser.add_argument("--policy", type=Path, default=None, help="a trained policy folder instead")
    parser.add_argument("--cycle", default="udds")
    parser.add_argument("--nmpc-solvers", default="sqp", help="comma-separated: sqp, sqp-c, ipopt, ...")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.operation == "full":
        main_full(args)
        return
    vehicle = Vehicle.default()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if args.policy is None:
            hidden = tuple(int(n) for n in args.hidden.split(","))
            features = all_features(HORIZON) if args.features == "all" else paper_features(HORIZON)
            rng = np.random.default_rng(0)
            network = random_network(features, HORIZON, hidden, feature_ranges(features), rng)
            network.save(root)
            policy_dir = root
        else:
            network = Network.load(args.policy)
            policy_dir = args.policy
        origin = "random weights" if args.policy is None else str(args.policy)
        policy = NeuralPolicy(vehicle, policy_dir=policy_dir, horizon=HORIZON, backend="numpy")
        compiled = NeuralPolicy(vehicle, policy_dir=policy_dir, horizon=HORIZON, backend="c")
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

        loop = {
            "dnn numpy": closed_loop_us(policy, args.cycle, HORIZON),
            "dnn c": closed_loop_us(compiled, args.cycle, HORIZON),
        }
        for solver in args.nmpc_solvers.split(","):
            loop[f"nmpc {solver}"] = closed_loop_us(NmpcPolicy(vehicle, solver=solver), args.cycle, HORIZON)

        decide_us = per_call_us(policy.decide, obs, args.repeats)
        decide_c_us = per_call_us(compiled.decide, obs, args.repeats)
        network_us = per_call_us(policy.network_u0, xs, args.repeats)
        ctypes_us = per_call_us(lambda b: evaluate(b, out), buffers, args.repeats)
    native_us = min(native)
    print(
        f"structure {network.hidden_layers}, {network.n_inputs} inputs, {network.horizon} outputs "
        f"({origin}); compiled step: {compiled.compiled}"
    )
    print(f"closed loop, {args.cycle} from SOC 0.6 (compute_us median, us):  all steps  traction  fallbacks")
    for name, (all_us, traction_us, fallbacks) in loop.items():
        print(f"  {name:24s} {all_us:10.2f} {traction_us:9.2f} {fallbacks:10d}")
    dnn_c_all, dnn_c_traction, _ = loop["dnn c"]
    print(
        f"  numpy / c: {loop['dnn numpy'][0] / dnn_c_all:.1f}x (all steps), "
        f"{loop['dnn numpy'][1] / dnn_c_traction:.1f}x (traction)"
    )
    for name, (all_us, traction_us, _) in loop.items():
        if name.startswith("nmpc"):
            print(
                f"  {name} / dnn c: {all_us / dnn_c_all:.0f}x (all steps), "
                f"{traction_us / dnn_c_traction:.0f}x (traction)"
            )
    print(f"per call, {len(obs)} traction steps of wltc3 (median, us):")
    print(f"  NeuralPolicy.decide, numpy {decide_us:8.2f}")
    print(f"  NeuralPolicy.decide, c     {decide_c_us:8.2f}  (goal <= 3 us)")
    print(f"  network u(k), NumPy        {network_us:8.2f}")
    print(f"  C through ctypes           {ctypes_us:8.2f}")
    print(f"  C native loop              {native_us:8.3f}")
    print(
        f"  speed-up of the network, NumPy / C native: {network_us / native_us:.0f}x, "
        f"NumPy / C through ctypes: {network_us / ctypes_us:.1f}x"
    )


if __name__ == "__main__":
    main()
