"""Vehicles by name or file: ``--vehicle NAME|FILE`` (SPEC "Vehicles").

``paper`` is the default vehicle (``default_vehicle.toml``) in the paper's operation: the engine
runs whenever the car drives and u = Te/Td in [0, 1]. Anything that is not a built-in name is a
path to a vehicle TOML file, validated as ``load_vehicle`` does.
"""

from __future__ import annotations

from pathlib import Path

from hevmpc.errors import InputError
from hevmpc.vehicle.vehicle import Vehicle

DEFAULT_VEHICLE_NAME = "paper"
_BUILTIN = {DEFAULT_VEHICLE_NAME: "the default vehicle (default_vehicle.toml), the paper's operation"}


def vehicle_names() -> dict[str, str]:
    """The built-in vehicles and a line about each."""
    return dict(_BUILTIN)


def resolve_vehicle(name_or_path: str | Path | None) -> Vehicle:
    """A built-in vehicle by name, or the vehicle file at that path (None: the default)."""
    if name_or_path is None or str(name_or_path) == DEFAULT_VEHICLE_NAME:
        return Vehicle.default()
    path = Path(name_or_path)
    if not path.exists() and path.suffix == "":
        raise InputError(
            f"unknown vehicle {str(name_or_path)!r} (built-in: {', '.join(_BUILTIN)}; or a TOML file)"
        )
    return Vehicle.from_file(path)
