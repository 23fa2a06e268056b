"""Drive-to-drive variation and the average drive, on synthetic traces (no SUMO needed)."""

from __future__ import annotations

import numpy as np
import pytest

from hevmpc.cycles.cycle import MAX_ACCEL_MPS2, Cycle
from hevmpc.cycles.route import average_profile, load_route
from hevmpc.cycles.route.drives import drive_sets
from hevmpc.cycles.route.statistics import distance_m, speed_by_distance
from hevmpc.cycles.route.variation import (
    EGO_EMERGENCY_DECEL_MPS2,
    HOURLY_DEMAND_FRACTION,
    SCENARIOS,
    TRAINED,
    UNTRAINED,
    demand_fraction,
    draw_settings,
)
from hevmpc.errors import InputError


def _trace(cruise_mps: float, stop_at_m: float | None, wait_s: float, length_m: float = 2000.0) -> Cycle:
    """Accelerate at 1.5 m/s^2, cruise, brake at 1.5 m/s^2; optionally stop once on the way."""
    a, dt = 1.5, 0.1
    v, s, t = 0.0, 0.0, 0.0
    ts, vs = [0.0], [0.0]
    stopped = stop_at_m is None
    while True:
        target = stop_at_m if not stopped else length_m
        braking = v * v / (2 * a) >= target - s
        v = max(v - a * dt, 0.0) if braking else min(v + a * dt, cruise_mps)
        s += v * dt
        t += dt
        ts.append(t)
        vs.append(v)
        if braking and v == 0.0:
            if stopped:
                ts.append(t + 1.0)  # so that the 1 s grid ends at rest
                vs.append(0.0)
                break
            stopped = True
            ts.append(t + wait_s)
            vs.append(0.0)
            t += wait_s
    return Cycle.from_arrays(f"synthetic-{cruise_mps}", ts, vs)


def test_drive_sets_split_trained_then_untrained_in_turn() -> None:
    sets = drive_sets(12, 0.25)
    assert sets[:9] == ["nominal"] * 9
    assert sets[9:] == ["heavy-traffic", "other-driver", "heavy-traffic"]
    assert drive_sets(3, 0.0) == ["nominal"] * 3
    assert all(SCENARIOS[s].drive_set == UNTRAINED for s in drive_sets(4, 1.0))
    assert SCENARIOS["nominal"].drive_set == TRAINED


def test_settings_are_drawn_from_the_generator_only() -> None:
    route = load_route("default")
    first = draw_settings(route, SCENARIOS["nominal"], np.random.default_rng(5))
    again = draw_settings(route, SCENARIOS["nominal"], np.random.default_rng(5))
    other = draw_settings(route, SCENARIOS["nominal"], np.random.default_rng(6))
    assert first == again
    assert first != other
    assert len(first.signal_offsets_s) == route.n_signals
    signals = [s.signal for s in route.segments if s.signal is not None]
    assert all(0 <= o < s.cycle_s for o, s in zip(first.signal_offsets_s, signals, strict=True))
    assert first.ego_depart_s >= route.traffic.warmup_s


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_driver_parameters_stay_in_their_ranges(name: str) -> None:
    scenario = SCENARIOS[name]
    route = load_route("default")
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = draw_settings(route, scenario, rng)
        d = scenario.driver
        assert d.speed_factor.low <= s.speed_factor <= d.speed_factor.high
        assert s.decel_mps2 <= EGO_EMERGENCY_DECEL_MPS2 < MAX_ACCEL_MPS2
        assert s.accel_mps2 < MAX_ACCEL_MPS2
        assert 0.0 <= s.sigma <= 1.0
        assert s.tau_s >= 1.0  # Krauss needs tau >= the 1 s step, or cars collide
        assert scenario.time_of_day_h.low <= s.time_of_day_h <= scenario.time_of_day_h.high


def test_untrained_conditions_are_shifted() -> None:
    route = load_route("default")
    rng = np.random.default_rng(1)
    nominal = [draw_settings(route, SCENARIOS["nominal"], rng) for _ in range(50)]
    heavy = [draw_settings(route, SCENARIOS["heavy-traffic"], rng) for _ in range(50)]
    brisk = [draw_settings(route, SCENARIOS["other-driver"], rng) for _ in range(50)]
    assert min(h.arterial_veh_per_h_per_lane for h in heavy) > max(
        n.arterial_veh_per_h_per_lane for n in nominal
    )
    assert np.mean([b.speed_factor for b in brisk]) > np.mean([n.speed_factor for n in nominal]) + 0.1


def test_daily_profile() -> None:
    assert demand_fraction(8.5) == pytest.approx(1.0)
    assert demand_fraction(3.5) == pytest.approx(HOURLY_DEMAND_FRACTION[3])
    assert demand_fraction(23.9) == pytest.approx(demand_fraction(-0.1))
    assert demand_fraction(8.0) == pytest.approx(
        0.5 * (HOURLY_DEMAND_FRACTION[7] + HOURLY_DEMAND_FRACTION[8])
    )


def test_speed_by_distance_of_a_stop() -> None:
    c = _trace(14.0, 1000.0, 30.0)
    s = distance_m(c)
    assert s[-1] == pytest.approx(c.distance_km * 1000.0)
    v = speed_by_distance(c, np.array([0.0, 500.0, s[-1]]))
    assert v[0] == 0.0 and v[1] == pytest.approx(14.0) and v[-1] == 0.0
    near_stop = speed_by_distance(c, np.linspace(950.0, 1050.0, 1001))
    assert near_stop.min() < 1e-6  # the standstill is one point in distance


def test_average_profile_keeps_length_duration_and_common_stops() -> None:
    drives = [
        _trace(14.0, 1000.0, 30.0),
        _trace(15.0, 1010.0, 50.0),
        _trace(13.0, 990.0, 20.0),
        _trace(14.5, None, 0.0),
    ]
    avg = average_profile(drives)
    assert avg.name == "route-average"
    assert avg.distance_km == pytest.approx(np.mean([d.distance_km for d in drives]), rel=0.005)
    assert avg.duration_s == pytest.approx(np.mean([d.duration_s for d in drives]), abs=1.0)
    assert np.max(np.abs(avg.accel_mps2)) <= MAX_ACCEL_MPS2
    assert avg.stops == 2  # the stop three drives out of four made, and the end
    assert avg.speed_mps[0] == 0.0 and avg.speed_mps[-1] == 0.0
    assert np.max(avg.speed_mps) <= 15.0 + 1e-9


def test_average_of_one_drive_is_that_drive() -> None:
    drive = _trace(14.0, 1000.0, 30.0)
    avg = average_profile([drive])
    assert avg.duration_s == pytest.approx(drive.duration_s, abs=1.0)
    assert avg.distance_km == pytest.approx(drive.distance_km, rel=0.005)
    assert avg.stops == drive.stops


def test_average_without_common_stop_stands_at_the_end() -> None:
    drives = [_trace(14.0, 1000.0, 40.0), _trace(14.0, None, 0.0), _trace(13.0, None, 0.0)]
    avg = average_profile(drives)
    assert avg.duration_s == pytest.approx(np.mean([d.duration_s for d in drives]), abs=1.0)
    assert avg.stops == 1


def test_average_needs_drives() -> None:
    with pytest.raises(InputError):
        average_profile([])
