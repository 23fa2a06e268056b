"""Vehicles by name or file: ``--vehicle NAME|FILE`` (SPEC "Vehicles").

``paper`` is the default vehicle (``default_vehicle.toml``) in the paper's operation: the engine
runs whenever the car drives and u = Te/Td in [0, 1]. ``full`` is the same car (the same file,
every number unchanged) in full-hybrid operation: ``[operation] mode = "full"``, the engine off
when the motor drives alone, load-point shifting (u > 1), a fuel cost per start and a minimum
on-time (docs/model.md, "Full operation"). Anything that is not a built-in name is a path to a
vehicle TOML file, validated as ``load_vehicle`` does.
"""

from __future__ import annotations

import functools
from pathlib import Path

from hevmpc.errors import InputError
from hevmpc.vehicle.vehicle import Vehicle

DEFAULT_VEHICLE_NAME = "paper"
FULL_VEHICLE_NAME = "full"
FULL_OPERATION_CHANGES: dict[str, object] = {
    "name": "default-p2-compact-hybrid-full",
    "operation.mode": "full",
}
"""The ``full`` vehicle: the default vehicle with these parameters changed (start fuel, minimum
on-time and accessory load are the default file's)."""
_BUILTIN = {
    DEFAULT_VEHICLE_NAME: "the default vehicle (default_vehicle.toml), the paper's operation",
    FULL_VEHICLE_NAME: "the default vehicle in full-hybrid operation: engine off, load-point shifting, "
    "start fuel, minimum on-time",
}


def vehicle_names() -> dict[str, str]:
    """The built-in vehicles and a line about each."""
    return dict(_BUILTIN)


@functools.cache
def full_vehicle() -> Vehicle:
    """The built-in ``full`` vehicle, built once."""
    return Vehicle.default().with_params(FULL_OPERATION_CHANGES)


def resolve_vehicle(name_or_path: str | Path | None) -> Vehicle:
    """A built-in vehicle by name, or the vehicle file at that path (None: the default)."""
    if name_or_path is None or str(name_or_path) == DEFAULT_VEHICLE_NAME:
        return Vehicle.default()
    if str(name_or_path) == FULL_VEHICLE_NAME:
        return full_vehicle()
    path = Path(name_or_path)
    if not path.exists() and path.suffix == "":
        raise InputError(
            f"unknown vehicle {str(name_or_path)!r} (built-in: {', '.join(_BUILTIN)}; or a TOML file)"
        )
    return Vehicle.from_file(path)
