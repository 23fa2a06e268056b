"""Built-in standard cycles against their published figures (SPEC: Drive-cycle files)."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest

from hevmpc.cycles.cycle import MAX_ACCEL_MPS2, MPH_TO_MPS, Cycle
from hevmpc.cycles.standard import (
    ECE15_OPERATIONS,
    EUDC_OPERATIONS,
    STANDARD_CYCLE_NAMES,
    nedc_breakpoints,
    nedc_segments,
    official_figures,
    standard_cycle,
)
from hevmpc.errors import InputError

# Published maximum speeds, km/h: EPA 56.7 mph (UDDS) and 59.9 mph (HWFET), GTR 15, R83.
OFFICIAL_MAX_KPH = {
    "udds": 56.7 * MPH_TO_MPS * 3.6,
    "hwfet": 59.9 * MPH_TO_MPS * 3.6,
    "wltc3": 131.3,
    "nedc": 120.0,
}

# The published distances are rounded (EPA to 0.01 mi, R83's ECE-15 "theoretical distance" to
# 1 m, which is 1.5 m short of the integral of its own piecewise-linear table). Every trace starts
# and ends at rest, so the trapezoid and rectangle rules give the same distance: what is left is
# that rounding, well inside 0.5 %.
DISTANCE_RTOL = 0.005


def test_names() -> None:
    assert set(STANDARD_CYCLE_NAMES) >= {"udds", "hwfet", "wltc3", "nedc"}
    assert set(OFFICIAL_MAX_KPH) == set(STANDARD_CYCLE_NAMES)


@pytest.mark.parametrize("name", STANDARD_CYCLE_NAMES)
def test_duration_distance_and_max_speed(name: str) -> None:
    cycle = standard_cycle(name)
    duration_s, distance_km = official_figures(name)
    assert cycle.name == name
    assert cycle.sample_time_s == 1.0
    assert cycle.duration_s == duration_s
    assert cycle.n_points == int(duration_s) + 1
    assert cycle.distance_km == pytest.approx(distance_km, rel=DISTANCE_RTOL)
    assert cycle.speed_mps.max() * 3.6 == pytest.approx(OFFICIAL_MAX_KPH[name], abs=0.05)
    assert cycle.speed_mps[0] == 0.0 and cycle.speed_mps[-1] == 0.0
    assert np.all(cycle.grade_pct == 0.0)
    assert cycle.source and cycle.metadata["official_duration_s"] == duration_s


def test_distances_to_published_rounding() -> None:
    """Tighter than the 0.5 % bound: each trace rounds to its published figure."""
    mi = 1000.0 / 1609.344
    assert round(standard_cycle("udds").distance_km * mi, 2) == 7.45
    assert round(standard_cycle("hwfet").distance_km * mi, 2) == 10.26
    assert round(standard_cycle("wltc3").distance_km * 1000) == 23266
    assert standard_cycle("nedc").distance_km == pytest.approx(11.007, abs=0.007)


@pytest.mark.parametrize("name", STANDARD_CYCLE_NAMES)
def test_passes_cycle_validation(name: str) -> None:
    cycle = standard_cycle(name)
    assert np.max(np.abs(cycle.accel_mps2)) <= MAX_ACCEL_MPS2
    again = Cycle.from_arrays(name, cycle.time_s, cycle.speed_mps, cycle.grade_pct)
    np.testing.assert_array_equal(again.speed_mps, cycle.speed_mps)


@pytest.mark.parametrize("name", ["udds", "hwfet", "wltc3"])
def test_data_files_are_plain_csv(name: str) -> None:
    text = (resources.files("hevmpc.cycles") / "data" / f"{name}.csv").read_text(encoding="utf-8")
    header, *rows = text.splitlines()
    assert header in {"time_s,speed_mph", "time_s,speed_kph"}
    assert [int(r.split(",")[0]) for r in rows] == list(range(len(rows)))
    assert all(len(r.split(",")[1].split(".")[1]) == 1 for r in rows)  # the official 0.1 resolution


def test_wltc3_phases() -> None:
    """GTR 15 class 3b: Low 0-589 s, Medium 589-1022 s, High 1022-1477 s, Extra High 1477-1800 s."""
    v_kph = standard_cycle("wltc3").speed_mps * 3.6
    assert v_kph[:590].max() == pytest.approx(56.5)
    assert v_kph[589:1023].max() == pytest.approx(76.6)
    assert v_kph[1022:1478].max() == pytest.approx(97.4)
    assert v_kph[1477:].max() == pytest.approx(131.3)


def test_nedc_segments() -> None:
    cycle = standard_cycle("nedc")
    v_kph = cycle.speed_mps * 3.6
    segments = nedc_segments()
    assert [s[0] for s in segments] == ["ECE-15 #1", "ECE-15 #2", "ECE-15 #3", "ECE-15 #4", "EUDC"]
    assert cycle.metadata["segments"] == segments
    ece = [v_kph[int(a) : int(b) + 1] for _, a, b in segments[:4]]
    for label, start, end in segments[:4]:
        assert end - start == 195
        assert v_kph[int(start) : int(end) + 1].max() == pytest.approx(50.0), label
    for rep in ece[1:]:
        np.testing.assert_array_equal(rep, ece[0])
    _, start, end = segments[4]
    assert (start, end) == (780, 1180)
    assert v_kph[780:].max() == pytest.approx(120.0)
    ece_km = float(np.trapezoid(ece[0], dx=1.0)) / 3600
    eudc_km = float(np.trapezoid(v_kph[780:], dx=1.0)) / 3600
    assert ece_km == pytest.approx(1.013, rel=0.002)  # R83: 1.013 km; the table integrates to 1.0146
    assert eudc_km == pytest.approx(6.955, rel=0.0005)  # R83: 6.955 km
    assert cycle.stops == 4 * 3 + 1


@pytest.mark.parametrize(
    ("operations", "breakdown"),
    [
        # R83 Annex 4a 6.1.1: idle 60, decel clutch disengaged 9, gear change 8, accel 36,
        # steady 57, decel 25 s: 195 s.
        (
            ECE15_OPERATIONS,
            {"idle": 60, "decel_clutch": 9, "gear": 8, "accel": 36, "cruise": 57, "decel": 25},
        ),
        # R83 Annex 4a 6.1.2: idle 40, decel clutch disengaged 10, gear change 6, accel 103,
        # steady 209, decel 32 s: 400 s.
        (
            EUDC_OPERATIONS,
            {"idle": 40, "decel_clutch": 10, "gear": 6, "accel": 103, "cruise": 209, "decel": 32},
        ),
    ],
)
def test_nedc_tables_match_regulation_breakdown(operations, breakdown) -> None:
    got: dict[str, float] = {}
    for op in operations:
        got[op.kind] = got.get(op.kind, 0) + op.duration_s
        rate = (op.v_to_kph - op.v_from_kph) / 3.6 / op.duration_s
        if op.accel_mps2 is None:
            assert op.kind in {"idle", "cruise", "gear"}
        else:
            assert rate == pytest.approx(op.accel_mps2, abs=0.02), op  # the table's rounded value
        if op.kind in {"idle", "cruise"}:
            assert op.v_from_kph == op.v_to_kph
    assert got == breakdown


def test_nedc_breakpoints_are_continuous() -> None:
    t, v = nedc_breakpoints()
    assert t[0] == 0 and t[-1] == 1180 and v[0] == 0 and v[-1] == 0
    assert np.all(np.diff(t) > 0)


def test_other_sample_time() -> None:
    fine = standard_cycle("nedc", sample_time_s=0.5)
    assert fine.sample_time_s == 0.5 and fine.duration_s == 1180.0 and fine.n_points == 2361
    assert fine.distance_km == pytest.approx(standard_cycle("nedc").distance_km, rel=1e-12)  # linear
    udds = standard_cycle("udds", 2.0)
    assert udds.duration_s == 1368.0
    np.testing.assert_array_equal(udds.speed_mps, standard_cycle("udds").speed_mps[::2])


def test_cached_and_case_insensitive() -> None:
    assert standard_cycle("udds") is standard_cycle("UDDS ")
    assert standard_cycle("udds").source == "EPA UDDS (fastsim 3.1.0 data)"
    assert not standard_cycle("wltc3").speed_mps.flags.writeable


@pytest.mark.parametrize("bad", ["ftp75", "", "nedc2"])
def test_unknown_name(bad: str) -> None:
    with pytest.raises(InputError, match=r"unknown standard cycle.*udds, hwfet, wltc3, nedc"):
        standard_cycle(bad)
    with pytest.raises(InputError, match="known cycles"):
        official_figures(bad)


@pytest.mark.parametrize("dt", [0.0, -1.0, float("nan")])
def test_bad_sample_time(dt: float) -> None:
    with pytest.raises(InputError, match="sample time"):
        standard_cycle("udds", dt)
