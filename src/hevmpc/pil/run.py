"""A processor-in-the-loop run: build, run in the loop, count; the results in a ``PilReport``.

Per strategy:

1. Generate the C (``controllers.controller``) and build it for the target and, for the
   comparison, for the host (``toolchain.build``, both at once), in a temporary folder.
2. Run the closed loop (``hevmpc.sim.simulate``) with a ``PilPolicy``: the target process decides
   and drives the plant; the host build and the Python policy see the same observations.
3. On an emulated target, replay a few of the steps under instruction logging (``counting``).
4. Summarise (``report``): time, instructions and agreement per strategy, ``pil.json``.

A controller that crashes or stalls on the target (or the host) is reported as such, with its
output, and the run goes on with the next strategy. A strategy without a port for the vehicle's
operation (none at present; ``controllers.NOT_PORTED_FULL``) is skipped and listed, with why, in
``not_ported``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.pil.c_harness import FAULT_VARIABLE
from hevmpc.pil.controllers import STRATEGIES, Controller, controller, not_ported
from hevmpc.pil.counting import build_counter, count_instructions, select_steps
from hevmpc.pil.policy import PilPolicy, PolicyShadow, ProcessShadow, Shadow
from hevmpc.pil.process import ControllerFault, ControllerProcess
from hevmpc.pil.report import PilReport, StrategyResult
from hevmpc.pil.toolchain import Build, Toolchain, build, toolchain
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc_settings import NmpcSettings
from hevmpc.progress import progress_iter
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

__all__ = [
    "DEFAULT_COUNT_STEPS",
    "DEFAULT_TIMEOUT_S",
    "parse_strategies",
    "run_pil",
    "select_steps",
    "truncate",
]

DEFAULT_TIMEOUT_S = 20.0
"""Per reply of a controller process (QEMU runs the NMPC at a few ms a step)."""
COUNT_TIMEOUT_FACTOR = 60.0
"""A step under instruction logging runs about that much slower."""
DEFAULT_COUNT_STEPS = 50


def parse_strategies(text: str | Sequence[str]) -> list[str]:
    """The strategies of a comma-separated list (or a sequence), each known and once."""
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
    nmpc_lambda: EquivalenceFactor | None = None,
) -> PilReport:
    """PIL runs of ``strategies`` on ``cycle``; sources and logs into ``output_dir`` if given.
    The NMPC is generated from ``nmpc_settings`` (default: ``default_nmpc.toml``) on
    ``nmpc_lambda`` (default: ``controller``'s: the policy's in the paper operation, the vehicle's
    in full operation).

    ``HEVMPC_PIL_FAULT`` in the environment reaches the target process only (test hook)."""
    names = parse_strategies(list(strategies))
    if count_steps < 0:
        raise InputError(f"--count-steps {count_steps}: must be at least 0")
    if not timeout_s > 0:
        raise InputError(f"--timeout {timeout_s}: must be positive")
    chain = toolchain(target)
    host = chain if target == "host" else toolchain("host")
    vehicle = vehicle or Vehicle.default()
    skipped = {name: why for name in names if (why := not_ported(name, vehicle)) is not None}
    # bad input fails here
    controllers = [
        controller(name, vehicle, policy_dir, nmpc_settings, nmpc_lambda=nmpc_lambda)
        for name in names
        if name not in skipped
    ]
    report = PilReport(
        target=target,
        cycle=cycle.name,
        steps=cycle.n_steps,
        toolchains={"target": chain.describe(), "host": host.describe()},
        count_steps=count_steps,
        not_ported=skipped,
        operation=vehicle.params.operation.mode,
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
    builds = _build(ctrl, [chain, host], work, logs)
    separate_host = chain.target != host.target
    result = StrategyResult(
        ctrl.name, chain.target, "ok", ctrl.tolerance, ctrl.describe, has_host_shadow=separate_host
    )
    _closed_loop(result, ctrl, cycle, vehicle, chain, builds, work, logs, timeout_s)
    if result.status == "ok" and counter is not None and result.policy is not None:
        _count(result, ctrl, chain, builds[chain.target], counter, count_steps, work, logs, timeout_s)
    return result


def _build(ctrl: Controller, chains: Sequence[Toolchain], work: Path, logs: Path) -> dict[str, Build]:
    """The controller built by each distinct toolchain, at once (the compilers are separate
    processes); each build's log into ``logs``."""
    distinct = list({c.target: c for c in chains}.values())
    with ThreadPoolExecutor(max_workers=len(distinct)) as pool:
        futures = [
            pool.submit(build, c, ctrl.files, work / c.target, ctrl.harness_sources, ctrl.controller_sources)
            for c in distinct
        ]
        builds = {c.target: f.result() for c, f in zip(distinct, futures, strict=True)}
    for target_name, b in builds.items():
        (logs / f"build-{ctrl.name}-{target_name}.log").write_text(b.log)
    return builds


def _closed_loop(
    result: StrategyResult,
    ctrl: Controller,
    cycle: Cycle,
    vehicle: Vehicle,
    chain: Toolchain,
    builds: dict[str, Build],
    work: Path,
    logs: Path,
    timeout_s: float,
) -> None:
    """The cycle driven by the target process, the host build and the Python policy shadowing it;
    a fault of either process ends the loop and is recorded in ``result``."""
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
        if result.has_host_shadow:
            host_process = ControllerProcess(
                [str(builds["host"].binary)],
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


def _count(
    result: StrategyResult,
    ctrl: Controller,
    chain: Toolchain,
    target_build: Build,
    counter: Path,
    count_steps: int,
    work: Path,
    logs: Path,
    timeout_s: float,
) -> None:
    """Instructions of ``count_steps`` steps of the loop, replayed on the target under logging."""
    assert result.policy is not None
    records = result.policy.records
    steps = select_steps(len(records), count_steps)
    try:
        result.counts = count_instructions(
            chain,
            target_build.binary,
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
