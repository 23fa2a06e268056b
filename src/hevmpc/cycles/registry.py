"""Cycle names: built-in standard cycles, built-in route drives, or a CSV path."""

from __future__ import annotations

from pathlib import Path

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError


def list_cycles(*, include_route_drives: bool = True) -> list[dict[str, object]]:
    """Built-in cycles as ``{name, duration_s, distance_km, source}``; route drives after the
    standard cycles (generated with SUMO on first use, then cached)."""
    from hevmpc.cycles.standard import STANDARD_CYCLE_NAMES, standard_cycle

    rows = [standard_cycle(name).describe() for name in STANDARD_CYCLE_NAMES]
    if include_route_drives:
        from hevmpc.cycles.route import list_builtin_drives

        rows.extend(list_builtin_drives())
    return rows


def resolve_cycle(name_or_path: str, *, sample_time_s: float = 1.0) -> Cycle:
    """A built-in cycle by name, or a cycle CSV by path."""
    from hevmpc.cycles.standard import STANDARD_CYCLE_NAMES, standard_cycle

    if name_or_path in STANDARD_CYCLE_NAMES:
        return standard_cycle(name_or_path, sample_time_s=sample_time_s)
    if name_or_path.startswith("route-"):
        from hevmpc.cycles.route import builtin_drive

        return builtin_drive(name_or_path)
    path = Path(name_or_path)
    if path.suffix.lower() == ".csv" or path.exists():
        if not path.exists():
            raise InputError(f"{path}: no such cycle file")
        return Cycle.from_csv(path, sample_time_s=sample_time_s)
    raise InputError(
        f"unknown cycle {name_or_path!r}: not a built-in name (see `hevmpc cycles list`) nor a CSV file"
    )
