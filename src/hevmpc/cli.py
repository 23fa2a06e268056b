"""The one entry point: ``hevmpc``. Exit 0 done, 2 bad input (one ``error:`` line), 1 internal."""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from hevmpc import __version__
from hevmpc.errors import InputError

INTERRUPTED_EXIT = 128 + signal.SIGINT

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Optimal energy management of a parallel hybrid electric vehicle.",
    pretty_exceptions_enable=False,
)
cycles_app = typer.Typer(no_args_is_help=True, help="Built-in drive cycles.")
vehicle_app = typer.Typer(no_args_is_help=True, help="The vehicle model.")
app.add_typer(cycles_app, name="cycles")
app.add_typer(vehicle_app, name="vehicle")

OutOption = Annotated[Path, typer.Option("--out", help="Output folder (written whole or not at all).")]
ForceOption = Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")]
VehicleOption = Annotated[
    str | None,
    typer.Option(
        "--vehicle",
        help="Built-in vehicle name (hevmpc vehicle list) or vehicle file (TOML); default: paper.",
    ),
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"hevmpc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """hevmpc: DP, rule, ECMS, NMPC and DNN-MPC on one vehicle model."""


@cycles_app.command("list")
def cycles_list(
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    route: Annotated[
        bool, typer.Option("--route/--no-route", help="Include the default route's built-in drives.")
    ] = True,
) -> None:
    """List the built-in cycles with duration, distance and source."""
    from hevmpc.cycles.registry import list_cycles

    rows = list_cycles(include_route_drives=route)
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    typer.echo(f"{'name':<22} {'duration_s':>10} {'distance_km':>11}  source")
    for r in rows:
        typer.echo(f"{r['name']!s:<22} {r['duration_s']:>10.0f} {r['distance_km']:>11.3f}  {r['source']}")


@cycles_app.command("export")
def cycles_export(
    name: Annotated[str, typer.Argument(help="Built-in cycle name.")],
    out: Annotated[Path, typer.Option("--out", help="CSV file to write (missing folders are created).")],
    force: Annotated[bool, typer.Option("--force", help="Replace an existing file.")] = False,
) -> None:
    """Write a built-in cycle as a cycle CSV."""
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.outputs import check_output_file, write_text_atomic

    check_output_file(out, force=force)
    write_text_atomic(out, resolve_cycle(name).to_csv_text())


@vehicle_app.command("list")
def vehicle_list() -> None:
    """List the built-in vehicles."""
    from hevmpc.vehicle.registry import vehicle_names

    for name, about in vehicle_names().items():
        typer.echo(f"{name:<10} {about}")


@vehicle_app.command("fit")
def vehicle_fit(
    vehicle: VehicleOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the fit as JSON.")] = False,
) -> None:
    """Fit the control-oriented polynomials (paper Eq. 2) to the maps and report their quality."""
    from hevmpc.vehicle.registry import resolve_vehicle

    model = resolve_vehicle(vehicle).control_model
    report = model.report()
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    for label, coefficients in (
        ("fuel rate a0..a5 (g/s)", report["fuel_rate_gps"]["coefficients_a0_a5"]),
        ("battery power b0..b5 (W)", report["battery_power_w"]["coefficients_b0_b5"]),
    ):
        typer.echo(f"{label}: " + ", ".join(f"{c:.5g}" for c in coefficients))
    typer.echo(f"{'fit':<30} {'R2':>8} {'RMSE':>10} {'max err':>10} unit")
    for key, q in report["quality"].items():
        typer.echo(f"{key:<30} {q['r2']:>8.4f} {q['rmse']:>10.4g} {q['max_abs_error']:>10.4g} {q['unit']}")


@app.command()
def simulate(
    cycle: Annotated[str, typer.Option("--cycle", help="Built-in cycle name or cycle CSV file.")],
    strategy: Annotated[str, typer.Option("--strategy", help="rule, ecms, aecms, nmpc, dnn or dp.")],
    out: OutOption,
    policy: Annotated[Path | None, typer.Option("--policy", help="Trained policy folder (dnn).")] = None,
    lambda_file: Annotated[
        Path | None, typer.Option("--lambda", help="lambda.json for the NMPC's equivalence factor.")
    ] = None,
    soc0: Annotated[float | None, typer.Option("--soc0", help="Initial SOC (default SOC_ref).")] = None,
    vehicle: VehicleOption = None,
    horizon: Annotated[int, typer.Option("--horizon", help="Preview / prediction horizon N.")] = 10,
    strategies_config: Annotated[
        Path | None,
        typer.Option(
            "--strategies-config",
            help="Strategy settings for rule, ecms and aecms: a TOML file with only the keys it "
            "changes (tables rule, ecms, aecms), merged over the shipped default_strategies.toml.",
        ),
    ] = None,
    ecms_factor: Annotated[
        float | None,
        typer.Option(
            "--ecms-factor",
            help="Equivalence factor s0 of ecms and aecms (over --strategies-config and the default).",
        ),
    ] = None,
    dp_reference: Annotated[
        bool,
        typer.Option(
            "--dp-reference",
            help="Add dp_eq_fuel_kg and vs_dp_eq_pct: the DP held to this run's own final SOC.",
        ),
    ] = False,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Replace an existing output folder; accept a lambda made for another vehicle."
        ),
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="Print nothing on success.")] = False,
    preview: Annotated[
        str,
        typer.Option(
            "--preview",
            help="What the strategy is told of the next N steps: perfect (the cycle's true future), "
            "constant, decay, markov or nn (forecasts from the past only).",
        ),
    ] = "perfect",
    predictor: Annotated[
        Path | None,
        typer.Option(
            "--predictor",
            help="Predictor folder (hevmpc predict fit) for --preview markov, decay or nn; default: "
            "the one shipped for the default route (decay: the documented time constant).",
        ),
    ] = None,
) -> None:
    """Simulate one strategy on one cycle; write trace.csv and summary.json."""
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.outputs import atomic_output_dir, check_output_dir
    from hevmpc.policies import make_policy
    from hevmpc.sim.simulator import simulate as run
    from hevmpc.vehicle.registry import resolve_vehicle

    check_output_dir(out, force=force)
    for flag, given, takers in (
        ("--policy", policy is not None, {"dnn"}),
        ("--lambda", lambda_file is not None, {"nmpc"}),
        ("--strategies-config", strategies_config is not None, {"rule", "ecms", "aecms"}),
        ("--ecms-factor", ecms_factor is not None, {"ecms", "aecms"}),
        ("--preview", preview != "perfect", {"nmpc", "dnn"}),
        ("--predictor", predictor is not None, {"nmpc", "dnn"}),
    ):
        if given and strategy not in takers:
            raise InputError(
                f"{flag} does not apply to --strategy {strategy} (only to {', '.join(sorted(takers))})"
            )
    if horizon < 1:
        raise InputError(f"--horizon {horizon}: must be at least 1")
    veh = resolve_vehicle(vehicle)
    calibration = None
    if strategies_config is not None or ecms_factor is not None:
        from hevmpc.policies.settings import default_settings, load_settings

        calibration = load_settings(strategies_config) if strategies_config else default_settings()
        if ecms_factor is not None:
            factor = {"equivalence_factor": ecms_factor}
            # a vehicle in full operation reads the strategy's [STRATEGY.full] table
            change = {strategy: {"full": factor} if veh.params.operation.mode == "full" else factor}
            calibration = calibration.with_changes(change, "--ecms-factor")
    drive = resolve_cycle(cycle, sample_time_s=veh.sample_time_s)
    options: dict[str, object] = {}
    if policy is not None:
        options["policy_dir"] = policy
    if lambda_file is not None:
        options["lambda_file"] = lambda_file
    if calibration is not None:
        options["settings"] = getattr(calibration, strategy)
    if strategy in {"nmpc", "dnn"}:
        # SPEC: --force accepts a lambda or policy made for another vehicle
        options["allow_other_vehicle"] = force
    if strategy == "nmpc" and lambda_file is None and not force:
        from hevmpc.dp.study import DERIVED_LAMBDA_ORIGIN, nmpc_lambda

        # a vehicle other than the default one needs its own lambda: derived (and cached)
        own, origin = nmpc_lambda(veh, None)
        if origin == DERIVED_LAMBDA_ORIGIN:
            options["equivalence_factor"] = own
            if not quiet:
                typer.echo(f"nmpc: lambda {origin}")
    if strategy in {"nmpc", "dnn"}:
        options["horizon"] = horizon
    if strategy == "dp":
        options["cycle"] = drive
        if soc0 is not None:
            options["soc0"] = soc0
    from hevmpc.preview import make_forecaster
    from hevmpc.preview.predictor import check_forecaster

    forecaster = make_forecaster(preview, predictor)
    if forecaster is not None:
        check_forecaster(forecaster, veh, drive)  # before a policy is built
    pol = make_policy(strategy, veh, **options)
    trajectory = run(drive, pol, soc0=soc0, horizon=horizon, preview=forecaster or preview)
    if dp_reference:
        from hevmpc.dp.reference import dp_reference as reference_of

        ref = reference_of(veh, drive, trajectory.soc_initial, trajectory.soc_final)
        trajectory.extra_summary = ref.keys(trajectory.fuel_kg) if ref else {"dp_eq_fuel_kg": None}
    with atomic_output_dir(out, force=force) as tmp:
        trajectory.save(tmp)
    if not quiet:
        typer.echo(format_summary(trajectory.summary()) + f" -> {out}")


@app.command("run")
def run_study(
    out: Annotated[Path, typer.Option("--out", help="Run folder; stages already computed there are reused.")],
    config: Annotated[
        Path | None, typer.Option("--config", help="Study file (TOML); default study if absent.")
    ] = None,
    quick: Annotated[bool, typer.Option("--quick", help="The same pipeline on a small budget.")] = False,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            help="Local worker processes of the data collection and the evaluation "
            "(default: the study file's collect.workers).",
        ),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Dask scheduler address, e.g. tcp://host:8786, for the data collection and the "
            "evaluation (needs the extra cluster: hevmpc with Dask).",
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress output.")] = False,
) -> None:
    """The paper's study end to end: drives, DP and lambda, NMPC data, training, evaluation, report.

    Interrupted, the finished evaluation runs are kept: the same command resumes them."""
    from hevmpc.experiments.config import load_study
    from hevmpc.experiments.pipeline import publish_report, run_stages
    from hevmpc.experiments.stages import study_stages

    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    if scheduler is not None:
        from hevmpc.jobs import require_distributed

        try:
            require_distributed()
        except InputError as exc:
            raise InputError(f"--scheduler: {exc}") from None
    study = load_study(config)
    if quick:
        study = study.quick_version()
    outcomes = run_stages(
        study_stages(study), study, out, quiet=quiet, log=typer.echo, workers=workers, scheduler=scheduler
    )
    index = publish_report(out, out / "stages" / "report" / outcomes[-1].summary["index"])
    typer.echo(f"report: {index}")


def _nec(s: dict) -> str:
    nec = s.get("nec_pct")
    text = "-" if nec is None else f"{nec:+.2f} %"
    return text + ("" if s.get("charge_sustaining") else " (not charge-sustaining)")


def format_summary(s: dict) -> str:
    """One line for a simulation summary."""
    return (
        f"{s['strategy']} on {s['cycle']}: {s['fuel_kg']:.4f} kg fuel "
        f"({s['fuel_l_per_100km']:.2f} L/100 km), SOC {s['soc_initial']:.3f} -> {s['soc_final']:.3f}, "
        f"SOC-corrected {s['fuel_kg_soc_corrected']:.4f} kg, NEC {_nec(s)}, "
        + (
            f"vs DP at equal final SOC {s['vs_dp_eq_pct']:+.2f} %, "
            if s.get("vs_dp_eq_pct") is not None
            else ""
        )
        + f"cost {s['cost_usd']:.3f} US$, "
        f"decision median {s['compute_us']['median']:.1f} us, "
        f"violations {s['constraint_violations']}, fallbacks {s['fallbacks']}"
    )


def _register_optional_commands() -> None:
    """Commands that live beside the code they drive."""
    from hevmpc.cycles.route import route_app
    from hevmpc.data.cli import collect_command
    from hevmpc.dp.cli import dp_command
    from hevmpc.export.cli import export_command
    from hevmpc.learn.cli import train_command
    from hevmpc.pil.cli import pil_command
    from hevmpc.preview.cli import predict_app
    from hevmpc.sweep.cli import sweep_command

    app.command("dp")(dp_command)
    app.command("collect")(collect_command)
    app.command("train")(train_command)
    app.command("export")(export_command)
    app.command("pil")(pil_command)
    app.command("sweep")(sweep_command)
    app.add_typer(route_app, name="route", help="Repeated-route drives with the SUMO traffic simulator.")
    app.add_typer(predict_app, name="predict", help="Forecasters of the preview (imperfect preview).")


_register_optional_commands()


def _show_flags_plain() -> None:
    """Help without a value type beside a flag: typer 0.29 prints ``--force <bool>``, as if the
    flag took a value. Every command's help goes through ``TyperOption.display_type_rich``."""
    from typer.core import TyperOption

    shown = getattr(TyperOption, "display_type_rich", None)
    if shown is None:  # another typer: nothing to correct
        return

    def display_type_rich(self: TyperOption, ctx: Any) -> str | None:
        return None if self.is_flag else shown(self, ctx)

    TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign,assignment]


