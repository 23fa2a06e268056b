"""The full-operation NMPC's mixed-integer search (``[full] search = "bonmin"``): its objective is
the cost the policy's own NLP gives its schedule, never below the best of all 2^N schedules (brute
force), its schedules admissible, and in closed loop its requests the plant's and above the DP."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from tests.conftest import urban_cycle
from tests.unit.test_full_nmpc import with_full
from tests.unit.test_full_strategies import FULL_TOLERANCE_PCT, assert_minimum_on_time

from hevmpc.dp.reference import dp_reference
from hevmpc.dp.study import vehicle_lambda
from hevmpc.pil.c_nmpc import nmpc_full_data_text, python_nmpc
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_full import Schedule
from hevmpc.policies.nmpc_minlp import MinlpScheduleSearch, dwell_sum_up_rounding
from hevmpc.policies.nmpc_problem import StageData
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.registry import resolve_vehicle

HORIZON = 5
"""Short enough for brute force over every engine-state sequence at each observation."""
COST_TOLERANCE_G = 1e-3
"""The solvers' tolerance on a horizon's cost (g)."""


def test_bonmins_schedule_costs_what_the_nlp_says_and_no_less_than_brute_force():
    full = resolve_vehicle("full")
    lam = vehicle_lambda(full)
    bonmin = NmpcPolicy(full, HORIZON, equivalence_factor=lam, settings=with_full(search="bonmin"))
    search = bonmin._search
    assert isinstance(search, MinlpScheduleSearch)
    reference = NmpcPolicy(full, HORIZON, equivalence_factor=lam, settings=with_full(candidates=0))
    gap = reference.settings.min_split_interval
    checked: list[tuple[float, float]] = []

    def cost(obs: Observation, engine_on: np.ndarray, starts: int) -> float:
        idle = int(np.count_nonzero(engine_on & obs.preview.moving & (obs.preview.demand_torque_nm <= 0)))
        stage = StageData.for_schedule(obs.preview, HORIZON, gap, engine_on)
        solution = reference.solver.solve(obs.soc, stage, None)
        if not solution.accepted:
            return np.inf
        return solution.objective_g + search.outside_cost_g(Schedule(engine_on, starts, idle, 0.0))

    class Probe(Policy):
        preview_steps = HORIZON

        def decide(self, obs: Observation) -> Decision:
            step = reference.step(obs)
            if obs.moving and obs.step % 9 == 0:
                rules = search.rules(obs)
                (found,) = search.schedules(obs)
                assert rules.starts(found.engine_on) == found.starts
                best = np.inf
                for bits in itertools.product([False, True], repeat=HORIZON):
                    eff = np.array(bits) & rules.moving
                    starts = rules.starts(eff)
                    if starts is not None:
                        best = min(best, cost(obs, eff, starts))
                own = cost(obs, found.engine_on, found.starts)
                # the MINLP's objective is its schedule's cost by the policy's NLP, and no
                # schedule is cheaper than the cheapest of all
                assert found.screen_cost_g == pytest.approx(own, abs=COST_TOLERANCE_G)
                assert own >= best - COST_TOLERANCE_G
                checked.append((own, best))
            return Decision(step.u, step.fallback, step.engine_on)

    simulate(urban_cycle(150), Probe(full), soc0=0.6)
    assert len(checked) >= 8
    # bonmin finds the brute-force optimum on most of them (its branch and bound is exact for
    # its relaxation's local optima only: a heuristic on this nonconvex problem)
    found_best = sum(own <= best + COST_TOLERANCE_G for own, best in checked)
    assert found_best >= 0.75 * len(checked), checked


@pytest.mark.parametrize("search", ["bonmin", "relaxed"])
def test_closed_loop_is_admissible_and_above_the_dp(urban, search):
    full = resolve_vehicle("full")
    policy = NmpcPolicy(
        full, HORIZON, equivalence_factor=vehicle_lambda(full), settings=with_full(search=search)
    )
    t = simulate(urban, policy, soc0=0.6)
    s = t.summary()
    assert s["constraint_violations"] == 0 and s["overrides"] == 0 and s["fallbacks"] == 0
    assert not t["engine_on"][t["speed_mps"] <= 0].any()
    assert_minimum_on_time(t, full)
    ref = dp_reference(full, urban, t.soc_initial, t.soc_final)
    assert ref is not None
    assert 100.0 * (t.fuel_kg / ref.fuel_kg - 1.0) >= -FULL_TOLERANCE_PCT


def test_the_c_port_refuses_the_mixed_integer_search():
    full = resolve_vehicle("full")
    policy = python_nmpc(full, with_full(search="bonmin"), vehicle_lambda(full))
    with pytest.raises(ValueError, match='search = "bonmin": the C port screens'):
        nmpc_full_data_text(policy)


def test_sum_up_rounding_keeps_the_relaxed_sum_and_the_plants_rules():
    moving = np.ones(8, dtype=bool)
    none = np.zeros(8)
    # the rounded sum follows the relaxed one within half a step
    half = np.full(8, 0.5)
    got = dwell_sum_up_rounding(half, none, moving, 1, False, 0)
    assert np.all(np.abs(np.cumsum(half) - np.cumsum(got)) <= 0.5 + 1e-12)
    # a start runs the minimum on-time, a running engine its owed steps, a must-run step runs
    assert dwell_sum_up_rounding(np.array([1.0] + [0.0] * 7), none, moving, 3, False, 0).tolist() == [
        True, True, True, False, False, False, False, False
    ]  # fmt: skip
    assert dwell_sum_up_rounding(np.zeros(8), none, moving, 3, True, 2)[:3].tolist() == [True, True, False]
    must = none.copy()
    must[5] = 1.0
    got = dwell_sum_up_rounding(np.zeros(8), must, moving, 1, False, 0)
    assert got.tolist() == [False] * 5 + [True] + [False] * 2
    # a stop of the car stops the engine
    stop = moving.copy()
    stop[2] = False
    got = dwell_sum_up_rounding(np.ones(8), none, stop, 3, True, 3)
    assert not got[2] and got[[0, 1, 3]].all()
