"""`hevmpc collect`: NMPC-labelled dataset of the default study, or of a collection file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from pydantic import BaseModel, ConfigDict, ValidationError

from hevmpc.errors import InputError
from hevmpc.settings_io import describe_validation_error, read_settings_text, validate_toml


class DriveSource(BaseModel):
    """The drives to collect on: named cycles / CSV files, or drives of a route."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cycles: list[str] | None = None
    route: str | None = None
    n_drives: int | None = None
    untrained_fraction: float | None = None
    seed: int | None = None


class CollectFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    drives: DriveSource
    collect: dict[str, object]


def _from_file(path: Path):
    from hevmpc.data.collect import CollectionConfig

    data = validate_toml(CollectFile, read_settings_text(path, "collection file"), str(path))
    try:
        config = CollectionConfig.model_validate(data.collect)
    except ValidationError as exc:
        raise InputError(f"{path}: collect.{describe_validation_error(exc)}") from None
    return data.drives, config


def _default():
    from hevmpc.data.collect import CollectionConfig
    from hevmpc.experiments.config import load_study

    study = load_study()
    source = DriveSource(
        route=study.drives.route,
        n_drives=study.drives.n_drives,
        untrained_fraction=study.drives.untrained_fraction,
        seed=study.drives.seed,
    )
    c = study.collect
    config = CollectionConfig(soc0=c.soc0, min_samples=c.min_samples, horizon=study.nmpc.horizon, seed=c.seed)
    return source, config


def _drives(source: DriveSource, progress: bool):
    from hevmpc.cycles.registry import resolve_cycle

    if source.cycles:
        return [resolve_cycle(name) for name in source.cycles]
    if source.route is None or source.n_drives is None or source.seed is None:
        raise InputError("collect: [drives] needs `cycles`, or `route`, `n_drives` and `seed`")
    from hevmpc.cycles.route import generate_drives, load_route
    from hevmpc.cycles.route.drives import DEFAULT_UNTRAINED_FRACTION

    fraction = DEFAULT_UNTRAINED_FRACTION if source.untrained_fraction is None else source.untrained_fraction
    drive_set = generate_drives(
        load_route(source.route), source.n_drives, source.seed, untrained_fraction=fraction, progress=progress
    )
    return drive_set.trained


def collect_command(
    out: Annotated[Path, typer.Option("--out", help="Dataset folder to create.")],
    config: Annotated[
        Path | None, typer.Option("--config", help="Collection file (TOML, tables drives and collect).")
    ] = None,
    workers: Annotated[int, typer.Option("--workers", help="Local worker processes.")] = 2,
    scheduler: Annotated[
        str | None, typer.Option("--scheduler", help="Dask scheduler address, e.g. tcp://host:8786.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing dataset folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress output.")] = False,
) -> None:
    """Run the NMPC in closed loop over drives and store its solutions as a dataset.

    Interrupted, it resumes where it stopped when run again with the same arguments."""
    import shutil

    from hevmpc.data.collect import collect, describe_partial
    from hevmpc.interrupts import Interrupted
    from hevmpc.progress import progress_enabled

    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    if out.exists():
        if not force:
            raise InputError(f"{out}: output folder exists (use --force to replace it)")
        shutil.rmtree(out)
    source, collection = _from_file(config) if config else _default()
    progress = progress_enabled(quiet)
    drives = _drives(source, progress)
    try:
        meta = collect(drives, collection, out, workers=workers, scheduler=scheduler, progress=progress)
    except Interrupted as exc:
        kept = describe_partial(out)
        if kept is not None:
            exc.add_note(kept)
        raise
    if not quiet:
        typer.echo(
            f"{meta['samples']} samples ({meta['trainable']} trainable) from {len(drives)} drives -> {out}"
        )
