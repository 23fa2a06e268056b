"""The route file: segments, signalised intersections and background traffic (docs/route.md).

A route is a one-way urban arterial driven from its first segment to its last. Each segment has
a length, a speed limit, a number of lanes and an optional grade; the intersection at the end of
a segment may be signalised (cycle time, green split for the route's direction, offset), in which
case a two-way cross street crosses there. Route files are TOML or JSON; every rule below is
checked on load and a violation is an ``InputError`` that names the file and the field, for
example ``my_route.toml: segments[3].signal.green_split: ...``.
"""

from __future__ import annotations

import json
import tomllib
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hevmpc.errors import InputError

DEFAULT_ROUTE = "default"
"""Name of the shipped route, ``default_route.toml`` beside this module."""
DEFAULT_ROUTE_FILE = "default_route.toml"

# Limits of the route format. They bound what the SUMO model is meant for (urban and suburban
# roads driven by a passenger car), not what SUMO can represent.
MIN_SEGMENT_M = 20.0
"""Shorter edges leave no room between two junctions for a car to stop and queue."""
MAX_SEGMENT_M = 10_000.0
MAX_ROUTE_M = 50_000.0
"""Keeps one drive well under a minute of simulation (a route is one commute, not a tour)."""
MIN_SPEED_LIMIT_KPH = 10.0
MAX_SPEED_LIMIT_KPH = 130.0
"""The highest motorway limit in Europe; the cycle validator's 70 m/s is far above it."""
MAX_LANES = 5
MAX_GRADE_PCT = 15.0
"""Steeper than any arterial; beyond it the vehicle model's grade force is outside its maps' range."""
MIN_CYCLE_S = 30.0
MAX_CYCLE_S = 240.0
"""Common bounds of fixed-time signal cycles (traffic-engineering practice: 30 s to 4 min)."""
YELLOW_S = 3.0
"""Amber after each green (the usual minimum for 50 km/h approaches)."""
ALL_RED_S = 1.0
"""Clearance, all red, after each amber."""
MIN_GREEN_S = 5.0
"""Shortest green a phase may get, for either direction."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Signal(_Frozen):
    """A fixed-time signal at the end of a segment, with a cross street.

    Each cycle is: route green, amber, all red, cross green, amber, all red. The route's share
    ``green_split * cycle_s`` includes its amber; the cross street gets the rest.
    """

    cycle_s: float = Field(ge=MIN_CYCLE_S, le=MAX_CYCLE_S)
    """Cycle time of the signal program."""
    green_split: float = Field(gt=0.0, lt=1.0)
    """Fraction of the cycle given to the route's direction (green plus amber)."""
    offset_s: float = Field(default=0.0, ge=0.0)
    """Time within the cycle, from simulation start, at which the route's green starts; below
    ``cycle_s``. Offsets along the route make its green wave (signal coordination)."""

    @model_validator(mode="after")
    def _check(self) -> Signal:
        if self.offset_s >= self.cycle_s:
            raise ValueError(f"offset_s ({self.offset_s:g} s) must be below cycle_s ({self.cycle_s:g} s)")
        if self.route_green_s < MIN_GREEN_S:
            raise ValueError(
                f"green_split {self.green_split:g} of {self.cycle_s:g} s leaves {self.route_green_s:.3g} s "
                f"of green for the route (at least {MIN_GREEN_S:g} s after {YELLOW_S:g} s amber)"
            )
        if self.cross_green_s < MIN_GREEN_S:
            raise ValueError(
                f"green_split {self.green_split:g} of {self.cycle_s:g} s leaves {self.cross_green_s:.3g} s "
                f"of green for the cross street (at least {MIN_GREEN_S:g} s)"
            )
        return self

    @property
    def route_green_s(self) -> float:
        """Green time of the route's direction in s: its share of the cycle less the amber."""
        return self.green_split * self.cycle_s - YELLOW_S

    @property
    def cross_green_s(self) -> float:
        """Green time of the cross street in s: the rest of the cycle less its amber and two all-red."""
        return (1.0 - self.green_split) * self.cycle_s - YELLOW_S - 2.0 * ALL_RED_S


class Segment(_Frozen):
    """A stretch of the arterial between two intersections."""

    length_m: float = Field(ge=MIN_SEGMENT_M, le=MAX_SEGMENT_M)
    speed_limit_kph: float = Field(ge=MIN_SPEED_LIMIT_KPH, le=MAX_SPEED_LIMIT_KPH)
    lanes: int = Field(ge=1, le=MAX_LANES)
    """Lanes in the route's direction."""
    grade_pct: float = Field(default=0.0, ge=-MAX_GRADE_PCT, le=MAX_GRADE_PCT)
    """Road grade, positive uphill in the direction of travel."""
    signal: Signal | None = None
    """The signal at the end of this segment; none for an unsignalised change of road."""
    name: str = ""
    """Optional label (a street name, a landmark) for figures and logs."""


