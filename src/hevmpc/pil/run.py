"""A processor-in-the-loop run: build, run in the loop, compare, count, report (``pil.json``).

Per strategy:

1. Generate the C (``controllers.controller``) and build it for the target and, for the
   comparison, for the host (``toolchain.build``, both at once), in a temporary folder.
2. Run the closed loop (``hevmpc.sim.simulate``) with a ``PilPolicy``: the target process decides
   and drives the plant; the host build and the Python policy see the same observations.
3. On an emulated target, replay a few of the steps under instruction logging (``counting``).
4. Summarise: per-step time on the target (emulated: QEMU's wall time on this machine, not a
   real Cortex-A9's), instructions (exact) and an estimate in ms for a 1.5 GHz Cortex-A9 at an
   assumed IPC, and whether the decisions equal the host build's and the Python policy's.

A controller that crashes or stalls on the target (or the host) is reported as such, with its
output, and the run goes on with the next strategy.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.pil.c_harness import FAULT_VARIABLE
from hevmpc.pil.controllers import STRATEGIES, Controller, controller
from hevmpc.pil.counting import METHOD, Counts, build_counter, count_instructions, select_steps
from hevmpc.pil.policy import PilPolicy, PolicyShadow, ProcessShadow, Shadow
from hevmpc.pil.process import ControllerFault, ControllerProcess
from hevmpc.pil.protocol import REASONS, SOURCES, FloatArray
from hevmpc.pil.toolchain import Toolchain, build, toolchain
from hevmpc.policies.nmpc_settings import NmpcSettings
from hevmpc.progress import progress_iter
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

PIL_JSON = "pil.json"
DEFAULT_TIMEOUT_S = 20.0
"""Per reply of a controller process (QEMU runs the NMPC at a few ms a step)."""
COUNT_TIMEOUT_FACTOR = 60.0
"""A step under instruction logging runs about that much slower."""
DEFAULT_COUNT_STEPS = 50
CLOCK_HZ = 1.5e9
"""The paper's MicroAutoBox III: ARM Cortex-A9 at 1.5 GHz."""
ASSUMED_IPC = 1.0
"""Instructions per cycle assumed for the millisecond estimate (an assumption, not a measurement)."""
TIMING_NOTE = {
    "cortex-a9": (
        "emulated: wall time inside the controller process around the controller call "
        "(clock_gettime CLOCK_MONOTONIC) while qemu-arm -cpu cortex-a9 emulates it on this host; "
        "not the speed of a real Cortex-A9"
    ),
    "host": (
        "native: wall time inside the host build around the controller call (clock_gettime CLOCK_MONOTONIC)"
    ),
}


def _stats(values: FloatArray, prefix: str, median: bool = False) -> dict[str, float]:
    if values.size == 0:
        return {}
    out = {
        f"{prefix}_min": float(np.min(values)),
        f"{prefix}_mean": float(np.mean(values)),
        f"{prefix}_max": float(np.max(values)),
    }
    if median:
        out[f"{prefix}_median"] = float(np.median(values))
    return out


def _max_difference(a: FloatArray, b: FloatArray) -> float | None:
    """Largest |a - b|, NaN equal to NaN; None if ``b`` covers fewer steps."""
    if b.size != a.size or a.size == 0:
        return None
    both_nan = np.isnan(a) & np.isnan(b)
    diff = np.where(both_nan, 0.0, np.abs(a - b))
    return float(np.max(np.where(np.isnan(diff), np.inf, diff)))


