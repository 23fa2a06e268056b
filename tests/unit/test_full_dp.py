"""The full-operation DP (SOC x engine state) against brute force and against the plant."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.full import FullDpPolicy, FullDpProblem
from hevmpc.dp.model import BRAKING, STANDSTILL, TRACTION
from hevmpc.dp.settings import default_dp_settings, with_overrides
from hevmpc.dp.solver import DpProblem
from hevmpc.errors import InputError
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.registry import resolve_vehicle


def short_cycle() -> Cycle:
    """Ten seconds: pull away, cruise, brake, stop, pull away again."""
    v = [0.0, 3.0, 6.0, 8.0, 8.5, 8.5, 6.0, 3.0, 0.0, 0.0, 4.0]
    return Cycle.from_arrays("short", np.arange(len(v), dtype=float), v)


@pytest.fixture(scope="module")
def dwell_vehicle():
    """Full operation with a 2 s minimum on-time and an accessory load, to exercise both."""
    return resolve_vehicle("full").with_params(
        {"operation.min_engine_on_s": 2.0, "operation.accessory_load_w": 300.0}
    )


def test_the_paper_dp_refuses_a_full_vehicle():
    with pytest.raises(InputError, match=r"hevmpc\.dp\.full"):
        DpProblem(resolve_vehicle("full"), short_cycle())


def test_full_dp_equals_brute_force(dwell_vehicle):
    """Every sequence of engine states and engine-torque columns through the plant itself (exact
    SOC, the minimum on-time by the plant's own rule): the DP finds the cheapest."""
    cycle = short_cycle()
    s = with_overrides(default_dp_settings(), soc_points=4001, split_points=3)
    problem = FullDpProblem(dwell_vehicle, cycle, s)
    kinds = problem.tables.kind
    assert {int(x) for x in kinds} == {STANDSTILL, BRAKING, TRACTION}
    options: list[list[tuple[bool, float]]] = []
    for k, kind in enumerate(kinds):
        if kind == TRACTION:  # off, or on at each of the step's own splits
            options.append([(False, 0.0)] + [(True, float(u)) for u in problem.tables.split[k]])
        elif kind == BRAKING:
            options.append([(False, 0.0), (True, 0.0)])
        else:
            options.append([(False, 0.0)])
    plant = Plant(dwell_vehicle)
    drive = plant.prepare(dwell_vehicle.demand(cycle))
    soc0, dt = 0.6, dwell_vehicle.sample_time_s
    best = np.inf
    for seq in itertools.product(*options):
        soc, on_time, fuel = soc0, 0.0, 0.0
        for k, (on, u) in enumerate(seq):
            r = plant.step(drive, k, soc, u, engine_on=on, engine_on_time_s=on_time)
            if r.violation:
                break
            fuel += r.fuel_rate_gps * dt
            soc = r.soc_next
            on_time = on_time + dt if r.engine_on else 0.0
        else:
            best = min(best, fuel + float(problem.terminal_cost_g(np.array([soc]), soc0)[0]))
    result = problem.solve(soc0)
    dp_cost = float(np.sum(result.fuel_g)) + result.terminal_cost_g
    assert np.isfinite(best)
    assert dp_cost >= best - 1e-9  # nothing beats the exhaustive search
    assert dp_cost == pytest.approx(best, abs=2e-3)
    assert result.engine_starts >= 1


def test_the_replay_is_the_dp_trajectory_and_the_plant_never_overrides(dwell_vehicle, urban):
    policy = FullDpPolicy(dwell_vehicle, cycle=urban)
    t = simulate(urban, policy)
    r = policy.result
    assert np.array_equal(t["soc"], r.soc[:-1]) and t.soc_final == r.soc_final
    assert np.array_equal(t["engine_on"], r.engine_on)
    assert t.fuel_kg == pytest.approx(r.fuel_kg, rel=1e-12)
    s = t.summary()
    assert s["constraint_violations"] == 0 and s["overrides"] == 0
    assert s["engine_starts"] == r.engine_starts


def test_full_operation_saves_fuel_against_the_paper_dp(urban):
    from hevmpc.dp.solver import solve_dp

    full = FullDpProblem(resolve_vehicle("full"), urban).solve()
    paper = solve_dp(resolve_vehicle("paper"), urban)
    assert full.fuel_kg < 0.95 * paper.fuel_kg
    assert abs(full.soc_final - paper.soc_final) < 0.01