class Traffic(_Frozen):
    """Background demand of the route at its peak hour; drives scale it by time of day."""

    peak_veh_per_h_per_lane: float = Field(default=600.0, ge=0.0, le=1500.0)
    """Arterial demand per lane at the peak hour, before the drive's scenario multiplier. Below
    the roughly 1800 veh/h/lane saturation flow times the green split, so queues clear."""
    cross_peak_veh_per_h: float = Field(default=200.0, ge=0.0, le=1500.0)
    """Each cross street, each direction, at the peak hour."""
    through_share: float = Field(default=0.4, ge=0.0, le=1.0)
    """Share of the arterial demand that drives the whole route; the rest turns in from a cross
    street at one signal and out at the next (traffic from and to side streets)."""
    warmup_s: float = Field(default=150.0, ge=0.0, le=3600.0)
    """Simulated time before the ego vehicle may depart, so queues have formed."""


class Route(_Frozen):
    """A validated route: the arterial, its signals and its traffic."""

    name: str = Field(min_length=1)
    description: str = ""
    segments: list[Segment] = Field(min_length=1)
    traffic: Traffic = Traffic()

    @model_validator(mode="after")
    def _check(self) -> Route:
        if self.segments[-1].signal is not None:
            raise ValueError(
                f"segments[{len(self.segments) - 1}].signal: the route ends at this intersection, "
                "so a signal there never acts on the drive; remove it"
            )
        if self.length_m > MAX_ROUTE_M:
            raise ValueError(f"route is {self.length_m / 1000:.4g} km, longer than {MAX_ROUTE_M / 1000:g} km")
        return self

    @cached_property
    def length_m(self) -> float:
        """Length of the route in m, the sum of its segments' lengths."""
        return float(sum(s.length_m for s in self.segments))

    @cached_property
    def segment_starts_m(self) -> np.ndarray:
        """Distance from the route start to the start of each segment."""
        return np.concatenate([[0.0], np.cumsum([s.length_m for s in self.segments])[:-1]])

    @property
    def signal_positions_m(self) -> list[float]:
        """Distance from the start to each signalised intersection, in order."""
        ends = self.segment_starts_m + np.array([s.length_m for s in self.segments])
        return [float(e) for e, s in zip(ends, self.segments, strict=True) if s.signal is not None]

    @property
    def n_signals(self) -> int:
        """Number of signalised intersections along the route."""
        return sum(1 for s in self.segments if s.signal is not None)

    def grade_at(self, distance_m: np.ndarray) -> np.ndarray:
        """Grade of the segment at each distance from the start (the last segment past the end)."""
        idx = np.searchsorted(self.segment_starts_m, np.asarray(distance_m, dtype=float), side="right") - 1
        grades = np.array([s.grade_pct for s in self.segments])
        return grades[np.clip(idx, 0, len(self.segments) - 1)]

    def speed_limit_at(self, distance_m: np.ndarray) -> np.ndarray:
        """Speed limit in km/h of the segment at each distance from the start (the last one past the end)."""
        idx = np.searchsorted(self.segment_starts_m, np.asarray(distance_m, dtype=float), side="right") - 1
        limits = np.array([s.speed_limit_kph for s in self.segments])
        return limits[np.clip(idx, 0, len(self.segments) - 1)]

    def to_toml(self) -> str:
        """This route as a route file (TOML) that ``load_route`` reads back unchanged."""
        return _to_toml(self.model_dump())


def _where(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def route_from_data(data: object, *, source: str) -> Route:
    """Validate parsed route data; errors name ``source`` and the field."""
    try:
        return Route.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = tuple(first["loc"])
        message = first["msg"].removeprefix("Value error, ")
        if first["type"] == "extra_forbidden":
            message = "unknown key"
        elif first["type"] == "missing":
            message = "missing key"
        raise InputError(f"{source}: {_where(loc)}: {message}") from None


def load_route(name_or_path: str | Path = DEFAULT_ROUTE) -> Route:
    """The shipped route by name (``"default"``) or a route file (``.toml`` or ``.json``)."""
    if str(name_or_path) == DEFAULT_ROUTE:
        text = resources.files("hevmpc.cycles.route").joinpath(DEFAULT_ROUTE_FILE).read_text()
        return route_from_data(tomllib.loads(text), source=DEFAULT_ROUTE_FILE)
    path = Path(name_or_path)
    source = str(path)
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".json"):
        raise InputError(
            f"{source}: not a route: expected the name {DEFAULT_ROUTE!r} or a .toml or .json route file"
        )
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{source}: no such route file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{source}: cannot read route file ({exc})") from None
    try:
        data = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{source}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None
    return route_from_data(data, source=source)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    return json.dumps(value, ensure_ascii=False)  # a TOML basic string is a JSON string


def _to_toml(data: dict) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict | list)]
    lines += ["", "[traffic]"] + [f"{k} = {_toml_value(v)}" for k, v in data["traffic"].items()]
    for seg in data["segments"]:
        lines += ["", "[[segments]]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in seg.items() if k != "signal"]
        if seg["signal"] is not None:
            body = ", ".join(f"{k} = {_toml_value(v)}" for k, v in seg["signal"].items())
            lines.append(f"signal = {{ {body} }}")
    return "\n".join(lines) + "\n"