@dataclass
class StrategyResult:
    """The PIL run of one strategy: per-step records and the verdicts."""

    name: str
    target: str
    status: str
    """``ok``, ``crashed``, ``stalled`` or ``protocol``."""
    tolerance: float
    describe: dict[str, object]
    policy: PilPolicy | None = None
    message: str = ""
    output: str = ""
    counts: Counts | None = None
    count_error: str = ""
    has_host_shadow: bool = False

    @property
    def steps(self) -> int:
        return len(self.policy.records) if self.policy else 0

    def u(self) -> FloatArray:
        return self.policy.u() if self.policy else np.empty(0)

    def host_u(self) -> FloatArray:
        if not self.policy:
            return np.empty(0)
        return self.policy.shadow_u("host") if self.has_host_shadow else self.u()

    def python_u(self) -> FloatArray:
        return self.policy.shadow_u("python") if self.policy else np.empty(0)

    def host_difference(self) -> float | None:
        return _max_difference(self.u(), self.host_u())

    def python_difference(self) -> float | None:
        return _max_difference(self.u(), self.python_u())

    def matches_host(self) -> bool:
        d = self.host_difference()
        return self.status == "ok" and d is not None and d <= self.tolerance

    def matches_python(self) -> bool:
        d = self.python_difference()
        return self.status == "ok" and d is not None and d <= self.tolerance

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"status": self.status, "steps": self.steps}
        if self.message:
            out["message"] = self.message
        if self.output:
            out["output"] = self.output
        records = self.policy.records if self.policy else []
        out |= _stats(np.array([r.reply.elapsed_us for r in records]), "us", median=True)
        if self.counts is not None:
            c = self.counts
            out |= _stats(c.total, "instructions")
            out["instructions_steps"] = len(c.steps)
            out["instructions_counted_steps"] = c.steps
            out["instructions_own_mean"] = float(np.mean(c.own)) if c.own.size else None
            out["instructions_library_mean"] = float(np.mean(c.total - c.own)) if c.own.size else None
            out["instructions_replay_identical"] = c.replay_identical
            out["instructions_address_ranges"] = c.ranges.describe()
            scale = 1e3 / (ASSUMED_IPC * CLOCK_HZ)
            out["estimate_ms_cortex_a9_1p5ghz"] = {
                "min": float(np.min(c.total)) * scale,
                "mean": float(np.mean(c.total)) * scale,
                "max": float(np.max(c.total)) * scale,
                "assumption": f"estimate: instructions / ({ASSUMED_IPC:g} instruction per cycle x 1.5 GHz)",
            }
        elif self.count_error:
            out["instructions_error"] = self.count_error
        if self.has_host_shadow and self.policy:
            out |= _stats(self.policy.shadow_us("host"), "host_us", median=True)
        out["matches_host"] = self.matches_host()
        out["max_abs_difference_host"] = self.host_difference()
        out["matches_python"] = self.matches_python()
        out["max_abs_difference_python"] = self.python_difference()
        out["tolerance"] = self.tolerance
        if records:
            names = SOURCES[self.name]
            sources = Counter(names[r.reply.source] for r in records)
            out["fallbacks"] = int(sum(r.reply.fallback for r in records))
            out["decided_by"] = dict(sorted(sources.items()))
            if self.name == "nmpc":
                reasons = Counter(REASONS[r.reply.reason] for r in records if r.reply.fallback)
                out["fallback_reasons"] = dict(sorted(reasons.items()))
                iterations = np.array(
                    [r.reply.iterations for r in records if names[r.reply.source] == "nmpc"]
                )
                out |= _stats(iterations.astype(float), "sqp_iterations")
        out["controller"] = self.describe
        return out

    def trace_rows(self) -> list[dict[str, object]]:
        if not self.policy:
            return []
        counted = {}
        if self.counts is not None:
            counted = {
                k: (t, o)
                for k, t, o in zip(self.counts.steps, self.counts.total, self.counts.own, strict=True)
            }
        host = self.policy.shadow_u("host") if self.has_host_shadow else None
        python = self.python_u()
        rows = []
        for k, r in enumerate(self.policy.records):
            total, own = counted.get(k, (math.nan, math.nan))
            rows.append(
                {
                    "step": k,
                    "u_target": r.reply.u,
                    "u_host": host[k] if host is not None and k < host.size else r.reply.u,
                    "u_python": python[k] if k < python.size else math.nan,
                    "us_target": r.reply.elapsed_us,
                    "us_host": r.shadows["host"][1] if "host" in r.shadows else r.reply.elapsed_us,
                    "fallback": int(r.reply.fallback),
                    "source": SOURCES[self.name][r.reply.source],
                    "reason": REASONS[r.reply.reason] if self.name == "nmpc" else "",
                    "iterations": r.reply.iterations,
                    "instructions": total,
                    "instructions_own": own,
                }
            )
        return rows


