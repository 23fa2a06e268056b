"""`hevmpc collect`: NMPC-labelled dataset of the default study, of a collection file, or of a
folder of drives (``--drives``), with the default study's, the file's or ``--vehicle``'s vehicle."""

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
    """A collection file: what to collect on, how, and with which vehicle."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    vehicle: str | None = None
    """Built-in vehicle name or vehicle file (``--vehicle`` overrides it); default: paper."""
    drives: DriveSource | None = None
    """The drives; may be left out when ``--drives`` gives them."""
    collect: dict[str, object]


def _from_file(path: Path):
    from hevmpc.data.collect import CollectionConfig

    data = validate_toml(CollectFile, read_settings_text(path, "collection file"), str(path))
    try:
        config = CollectionConfig.model_validate(data.collect)
    except ValidationError as exc:
        raise InputError(f"{path}: collect.{describe_validation_error(exc)}") from None
    return data.drives, config, data.vehicle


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
    config = CollectionConfig(
        soc0=c.soc0,
        min_samples=c.min_samples,
        horizon=study.nmpc.horizon,
        seed=c.seed,
        soc_range=c.soc_range,
        soc_reset_steps=c.soc_reset_steps,
        speed_scales=c.speed_scales,
    )
    return source, config, study.vehicle


def _at_sample_time(cycle, sample_time_s: float):
    """``cycle`` on the vehicle's sample time (route drives are written at 1 s)."""
    from hevmpc.cycles.cycle import Cycle

    if abs(cycle.sample_time_s - sample_time_s) <= 1e-12:
        return cycle
    return Cycle.from_arrays(
        cycle.name,
        cycle.time_s,
        cycle.speed_mps,
        cycle.grade_pct,
        sample_time_s=sample_time_s,
        source=cycle.source,
        metadata=cycle.metadata,
    )


def _drives_from_dir(folder: Path, sample_time_s: float):
    """The drives of ``--drives``: a ``route drives`` folder's trained drives (with a line that
    says so), or every cycle CSV of a folder, by file name."""
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.cycles.route.drives import DRIVES_FILE, DriveSet

    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder (--drives takes a folder of cycle CSVs or of route drives)")
    if (folder / DRIVES_FILE).exists():
        drive_set = DriveSet.from_dir(folder)
        trained = drive_set.trained
        if not trained:
            raise InputError(f"{folder}: none of its route drives is in the trained set")
        note = (
            f"{folder}: route drives: collecting on its {len(trained)} trained drives of "
            f"{len(drive_set.drives)} (the untrained ones are left for evaluation)"
        )
        return [_at_sample_time(c, sample_time_s) for c in trained], note
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".csv")
    if not files:
        raise InputError(f"{folder}: no cycle files (*.csv) and no {DRIVES_FILE}")
    return [Cycle.from_csv(p, sample_time_s=sample_time_s) for p in files], None


def _drives(source: DriveSource, progress: bool, sample_time_s: float):
    from hevmpc.cycles.registry import resolve_cycle

    if source.cycles:
        return [
            _at_sample_time(resolve_cycle(n, sample_time_s=sample_time_s), sample_time_s)
            for n in source.cycles
        ]
    if source.route is None or source.n_drives is None or source.seed is None:
        raise InputError("collect: [drives] needs `cycles`, or `route`, `n_drives` and `seed`")
    from hevmpc.cycles.route import generate_drives, load_route
    from hevmpc.cycles.route.drives import DEFAULT_UNTRAINED_FRACTION

    fraction = DEFAULT_UNTRAINED_FRACTION if source.untrained_fraction is None else source.untrained_fraction
    drive_set = generate_drives(
        load_route(source.route), source.n_drives, source.seed, untrained_fraction=fraction, progress=progress
    )
    return [_at_sample_time(c, sample_time_s) for c in drive_set.trained]


def collect_command(
    out: Annotated[Path, typer.Option("--out", help="Dataset folder to create.")],
    config: Annotated[
        Path | None,
        typer.Option("--config", help="Collection file (TOML, tables drives and collect, key vehicle)."),
    ] = None,
    drives_dir: Annotated[
        Path | None,
        typer.Option(
            "--drives",
            help="Folder of cycle CSVs, or of hevmpc route drives (with drives.json: its trained "
            "drives only): the drives, instead of the default study's or the file's.",
        ),
    ] = None,
    vehicle: Annotated[
        str | None,
        typer.Option(
            "--vehicle",
            help="Built-in vehicle name (hevmpc vehicle list) or vehicle file (TOML): the NMPC's and "
            "the demand's; default: the file's vehicle key, else paper.",
        ),
    ] = None,
    preview: Annotated[
        str | None,
        typer.Option(
            "--preview",
            help="What the NMPC is told of the next N steps: perfect (the drives' true future) or a "
            "forecast, constant, decay, markov or nn (the one the network will be deployed with); "
            "default: the file's collect.preview, else perfect.",
        ),
    ] = None,
    predictor: Annotated[
        Path | None,
        typer.Option(
            "--predictor",
            help="Predictor folder (hevmpc predict fit) for --preview markov, decay or nn; default: "
            "the file's collect.predictor, else the one shipped for the default route.",
        ),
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
    from hevmpc.vehicle.registry import resolve_vehicle

    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    if out.exists() and not force:
        raise InputError(f"{out}: output folder exists (use --force to replace it)")
    source, collection, file_vehicle = _from_file(config) if config else _default()
    given = {"preview": preview, "predictor": None if predictor is None else str(predictor)}
    collection = collection.model_copy(update={k: v for k, v in given.items() if v is not None})
    veh = resolve_vehicle(vehicle if vehicle is not None else file_vehicle)
    progress = progress_enabled(quiet)
    if drives_dir is not None:
        drives, note = _drives_from_dir(drives_dir, veh.sample_time_s)
        if note and not quiet:
            typer.echo(note)
    elif source is None:
        raise InputError(f"{config}: no drives table (or give --drives DIR)")
    else:
        drives = _drives(source, progress, veh.sample_time_s)
    if out.exists():  # --force, and the inputs are good: the old dataset goes only now
        shutil.rmtree(out)
    try:
        meta = collect(
            drives, collection, out, vehicle=veh, workers=workers, scheduler=scheduler, progress=progress
        )
    except Interrupted as exc:
        kept = describe_partial(out)
        if kept is not None:
            exc.add_note(kept)
        raise
    if not quiet:
        derived = f" (NMPC lambda {meta['lambda']})" if meta["lambda"].startswith("derived") else ""
        typer.echo(
            f"{meta['samples']} samples ({meta['trainable']} trainable) from {len(drives)} drives "
            f"with vehicle {meta['vehicle']['name']!r}{derived} -> {out}"
        )
