"""`hevmpc pil`: the controllers as C on an emulated ARM Cortex-A9 (or the host), in the loop.

Writes, whole or not at all, ``DIR/pil.json`` (SPEC: Processor-in-the-loop), one
``trace_STRATEGY.csv`` per strategy (per step: the target's, the host build's and the Python
policy's u, times, what decided, instructions where counted), the C sources of every controller
(``src/STRATEGY/``) and the logs that matter (``logs/``: build commands and output, each
process's stderr, the instruction counter's summary). A controller that crashes or stalls is
reported in pil.json with its output; the command still exits 0 after a warning on stderr.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hevmpc.pil.run import DEFAULT_COUNT_STEPS, DEFAULT_TIMEOUT_S


def pil_command(
    out: Annotated[Path, typer.Option("--out", help="Output folder (written whole or not at all).")],
    policy: Annotated[
        Path | None, typer.Option("--policy", help="Trained policy folder (hevmpc train), for dnn.")
    ] = None,
    target: Annotated[str, typer.Option("--target", help="cortex-a9 (emulated with qemu-arm) or host.")] = (
        "cortex-a9"
    ),
    cycle: Annotated[str, typer.Option("--cycle", help="Built-in cycle name or cycle CSV file.")] = "udds",
    strategies: Annotated[
        str | None,
        typer.Option(
            "--strategies",
            help="Comma-separated subset of rule,dnn,nmpc (default: every one with a port for the "
            "vehicle's operation: all three, in either operation).",
        ),
    ] = None,
    steps: Annotated[
        int | None, typer.Option("--steps", help="Run only the first K steps of the cycle.")
    ] = None,
    count_steps: Annotated[
        int,
        typer.Option(
            "--count-steps",
            help="Steps (spread over the run) whose instructions are counted on cortex-a9; 0: none.",
        ),
    ] = DEFAULT_COUNT_STEPS,
    timeout: Annotated[
        float, typer.Option("--timeout", help="Seconds to wait for each reply of a controller.")
    ] = DEFAULT_TIMEOUT_S,
    vehicle: Annotated[
        str | None,
        typer.Option(
            "--vehicle",
            help="Built-in vehicle name (hevmpc vehicle list) or vehicle file (TOML); full: the "
            "full-operation ports (rule, dnn, nmpc).",
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="Print nothing on success.")] = False,
) -> None:
    """Processor-in-the-loop: rule, DNN-MPC and NMPC as C, timed and counted on the target (on a
    full-operation vehicle: their full-operation ports)."""
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.outputs import atomic_output_dir, check_output_dir
    from hevmpc.pil.controllers import STRATEGIES, controller, not_ported
    from hevmpc.pil.run import parse_strategies, run_pil, truncate
    from hevmpc.pil.toolchain import toolchain
    from hevmpc.progress import progress_enabled
    from hevmpc.vehicle.registry import resolve_vehicle

    check_output_dir(out, force=force)
    veh = resolve_vehicle(vehicle)
    if strategies is None:
        names = [s for s in STRATEGIES if not_ported(s, veh) is None]
    else:
        names = parse_strategies(strategies)
        for name in names:
            if not_ported(name, veh) is not None:
                controller(name, veh, policy)  # asked for by name: its one-line error
    toolchain(target)  # a missing toolchain fails before anything is written
    drive = truncate(resolve_cycle(cycle, sample_time_s=veh.sample_time_s), steps)
    with atomic_output_dir(out, force=force) as tmp:
        report = run_pil(
            drive,
            names,
            target=target,
            policy_dir=policy,
            vehicle=veh,
            count_steps=count_steps,
            timeout_s=timeout,
            output_dir=tmp,
            progress=progress_enabled(quiet),
        )
        report.save(tmp)
    for name, result in report.strategies.items():
        if result.status != "ok":
            typer.echo(f"warning: {name} {result.status} on {target}: {result.message}", err=True)
    if not quiet:
        typer.echo(format_report(report.to_json()) + f"\n-> {out}")


def _range(s: dict, prefix: str, digits: str) -> str:
    if f"{prefix}_mean" not in s:
        return "-"
    return "/".join(format(s[f"{prefix}_{k}"], digits) for k in ("min", "mean", "max"))


def format_report(report: dict) -> str:
    """A small table: per strategy, time and instructions on the target, host time, agreement."""
    emulated = " (emulated)" if report["emulated"] else ""
    lines = [
        f"PIL on {report['target']}{emulated}, {report.get('operation', 'paper')} operation, cycle "
        f"{report['cycle']}, {report['steps']} steps",
        # two spaces before every column: a wide value never runs into its neighbour
        f"{'strategy':<9}  {'status':<8}  {'target us min/mean/max':>28}  {'instructions min/mean/max':>28}"
        f"  {'host us mean':>12}  same as host / python",
    ]
    for name, s in report["strategies"].items():
        host = f"{s['host_us_mean']:.3g}" if "host_us_mean" in s else "-"
        lines.append(
            f"{name:<9}  {s['status']:<8}  {_range(s, 'us', '.4g'):>28}  "
            f"{_range(s, 'instructions', '.6g'):>28}"
            f"  {host:>12}  {s['matches_host']} / {s['matches_python']}"
        )
    for pair, ratio in report.get("instructions_mean_ratio", {}).items():
        lines.append(f"instructions per step, mean {pair}: {ratio:.4g}")
    for name, why in report.get("not_ported", {}).items():
        lines.append(f"{name:<9}  not run: {why}")
    return "\n".join(lines)
