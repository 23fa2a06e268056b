"""Repeated drives of one urban route with the SUMO traffic simulator (docs/route.md).

The paper's study is a daily commute: many speed profiles of one 9.6 km route, similar but never
equal, split into trained drives and untrained ones that stray outside the trained band
(Fig. 2). This package makes such drives: a route file (``load_route``), SUMO drives through
background traffic (``generate_drives``), their files (``DriveSet.to_dir``), the representative
average drive (``average_profile``), built-in drives by name, and the ``hevmpc route`` command.
"""

from hevmpc.cycles.route.builtin import builtin_drive, list_builtin_drives
from hevmpc.cycles.route.cli import route_app
from hevmpc.cycles.route.drives import DriveSet, generate_drives
from hevmpc.cycles.route.model import DEFAULT_ROUTE, Route, Segment, Signal, Traffic, load_route
from hevmpc.cycles.route.statistics import average_profile
from hevmpc.cycles.route.sumo_tools import SumoError, SumoNotFoundError

__all__ = [
    "DEFAULT_ROUTE",
    "DriveSet",
    "Route",
    "Segment",
    "Signal",
    "SumoError",
    "SumoNotFoundError",
    "Traffic",
    "average_profile",
    "builtin_drive",
    "generate_drives",
    "list_builtin_drives",
    "load_route",
    "route_app",
]
