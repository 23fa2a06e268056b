"""The sweep file (SPEC "Sweeps"): a base vehicle, its variants, the cycles and the strategies.

``[grid]`` maps dotted keys of the vehicle file to lists of values: every combination is a
variant. ``[scale.NAME]`` multiplies a group of keys (scalars or tables, element by element) by
each of its ``factors``: a motor's torque scale is its torque limits and its map's torque axis
at once, which no single key of the vehicle file holds; it is a column ``scale.NAME``. Scales
combine with the grid. ``[[variant]]`` tables list further variants explicitly (dotted keys to
values). A variant's changes are validated as a vehicle file is, all before any work starts.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.settings_io import read_settings_text, validate_toml
from hevmpc.vehicle.vehicle import Vehicle

SCALE_PREFIX = "scale."
"""Column prefix of a ``[scale.NAME]`` group's factor."""
STRATEGIES = ("rule", "ecms", "aecms", "nmpc", "dp")
"""What a sweep runs (``dnn`` needs a network trained for each variant: not a sweep's job)."""


class SweepSection(BaseModel):
    """``[sweep]``: what every variant is run on."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    vehicle: str = "paper"
    """Built-in vehicle name or vehicle file (relative to the sweep file): the base vehicle."""
    cycles: list[str] = Field(min_length=1)
    """Built-in cycle names, cycle CSV files or folders of drives (relative to the sweep file)."""
    strategies: list[str] = Field(min_length=1)
    """Any of rule, ecms, aecms, nmpc, dp."""
    dp_reference: bool = True
    """Add dp_eq_fuel_kg and vs_dp_eq_pct (the DP held to each run's own final SOC) to every row."""
    soc0: float | None = None
    """Initial SOC of every run; default: the variant's SOC_ref."""
    horizon: int = Field(default=10, ge=1)
    """The NMPC's prediction horizon (steps)."""


class ScaleGroup(BaseModel):
    """``[scale.NAME]``: keys multiplied together by each factor."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    keys: list[str] = Field(min_length=1)
    factors: list[float] = Field(min_length=1)


class SweepFile(BaseModel):
    """A sweep file: ``[sweep]``, ``[grid]``, ``[scale.NAME]`` and ``[[variant]]``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sweep: SweepSection
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    scale: dict[str, ScaleGroup] = Field(default_factory=dict)
    variant: list[dict[str, Any]] = Field(default_factory=list)


@dataclass(frozen=True)
class Variant:
    """One vehicle of the sweep: its parameters as columns and the vehicle they make."""

    index: int
    columns: dict[str, Any]
    """Dotted key (or ``scale.NAME``) -> value, for every swept parameter."""
    vehicle: Vehicle


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: its variants, cycles and strategies."""

    section: SweepSection
    variants: list[Variant]
    cycles: list[Cycle]
    identity: dict[str, Any]
    """What the results depend on (a resumed sweep must have the same)."""
    base_columns: dict[str, Any]
    """The base vehicle's value of each swept parameter (factor 1 for a scale)."""

    @property
    def parameters(self) -> list[str]:
        """The swept parameters' column names, in the file's order."""
        return list(self.variants[0].columns) if self.variants else []


def _scaled(value: Any, factor: float) -> Any:
    if isinstance(value, list):
        return [_scaled(v, factor) for v in value]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError
    return float(value) * factor


def _lookup(data: dict[str, Any], key: str, where: str) -> Any:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise InputError(f"{where}: vehicle parameter {key!r}: unknown key")
        node = node[part]
    return node


def _variant_changes(
    file: SweepFile, base: Vehicle, where: str
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(columns, with_params changes) of every variant, in order."""
    base_data = base.params.model_dump(mode="python")
    for key, values in file.grid.items():
        _lookup(base_data, key, f"{where}: [grid]")
        if not values:
            raise InputError(f"{where}: [grid] {key!r}: no values")
    for name, group in file.scale.items():
        for key in group.keys:
            value = _lookup(base_data, key, f"{where}: [scale.{name}]")
            try:
                _scaled(value, 1.0)
            except TypeError:
                raise InputError(
                    f"{where}: [scale.{name}] {key!r}: not a number or table of numbers"
                ) from None
    axes: list[tuple[str, list[Any]]] = list(file.grid.items())
    axes += [(f"{SCALE_PREFIX}{name}", list(g.factors)) for name, g in file.scale.items()]
    out = []

    def changes_of(columns: dict[str, Any]) -> dict[str, Any]:
        changes = {k: v for k, v in columns.items() if not k.startswith(SCALE_PREFIX)}
        for name, group in file.scale.items():
            factor = float(columns[f"{SCALE_PREFIX}{name}"])
            for key in group.keys:
                changes[key] = _scaled(_lookup(base_data, key, where), factor)
        return changes

    if axes:
        for combination in itertools.product(*(v for _, v in axes)):
            columns = dict(zip((k for k, _ in axes), combination, strict=True))
            out.append((columns, changes_of(columns)))
    for listed in file.variant:
        for key in listed:
            if key.startswith(SCALE_PREFIX):
                raise InputError(f"{where}: [[variant]] {key!r}: scales belong in [scale.NAME]")
            _lookup(base_data, key, f"{where}: [[variant]]")
        out.append((dict(listed), dict(listed)))
    if not out:
        return [({}, {})]
    # every variant gets every column: the base vehicle's value (or factor 1) where it sets none
    names = list(dict.fromkeys(k for columns, _ in out for k in columns))
    filled = []
    for columns, changes in out:
        full = {
            k: columns.get(k, 1.0 if k.startswith(SCALE_PREFIX) else _lookup(base_data, k, where))
            for k in names
        }
        filled.append((full, changes))
    return filled


def _drives_of(entry: str, base_dir: Path, sample_time_s: float) -> list[Cycle]:
    from hevmpc.cycles.registry import resolve_cycle

    path = Path(entry) if Path(entry).is_absolute() else base_dir / entry
    if not path.is_dir():
        if path.exists():
            entry = str(path)
        return [resolve_cycle(entry, sample_time_s=sample_time_s)]
    from hevmpc.cycles.route.drives import DRIVES_FILE, DriveSet

    if (path / DRIVES_FILE).exists():
        drives = DriveSet.from_dir(path).drives
    else:
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() == ".csv")
        if not files:
            raise InputError(f"{path}: no cycle files (*.csv) and no {DRIVES_FILE}")
        drives = [Cycle.from_csv(p, sample_time_s=sample_time_s) for p in files]
    for d in drives:
        if abs(d.sample_time_s - sample_time_s) > 1e-12:
            raise InputError(f"{path}: drive {d.name!r} has sample time {d.sample_time_s:g} s")
    return drives


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file: every variant built (an invalid override is an
    ``InputError`` naming the key), every cycle loaded; no work done."""
    import hashlib
    import json

    import numpy as np

    from hevmpc.vehicle.registry import resolve_vehicle

    path = Path(path)
    file = validate_toml(SweepFile, read_settings_text(path, "sweep file"), str(path))
    section = file.sweep
    unknown = [s for s in section.strategies if s not in STRATEGIES]
    if unknown:
        raise InputError(f"{path}: [sweep] strategies: {unknown[0]!r} (known: {', '.join(STRATEGIES)})")
    if len(set(section.strategies)) != len(section.strategies):
        raise InputError(f"{path}: [sweep] strategies: listed twice")
    vehicle_ref = section.vehicle
    if not Path(vehicle_ref).is_absolute() and (path.parent / vehicle_ref).is_file():
        vehicle_ref = str(path.parent / vehicle_ref)
    base = resolve_vehicle(vehicle_ref)
    variants = []
    for i, (columns, changes) in enumerate(_variant_changes(file, base, str(path))):
        try:
            vehicle = base.with_params(changes) if changes else base
        except InputError as exc:
            raise InputError(f"{path}: variant {i} ({_describe(columns)}): {exc}") from None
        if section.soc0 is not None:
            b = vehicle.params.battery
            if not b.soc_lower <= section.soc0 <= b.soc_upper:
                raise InputError(
                    f"{path}: [sweep] soc0 {section.soc0}: outside variant {i}'s SOC bounds "
                    f"[{b.soc_lower}, {b.soc_upper}]"
                )
        variants.append(Variant(i, columns, vehicle))
    cycles = [c for entry in section.cycles for c in _drives_of(entry, path.parent, base.sample_time_s)]
    names = [c.name for c in cycles]
    if len(set(names)) != len(names):
        raise InputError(
            f"{path}: [sweep] cycles: two drives named {next(n for n in names if names.count(n) > 1)!r}"
        )
    identity = {
        "sweep": section.model_dump(mode="json", exclude={"vehicle", "cycles"}),
        "variants": [
            {"columns": json.loads(json.dumps(v.columns)), "vehicle": v.vehicle.content_hash}
            for v in variants
        ],
        "cycles": [
            {
                "name": c.name,
                "sha256": hashlib.sha256(
                    np.concatenate([c.time_s, c.speed_mps, c.grade_pct]).tobytes()
                ).hexdigest()[:16],
            }
            for c in cycles
        ],
    }
    base_data = base.params.model_dump(mode="python")
    base_columns = {
        k: 1.0 if k.startswith(SCALE_PREFIX) else _lookup(base_data, k, str(path))
        for k in (variants[0].columns if variants else {})
    }
    return Sweep(section, variants, cycles, identity, base_columns)


def _describe(columns: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in columns.items()) or "the base vehicle"