@dataclass
class PilReport:
    target: str
    cycle: str
    steps: int
    toolchains: dict[str, Any]
    strategies: dict[str, StrategyResult] = field(default_factory=dict)
    count_steps: int = 0

    @property
    def matches_host(self) -> bool:
        return bool(self.strategies) and all(s.matches_host() for s in self.strategies.values())

    @property
    def matches_python(self) -> bool:
        return bool(self.strategies) and all(s.matches_python() for s in self.strategies.values())

    def to_json(self) -> dict[str, Any]:
        emulated = self.target != "host"
        return {
            "target": self.target,
            "cycle": self.cycle,
            "steps": self.steps,
            "matches_host": self.matches_host,
            "matches_python": self.matches_python,
            "strategies": {name: s.summary() for name, s in self.strategies.items()},
            "emulated": emulated,
            "timing": TIMING_NOTE[self.target],
            "instructions": METHOD if emulated else "not counted on the host",
            "count_steps": self.count_steps if emulated else 0,
            "matches_host_means": (
                "the target's decision equals the host build's on every step, to the tolerance"
                if emulated
                else "the target is the host build"
            ),
            "matches_python_means": (
                "the target's decision equals the Python policy's on every step, to the tolerance"
            ),
            "toolchains": self.toolchains,
        }

    def save(self, directory: Path) -> None:
        (directory / PIL_JSON).write_text(json.dumps(self.to_json(), indent=2) + "\n")
        for name, result in self.strategies.items():
            rows = result.trace_rows()
            if not rows:
                continue
            with open(directory / f"trace_{name}.csv", "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
                writer.writeheader()
                for row in rows:
                    writer.writerow(
                        {k: format(v, ".17g") if isinstance(v, float) else v for k, v in row.items()}
                    )


def parse_strategies(text: str | Sequence[str]) -> list[str]:
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    if not names:
        raise InputError("--strategies: none given (choose from rule, dnn, nmpc)")
    unknown = [n for n in names if n not in STRATEGIES]
    if unknown:
        raise InputError(f"--strategies: unknown {', '.join(unknown)} (known: {', '.join(STRATEGIES)})")
    if len(set(names)) != len(names):
        raise InputError("--strategies: a strategy appears twice")
    return names


def truncate(cycle: Cycle, steps: int | None) -> Cycle:
    """The first ``steps`` steps of ``cycle``."""
    if steps is None or steps >= cycle.n_steps:
        return cycle
    if steps < 1:
        raise InputError(f"--steps {steps}: must be at least 1")
    return Cycle(
        cycle.name,
        cycle.speed_mps[: steps + 1],
        cycle.grade_pct[: steps + 1],
        cycle.sample_time_s,
        cycle.source,
        {**cycle.metadata, "pil_steps": steps},
    )


def _environment(with_fault: bool) -> dict[str, str]:
    """The environment of a controller process: without QEMU_* settings (QEMU_LOG,
    QEMU_SINGLESTEP... would change the run), and without the fault hook unless asked."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("QEMU_")}
    if not with_fault:
        env.pop(FAULT_VARIABLE, None)
    return env


def run_pil(
    cycle: Cycle,
    strategies: Sequence[str] = STRATEGIES,
    *,
    target: str = "cortex-a9",
    policy_dir: Path | None = None,
    vehicle: Vehicle | None = None,
    count_steps: int = DEFAULT_COUNT_STEPS,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    output_dir: Path | None = None,
    progress: bool = False,
    nmpc_settings: NmpcSettings | None = None,
) -> PilReport:
    """PIL runs of ``strategies`` on ``cycle``; sources and logs into ``output_dir`` if given.
    The NMPC is generated from ``nmpc_settings`` (default: ``default_nmpc.toml``).

    ``HEVMPC_PIL_FAULT`` in the environment reaches the target process only (test hook)."""
    names = parse_strategies(list(strategies))
    if count_steps < 0:
        raise InputError(f"--count-steps {count_steps}: must be at least 0")
    if not timeout_s > 0:
        raise InputError(f"--timeout {timeout_s}: must be positive")
    chain = toolchain(target)
    host = chain if target == "host" else toolchain("host")
    vehicle = vehicle or Vehicle.default()
    # bad input fails here
    controllers = [controller(name, vehicle, policy_dir, nmpc_settings) for name in names]
    report = PilReport(
        target=target,
        cycle=cycle.name,
        steps=cycle.n_steps,
        toolchains={"target": chain.describe(), "host": host.describe()},
        count_steps=count_steps,
    )
    with tempfile.TemporaryDirectory(prefix="hevmpc-pil-") as tmp_name:
        work = Path(tmp_name)
        out = output_dir if output_dir is not None else work / "out"
        (out / "logs").mkdir(parents=True, exist_ok=True)
        counter = build_counter(work) if chain.can_count_instructions and count_steps > 0 else None
        for ctrl in progress_iter(controllers, total=len(controllers), label="PIL", enabled=progress):
            report.strategies[ctrl.name] = _run_strategy(
                ctrl, cycle, vehicle, chain, host, work / ctrl.name, out, counter, count_steps, timeout_s
            )
    return report


def _run_strategy(
    ctrl: Controller,
    cycle: Cycle,
    vehicle: Vehicle,
    chain: Toolchain,
    host: Toolchain,
    work: Path,
    out: Path,
    counter: Path | None,
    count_steps: int,
    timeout_s: float,
) -> StrategyResult:
    source_dir = out / "src" / ctrl.name
    source_dir.mkdir(parents=True, exist_ok=True)
    for name, text in ctrl.files.items():
        (source_dir / name).write_text(text)
    logs = out / "logs"
    chains = list({chain.target: chain, host.target: host}.values())
    # the target's and the host's build at once (the compilers are separate processes)
    with ThreadPoolExecutor(max_workers=len(chains)) as pool:
        futures = [
            pool.submit(build, c, ctrl.files, work / c.target, ctrl.harness_sources, ctrl.controller_sources)
            for c in chains
        ]
        builds = {c.target: f.result() for c, f in zip(chains, futures, strict=True)}
    for target_name, b in builds.items():
        (logs / f"build-{ctrl.name}-{target_name}.log").write_text(b.log)
    separate_host = chain.target != host.target
    result = StrategyResult(
        ctrl.name, chain.target, "ok", ctrl.tolerance, ctrl.describe, has_host_shadow=separate_host
    )
    processes: list[ControllerProcess] = []
    try:
        target_process = ControllerProcess(
            [*chain.runner, str(builds[chain.target].binary)],
            ctrl.layout,
            stderr_path=logs / f"{ctrl.name}-{chain.target}.stderr",
            cwd=work,
            timeout_s=timeout_s,
            env=_environment(with_fault=True),
            label=f"{ctrl.name} on {chain.target}",
        )
        processes.append(target_process)
        shadows: dict[str, Shadow] = {}
        if separate_host:
            host_process = ControllerProcess(
                [str(builds[host.target].binary)],
                ctrl.layout,
                stderr_path=logs / f"{ctrl.name}-host.stderr",
                cwd=work,
                timeout_s=timeout_s,
                env=_environment(with_fault=False),
                label=f"{ctrl.name} on the host",
            )
            processes.append(host_process)
            shadows["host"] = ProcessShadow(host_process)
        shadows["python"] = PolicyShadow(ctrl.python_policy)
        result.policy = PilPolicy(vehicle, target_process, ctrl.name, shadows, ctrl.describe)
        simulate(cycle, result.policy, horizon=ctrl.horizon, vehicle=vehicle)
    except ControllerFault as fault:
        result.status, result.message, result.output = fault.kind, fault.message, fault.output
    finally:
        for process in processes:
            process.close()
    if result.status == "ok" and counter is not None and result.policy is not None:
        records = result.policy.records
        steps = select_steps(len(records), count_steps)
        try:
            result.counts = count_instructions(
                chain,
                builds[chain.target].binary,
                ctrl.layout,
                counter,
                steps,
                [r.observation for r in records],
                [r.state_before for r in records],
                [r.reply.u for r in records],
                cwd=work,
                log_dir=logs,
                timeout_s=timeout_s * COUNT_TIMEOUT_FACTOR,
                env=_environment(with_fault=False),
                label=f"{ctrl.name}-{chain.target}-count",
            )
        except ControllerFault as fault:
            result.count_error = f"{fault.kind}: {fault.message}"
    return result
