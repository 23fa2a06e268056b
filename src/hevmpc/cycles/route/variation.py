"""What makes one drive of the route differ from the next, and the two sets of drives.

A drive's conditions are drawn from a scenario with the drive's own random generator:
the time of day (which sets the background demand through a daily profile), a shift of every
signal's offset, the ego vehicle's departure within the signal cycles and its driver's SUMO
Krauss parameters. Trained drives come from the ``nominal`` scenario, the paper's repeated
commute; untrained drives from shifted conditions, heavier traffic or another driver, so that
they stray outside the trained drives' band (paper Fig. 2). The numbers are assumptions, chosen
around SUMO's default passenger car (accel 2.6 m/s^2, decel 4.5 m/s^2, sigma 0.5, tau 1 s,
speed factor 1 with deviation 0.1); docs/route.md discusses them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hevmpc.cycles.route.model import Route

TRAINED, UNTRAINED = "trained", "untrained"

# Background demand over a weekday, as a fraction of the morning peak hour; entry h is the hour
# starting at h:00 and is taken to hold at h:30, linear in between. A generic double-peaked urban
# profile (morning and evening commute), not counts from the paper's route.
HOURLY_DEMAND_FRACTION = (
    0.15, 0.10, 0.08, 0.07, 0.10, 0.25, 0.55, 0.90, 1.00, 0.80, 0.70, 0.72,
    0.75, 0.75, 0.75, 0.80, 0.90, 1.00, 0.95, 0.75, 0.55, 0.45, 0.35, 0.25,
)  # fmt: skip

OFFSET_SHIFT_S = 8.0
"""Each signal's offset moves by up to this much either way from drive to drive (plans retimed,
detector actuation); drives then meet the green wave differently."""
EGO_EMERGENCY_DECEL_MPS2 = 4.9
"""The ego driver never brakes harder; keeps every drive within the cycle validator's 5 m/s^2."""
BACKGROUND_DRIVER = {
    "accel": 2.6,
    "decel": 4.5,
    "sigma": 0.5,
    "tau": 1.0,
    "speedFactor": "normc(1,0.1,0.2,2)",
}
"""SUMO's default passenger car, the same in every drive."""


@dataclass(frozen=True)
class Uniform:
    """A uniform distribution on ``[low, high]``."""

    low: float
    high: float

    def draw(self, rng: np.random.Generator) -> float:
        """One draw from ``rng``."""
        return float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class ClippedNormal:
    """A normal distribution whose draws are clipped to ``[low, high]``."""

    mean: float
    sd: float
    low: float
    high: float

    def draw(self, rng: np.random.Generator) -> float:
        """One draw from ``rng``, clipped to the bounds."""
        return float(np.clip(rng.normal(self.mean, self.sd), self.low, self.high))


@dataclass(frozen=True)
class DriverModel:
    """Distributions of the ego driver's SUMO Krauss parameters."""

    speed_factor: ClippedNormal
    """Desired speed as a multiple of the speed limit."""
    accel_mps2: Uniform
    decel_mps2: Uniform
    """Comfortable braking; at most ``EGO_EMERGENCY_DECEL_MPS2``."""
    sigma: Uniform
    """Driver imperfection (random deceleration), 0 to 1."""
    tau_s: Uniform
    """Desired time headway."""


@dataclass(frozen=True)
class Scenario:
    """What one kind of drive is drawn from (departure time, demand, driver) and the set it belongs to."""

    name: str
    drive_set: str
    description: str
    time_of_day_h: Uniform
    demand_multiplier: float
    """On top of the daily profile: 1 for an ordinary day."""
    driver: DriverModel


NOMINAL_DRIVER = DriverModel(
    speed_factor=ClippedNormal(1.0, 0.04, 0.9, 1.1),
    accel_mps2=Uniform(1.8, 2.4),
    decel_mps2=Uniform(3.0, 3.8),
    sigma=Uniform(0.3, 0.5),
    tau_s=Uniform(1.0, 1.4),
)
"""The commuter of the trained drives: a calm version of SUMO's default car."""
OTHER_DRIVER = DriverModel(
    speed_factor=ClippedNormal(1.15, 0.03, 1.08, 1.22),
    accel_mps2=Uniform(2.8, 3.4),
    decel_mps2=Uniform(4.0, 4.5),
    sigma=Uniform(0.1, 0.25),
    tau_s=Uniform(1.0, 1.1),
)
"""A brisker driver: faster than the limit, harder accelerations, more erratic. Its headway
stays at 1 s or more: Krauss with tau below the 1 s step length lets cars collide."""

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "nominal",
            TRAINED,
            "the commute: leaves between 8:30 and 9:30 on an ordinary day, the usual driver",
            Uniform(8.5, 9.5),
            1.0,
            NOMINAL_DRIVER,
        ),
        Scenario(
            "heavy-traffic",
            UNTRAINED,
            "leaves in the peak hour (7:45-8:45) on a day with twice the usual traffic, the usual driver",
            Uniform(7.75, 8.75),
            2.0,
            NOMINAL_DRIVER,
        ),
        Scenario(
            "other-driver",
            UNTRAINED,
            "the commute's times and traffic, another, brisker driver",
            Uniform(8.5, 9.5),
            1.0,
            OTHER_DRIVER,
        ),
    )
}
TRAINED_SCENARIO = "nominal"
UNTRAINED_SCENARIOS = ("heavy-traffic", "other-driver")
"""Untrained drives take these in turn."""