_show_flags_plain()


def _fail(message: str, code: int) -> NoReturn:
    typer.echo(" ".join(message.split()), err=True)
    sys.exit(code)


def _usage_error(exc: typer.TyperException) -> str:
    """Typer's usage error (its vendored click's ``UsageError``, a ``TyperException``) as one
    line that names the command."""
    ctx = getattr(exc, "ctx", None)
    where = f"{ctx.command_path}: " if ctx is not None else ""
    return f"error: {where}{exc.format_message()}"


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; bad input or usage exits 2 with one ``error:`` line, faults exit 1 with a
    traceback, SIGINT / SIGTERM exit 130 / 143 with one line after the work has cleaned up."""
    from hevmpc.interrupts import Interrupted, stop_on_signals

    # argv None: this is the program, about to exit when the command returns
    with stop_on_signals(restore=argv is not None):
        try:
            # not standalone: typer would print usage errors as a box of several lines
            code = app(args=argv, prog_name="hevmpc", standalone_mode=False)
        except InputError as exc:
            _fail(f"error: {exc}", 2)
        except Interrupted as exc:
            word = "interrupted" if exc.signum == signal.SIGINT else "terminated"
            _fail("; ".join([word, *getattr(exc, "__notes__", ())]), exc.exit_code)
        except typer.TyperException as exc:
            # typer's NoArgsIsHelpError (told by name, as typer does): the help, already printed
            if type(exc).__name__ == "NoArgsIsHelpError":
                if exc.format_message():
                    typer.echo(exc.format_message())
                sys.exit(0)
            _fail(_usage_error(exc), exc.exit_code)
        except typer.Abort:
            _fail("aborted", 1)
    if code == INTERRUPTED_EXIT:  # typer's answer to a bare KeyboardInterrupt
        _fail("interrupted", code)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
