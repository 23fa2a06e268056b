"""Table III, reproduced without the hardware: per-step cost of the rule, NMPC and DNN-MPC.

For each strategy, on one cycle (default: all of UDDS from SOC_ref):

- ``python us``: the Python policy's decision time in the simulator (``compute_us``), this host;
- ``C host us``: the C controller built for this host, timed inside its process;
- ``C A9 us (emulated)``: the same C built for ARM Cortex-A9 and run under ``qemu-arm -cpu
  cortex-a9``, timed inside the emulated process: the emulator's speed on this host, not a real
  Cortex-A9's;
- ``A9 instructions``: executed instructions per step on the Cortex-A9 build, exact, on
  ``--count-steps`` steps spread over the run (``hevmpc.pil.counting``);
- ``A9 ms (estimate)``: instructions / (1 instruction per cycle x 1.5 GHz), an estimate under
  that assumption, beside the paper's measured MicroAutoBox III figures.

Without ``--policy`` the DNN-MPC is the paper's largest searched structure ({25, 25, 15}, SOC and
10 previewed accelerations in, 10 splits out) with random weights: its cost does not depend on
the weights' values, only on how often the out-of-distribution guard hands over to the rule.

    .venv/bin/python benchmarks/bench_pil.py [--cycle udds] [--policy DIR] [--count-steps 50]
                                             [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.pil import run_pil
from hevmpc.pil.controllers import STRATEGIES, controller
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import random_network
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 10
PAPER_MS = {"rule": (0.053, 0.055, 0.062), "nmpc": (14.80, 18.32, 178.67), "dnn": (0.063, 0.068, 0.072)}
"""Table III of the paper: min, average, max on the MicroAutoBox III (Cortex-A9, 1.5 GHz)."""


def paper_sized_policy(directory: Path) -> Path:
    """A {25, 25, 15} network over the ranges of UDDS and WLTC driving (random weights)."""
    ranges = np.array([(0.4, 0.8)] + [(-3.5, 3.5)] * HORIZON)
    network = random_network(paper_features(HORIZON), HORIZON, (25, 25, 15), ranges, np.random.default_rng(0))
    directory.mkdir(parents=True, exist_ok=True)
    network.save(directory)
    return directory


def python_us(name: str, vehicle: Vehicle, cycle, policy_dir: Path) -> dict[str, float]:
    ctrl = controller(name, vehicle, policy_dir)
    run = simulate(cycle, ctrl.python_policy, horizon=ctrl.horizon)
    us = np.asarray(run.columns["compute_us"])
    return {"min": float(us.min()), "mean": float(us.mean()), "max": float(us.max())}


def triple(values: dict, prefix: str, fmt: str) -> str:
    if f"{prefix}_mean" not in values:
        return "-"
    return " / ".join(format(values[f"{prefix}_{k}"], fmt) for k in ("min", "mean", "max"))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cycle", default="udds")
    parser.add_argument("--policy", type=Path, default=None)
    parser.add_argument("--count-steps", type=int, default=50)
    parser.add_argument("--json", type=Path, default=None, help="Write the figures to this file.")
    args = parser.parse_args()

    vehicle = Vehicle.default()
    cycle = resolve_cycle(args.cycle)
    with tempfile.TemporaryDirectory(prefix="bench-pil-") as tmp:
        policy_dir = args.policy or paper_sized_policy(Path(tmp) / "policy")
        python = {name: python_us(name, vehicle, cycle, policy_dir) for name in STRATEGIES}
        host = run_pil(cycle, target="host", policy_dir=policy_dir, count_steps=0).to_json()
        arm = run_pil(
            cycle, target="cortex-a9", policy_dir=policy_dir, count_steps=args.count_steps
        ).to_json()

    print(f"cycle {cycle.name}, {cycle.n_steps} steps; min / mean / max per step")
    print(
        "| strategy | paper A9 ms | python us | C host us | C A9 us (emulated) | A9 instructions "
        "| A9 ms (estimate, IPC 1) | same decisions |"
    )
    print("|---|---|---|---|---|---|---|---|")
    figures = {}
    for name in ("rule", "nmpc", "dnn"):
        h, a = host["strategies"][name], arm["strategies"][name]
        estimate = a.get("estimate_ms_cortex_a9_1p5ghz", {})
        est = " / ".join(f"{estimate[k]:.3g}" for k in ("min", "mean", "max")) if estimate else "-"
        p = python[name]
        same = "yes" if a["matches_host"] and a["matches_python"] and h["matches_python"] else "NO"
        print(
            f"| {name} | {' / '.join(f'{v:g}' for v in PAPER_MS[name])} "
            f"| {p['min']:.3g} / {p['mean']:.3g} / {p['max']:.3g} | {triple(h, 'us', '.3g')} "
            f"| {triple(a, 'us', '.3g')} | {triple(a, 'instructions', '.6g')} | {est} | {same} |"
        )
        figures[name] = {"paper_ms": PAPER_MS[name], "python_us": p, "host": h, "cortex_a9": a}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
