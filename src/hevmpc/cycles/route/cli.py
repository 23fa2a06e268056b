"""``hevmpc route drives``: repeated drives of a route with SUMO, written as cycle files."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from hevmpc.cycles.route.drives import (
    DEFAULT_N_DRIVES,
    DEFAULT_UNTRAINED_FRACTION,
    FIGURE_FILE,
    generate_drives,
)
from hevmpc.cycles.route.figure import plot_drives
from hevmpc.cycles.route.model import DEFAULT_ROUTE, load_route
from hevmpc.outputs import atomic_output_dir, check_output_dir

DEFAULT_SEED = 0

route_app = typer.Typer(no_args_is_help=True, help="Repeated-route drives with the SUMO traffic simulator.")


@route_app.callback()
def _route() -> None:
    """Repeated-route drives with the SUMO traffic simulator."""


@route_app.command("drives")
def drives_command(
    out: Annotated[Path, typer.Option("--out", help="Output folder (written whole or not at all).")],
    route: Annotated[
        str, typer.Option("--route", help=f"Route: {DEFAULT_ROUTE!r} or a route file (.toml or .json).")
    ] = DEFAULT_ROUTE,
    n: Annotated[int, typer.Option("--n", help="Number of drives.")] = DEFAULT_N_DRIVES,
    seed: Annotated[
        int, typer.Option("--seed", help="Random seed; the same seed gives the same files.")
    ] = DEFAULT_SEED,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar and no summary.")] = False,
) -> None:
    """Simulate K drives of a route through background traffic and write them as cycle CSVs.

    Writes drive_000.csv ... (1 Hz cycle files), drives.json (route, seed, each drive's traffic
    and driver settings, trained or untrained set, length, duration, stops) and drives.png
    (speed against distance: the trained mean +-1.5 sigma and the untrained drives). See
    docs/route.md.
    """

    the_route = load_route(route)
    check_output_dir(out, force=force)
    show_progress = not quiet and sys.stdout.isatty()
    with atomic_output_dir(out, force=force) as tmp:
        drive_set = generate_drives(
            the_route, n, seed, untrained_fraction=DEFAULT_UNTRAINED_FRACTION, progress=show_progress
        )
        drive_set.to_dir(tmp)
        plot_drives(drive_set, tmp / FIGURE_FILE)
    if not quiet:
        redrawn = sum(len(i["redraws"]) for i in drive_set.info)
        n_trained = len(drive_set.trained)
        typer.echo(
            f"{len(drive_set.drives)} drives of {the_route.name} ({n_trained} trained, "
            f"{len(drive_set.drives) - n_trained} untrained, {redrawn} redrawn) in {out}"
        )
