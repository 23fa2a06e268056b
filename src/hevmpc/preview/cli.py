"""``hevmpc predict``: fit a forecaster of the preview on training drives (SPEC "Preview")."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.outputs import atomic_output_dir, check_output_dir
from hevmpc.preview.neural import FIT_ITERATIONS
from hevmpc.preview.predictor import (
    FITTED_KINDS,
    PREDICTOR_FILE,
    fit_forecaster,
    save_predictor,
    training_route,
)

predict_app = typer.Typer(no_args_is_help=True, help="Forecasters of the preview (imperfect preview).")


@predict_app.callback()
def _predict() -> None:
    """Fit the forecasters that ``hevmpc simulate --preview KIND --predictor DIR`` reads."""


def _drives(folder: Path | None) -> tuple[list[Cycle], str | None]:
    """The training drives: a route drives folder's trained set (``drives.json``), every cycle
    CSV of another folder, or without a folder the built-in trained drives of the default route."""
    if folder is None:
        from hevmpc.cycles.route.builtin import builtin_trained_drives

        drives = builtin_trained_drives()
    elif not folder.is_dir():
        raise InputError(f"{folder}: no such folder of drives")
    elif (folder / "drives.json").exists():
        from hevmpc.cycles.route.drives import DriveSet

        drives = DriveSet.from_dir(folder).trained
    else:
        drives = [Cycle.from_csv(path) for path in sorted(folder.glob("*.csv"))]
        if not drives:
            raise InputError(f"{folder}: no cycle CSV files")
    return drives, training_route(drives)


@predict_app.command("fit")
def fit_command(
    out: Annotated[Path, typer.Option("--out", help="Predictor folder to write (predictor.json).")],
    kind: Annotated[str, typer.Option("--kind", help="markov, decay or nn.")] = "markov",
    drives: Annotated[
        Path | None,
        typer.Option(
            "--drives",
            help="Training drives: a route drives folder (its trained set) or a folder of cycle CSVs; "
            "default: the built-in trained drives of the default route.",
        ),
    ] = None,
    horizon: Annotated[
        int, typer.Option("--horizon", help="Horizon N the decay or the network is fitted over.")
    ] = 10,
    iterations: Annotated[
        int, typer.Option("--iterations", help="Full-batch Adam iterations of the nn fit.")
    ] = FIT_ITERATIONS,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
) -> None:
    """Fit a forecaster on training drives and write its predictor folder."""
    if kind not in FITTED_KINDS:
        raise InputError(f"--kind {kind!r}: not one of {', '.join(FITTED_KINDS)}")
    if horizon < 2:
        raise InputError(f"--horizon {horizon}: must be at least 2")
    if iterations < 1:
        raise InputError(f"--iterations {iterations}: must be at least 1")
    check_output_dir(out, force=force)
    cycles, route = _drives(drives)
    forecaster = fit_forecaster(kind, cycles, horizon, nn_iterations=iterations)
    with atomic_output_dir(out, force=force) as tmp:
        save_predictor(forecaster, tmp)
    typer.echo(f"{kind} predictor fitted on {len(cycles)} drives (route {route}) -> {out / PREDICTOR_FILE}")