def demand_fraction(time_of_day_h: float) -> float:
    """The daily profile at a time of day (hours), periodic over 24 h."""
    hours = np.arange(len(HOURLY_DEMAND_FRACTION) + 1) + 0.5
    values = np.append(HOURLY_DEMAND_FRACTION, HOURLY_DEMAND_FRACTION[0])
    t = (time_of_day_h - 0.5) % 24.0 + 0.5
    return float(np.interp(t, hours, values))


@dataclass(frozen=True)
class DriveSettings:
    """Everything drawn for one drive: with the route, it fixes the SUMO run."""

    scenario: str
    drive_set: str
    sumo_seed: int
    time_of_day_h: float
    demand_factor: float
    """Daily profile at the departure time, times the scenario's multiplier."""
    arterial_veh_per_h_per_lane: float
    cross_veh_per_h: float
    ego_depart_s: float
    """Simulated time at which the ego vehicle is due to depart (after the warm-up)."""
    signal_offsets_s: tuple[float, ...]
    speed_factor: float
    accel_mps2: float
    decel_mps2: float
    sigma: float
    tau_s: float

    def traffic(self) -> dict[str, object]:
        """The drive's traffic conditions and SUMO seed, floats rounded to 4 decimals, for ``drives.json``."""
        keys = (
            "time_of_day_h",
            "demand_factor",
            "arterial_veh_per_h_per_lane",
            "cross_veh_per_h",
            "ego_depart_s",
            "signal_offsets_s",
            "sumo_seed",
        )
        d = asdict(self)
        return {k: _rounded(d[k]) for k in keys}

    def driver(self) -> dict[str, float]:
        """The ego driver's Krauss parameters rounded to 4 decimals, for ``drives.json``."""
        keys = ("speed_factor", "accel_mps2", "decel_mps2", "sigma", "tau_s")
        return {k: round(float(getattr(self, k)), 4) for k in keys}


def _rounded(x: object) -> object:
    if isinstance(x, float):
        return round(x, 4)
    if isinstance(x, tuple | list):
        return [_rounded(v) for v in x]
    return x


def draw_settings(route: Route, scenario: Scenario, rng: np.random.Generator) -> DriveSettings:
    """One drive's conditions; the draws are rounded so that drives.json holds them exactly."""
    signals = [s.signal for s in route.segments if s.signal is not None]
    tod = round(scenario.time_of_day_h.draw(rng), 4)
    factor = round(demand_fraction(tod) * scenario.demand_multiplier, 4)
    longest_cycle = max((s.cycle_s for s in signals), default=0.0)
    offsets = tuple(
        round((s.offset_s + rng.uniform(-OFFSET_SHIFT_S, OFFSET_SHIFT_S)) % s.cycle_s, 3) for s in signals
    )
    driver = scenario.driver
    return DriveSettings(
        scenario=scenario.name,
        drive_set=scenario.drive_set,
        sumo_seed=int(rng.integers(0, 2**31 - 1)),
        time_of_day_h=tod,
        demand_factor=factor,
        arterial_veh_per_h_per_lane=round(route.traffic.peak_veh_per_h_per_lane * factor, 3),
        cross_veh_per_h=round(route.traffic.cross_peak_veh_per_h * factor, 3),
        ego_depart_s=float(round(route.traffic.warmup_s + rng.uniform(0.0, longest_cycle))),
        signal_offsets_s=offsets,
        speed_factor=round(driver.speed_factor.draw(rng), 4),
        accel_mps2=round(driver.accel_mps2.draw(rng), 4),
        decel_mps2=round(min(driver.decel_mps2.draw(rng), EGO_EMERGENCY_DECEL_MPS2), 4),
        sigma=round(driver.sigma.draw(rng), 4),
        tau_s=round(driver.tau_s.draw(rng), 4),
    )
