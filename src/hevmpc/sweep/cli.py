"""`hevmpc sweep`: a sweep file's variants x cycles x strategies into a results folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hevmpc.errors import InputError


def sweep_command(
    config: Annotated[
        Path, typer.Option("--config", help="Sweep file (TOML: tables sweep, grid, scale.NAME, variant).")
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Results folder (results.parquet, parts, figures, report.md).")
    ],
    workers: Annotated[int, typer.Option("--workers", help="Local worker processes.")] = 1,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Dask scheduler address, e.g. tcp://host:8786 (needs the extra cluster: hevmpc with Dask).",
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Start over in a folder that holds another sweep's results.")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress output.")] = False,
) -> None:
    """Run every variant of a vehicle on every cycle with every strategy; resumes when run again.

    Interrupted, the finished jobs are kept: the same command runs only the rest."""
    from hevmpc.interrupts import Interrupted
    from hevmpc.progress import progress_enabled
    from hevmpc.sweep.config import load_sweep
    from hevmpc.sweep.figures import write_report
    from hevmpc.sweep.run import PARTS_DIR, RESULTS_FILE, require_distributed, run_sweep

    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    if scheduler is not None:
        try:
            require_distributed()
        except InputError as exc:
            raise InputError(f"--scheduler: {exc}") from None
    sweep = load_sweep(config)
    progress = progress_enabled(quiet)
    try:
        frame = run_sweep(sweep, out, workers=workers, scheduler=scheduler, force=force, progress=progress)
    except Interrupted as exc:
        kept = len(list((out / PARTS_DIR).glob("*.json"))) if (out / PARTS_DIR).is_dir() else 0
        exc.add_note(f"{kept} finished jobs kept in {out} (the same command resumes)")
        raise
    report = write_report(out, frame, sweep.parameters, sweep.base_columns, config.stem)
    if not quiet:
        typer.echo(
            f"{len(frame)} runs ({len(sweep.variants)} variants) -> {out / RESULTS_FILE}; report {report}"
        )
