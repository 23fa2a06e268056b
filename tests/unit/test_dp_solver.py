"""The DP against the plant it models and against brute force (STYLE: analytic cross-checks)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.model import BRAKING, STANDSTILL, TRACTION, FloatArray
from hevmpc.dp.settings import DpSettings, default_dp_settings, load_dp_settings, with_overrides
from hevmpc.dp.solver import DpInfeasibleError, DpProblem, solve_dp
from hevmpc.errors import InputError
from hevmpc.vehicle.plant import Plant


def tiny_cycle() -> Cycle:
    """Nine seconds: pull away, cruise, brake to a stop; traction, braking and standstill steps."""
    v = [0.0, 2.0, 4.5, 7.0, 8.5, 9.0, 9.0, 6.0, 3.0, 0.0, 0.0]
    return Cycle.from_arrays("tiny", np.arange(len(v), dtype=float), v)


def settings(**changes) -> DpSettings:
    return with_overrides(default_dp_settings(), **changes)


def test_default_settings_load_and_reject_unknown_keys(tmp_path):
    s = default_dp_settings()
    assert (s.soc_points, s.split_points, s.model) == (401, 101, "plant")
    bad = tmp_path / "dp.toml"
    bad.write_text("soc_pionts = 11\n")
    with pytest.raises(InputError, match="soc_pionts: unknown key"):
        load_dp_settings(bad)
    with pytest.raises(InputError, match="--soc-points"):
        settings(soc_points=1)


def test_dp_step_is_the_plant_step(vehicle):
    """For random (step, SOC, split) the DP's transition and fuel equal Plant.step, and the
    splits the DP admits are exactly those the plant applies without override or violation."""
    cycle = urban_cycle(150, 16.0, "steps")
    problem = DpProblem(vehicle, cycle, settings(split_points=21))
    plant = Plant(vehicle)
    drive = plant.prepare(vehicle.demand(cycle))
    rng = np.random.default_rng(7)
    kinds = problem.tables.kind
    assert {STANDSTILL, BRAKING, TRACTION} <= set(kinds.tolist())
    b = vehicle.params.battery
    checked = 0
    for _ in range(1500):
        k = int(rng.integers(problem.n_steps))
        soc = float(
            rng.choice(
                [
                    rng.uniform(b.soc_lower, b.soc_upper),
                    b.soc_upper - rng.uniform(0, 2e-3),
                    b.soc_lower + rng.uniform(0, 2e-4),
                ]
            )
        )
        index = int(rng.integers(problem.tables.split.shape[1]))
        u = float(problem.tables.split[k, index])
        r = plant.step(drive, k, soc, u)
        soc_next, fuel_g, power_w = problem.step(k, soc, index)
        if kinds[k] == TRACTION:
            admissible = problem.tables.admissible[k, index] and b.soc_lower <= soc_next <= b.soc_upper
            assert admissible == (not r.violation), (k, soc, u)
            if not admissible:
                continue
        else:
            assert not r.violation
        assert soc_next == pytest.approx(r.soc_next, abs=1e-13)
        assert fuel_g == pytest.approx(r.fuel_rate_gps * vehicle.sample_time_s, rel=1e-12, abs=1e-12)
        assert power_w == pytest.approx(r.battery_power_w, rel=1e-9, abs=1e-6)
        checked += 1
    assert checked > 1000


def _brute_force(problem: DpProblem, soc0: float) -> tuple[FloatArray, FloatArray]:
    """Every split sequence, stepped on the DP's model with the exact (off-grid) SOC: the cost of
    each (inf if infeasible) and the sequences, one row each."""
    tables = problem.tables
    b = problem.battery
    traction = np.flatnonzero(tables.kind == TRACTION)
    seqs = np.array(list(itertools.product(range(tables.split.shape[1]), repeat=len(traction))))
    soc = np.full(len(seqs), soc0)
    cost = np.zeros(len(seqs))
    ok = np.ones(len(seqs), dtype=bool)
    for k in range(problem.n_steps):
        if tables.kind[k] == STANDSTILL:
            continue
        state = b.at(soc)
        if tables.kind[k] == TRACTION:
            index = seqs[:, int(np.searchsorted(traction, k))]
            ok &= tables.admissible[k, index]
            power = tables.battery_power_w[k, index]
            cost += tables.fuel_g[k, index]
        else:
            power = problem.braking_power_w(k, state)
        soc, fine = b.soc_next(state, power)
        ok &= fine & (soc >= b.soc_lower) & (soc <= b.soc_upper)
    cost += problem.terminal_cost_g(soc, soc0)
    return np.where(ok & np.isfinite(cost), cost, np.inf), seqs


@pytest.mark.parametrize(
    ("method", "penalty", "soc0"),
    [("penalty", 0.5, 0.6), ("penalty", 2.0, 0.6), ("hard", 1.0, 0.6), ("penalty", 2.0, 0.4019)],
)
def test_dp_equals_brute_force(vehicle, method, penalty, soc0):
    """On a tiny problem (six traction steps, five splits: 15,625 sequences) the DP finds the
    sequence a full enumeration finds, at the same cost; also next to the lower SOC bound, where
    most sequences are infeasible (the boundary line)."""
    s = settings(split_points=5, soc_points=20001, final_soc_method=method)
    problem = DpProblem(vehicle, tiny_cycle(), s.model_copy(update={"penalty_factor": penalty}))
    cost, seqs = _brute_force(problem, soc0)
    order = np.argsort(cost)
    best = cost[order[0]]
    assert np.isfinite(best)
    result = problem.solve(soc0)
    traction = problem.tables.kind == TRACTION
    grid = problem.tables.split[traction]
    dp_seq = np.argmin(np.abs(grid - result.u[traction][:, None]), axis=1)
    if cost[order[1]] - best > 1e-3:  # a unique optimum, clear of the grid error: the same sequence
        assert dp_seq.tolist() == seqs[order[0]].tolist()
    else:  # near-ties: the DP's sequence is one of the enumeration's best
        assert cost[np.flatnonzero((seqs == dp_seq).all(axis=1))[0]] - best < 1e-3
    assert float(np.sum(result.fuel_g)) + result.terminal_cost_g == pytest.approx(best, rel=1e-12)
    assert result.cost_to_go_start_g == pytest.approx(best, abs=1e-2)
    if soc0 < 0.41:
        assert np.mean(np.isinf(cost)) > 0.5
    if penalty == 0.5:  # a cheap penalty makes draining the battery worth it: all electric
        assert dp_seq.tolist() == [0] * int(traction.sum())
    else:
        assert len(set(dp_seq.tolist())) > 1


def test_infeasible_start_is_an_input_error(vehicle):
    s = settings(final_soc_method="hard")
    # the motor's zero-torque losses drain the battery during traction: SOC 0.4 cannot last
    with pytest.raises(DpInfeasibleError, match="lowest feasible initial SOC"):
        solve_dp(vehicle, urban_cycle(150, 14.0, "drain"), soc0=vehicle.params.battery.soc_lower, settings=s)


def test_cost_to_go_shape_and_boundary(vehicle, urban):
    r = solve_dp(vehicle, urban, settings=settings(soc_points=101, split_points=21))
    n = urban.n_steps
    assert r.cost_to_go_g.shape == (n + 1, 101)
    assert r.policy_index.shape == (n, 101)
    assert np.all(r.soc >= r.boundary_soc - 1e-12)
    below = r.soc_grid[None, :] < r.boundary_soc[:, None] - 1e-9
    assert np.all(np.isinf(r.cost_to_go_g[below]))
    above = r.soc_grid[None, :] >= r.boundary_soc[:, None] + 1e-9
    assert np.all(np.isfinite(r.cost_to_go_g[above]))
    # more charge never costs more fuel
    j = r.cost_to_go_g[0][np.isfinite(r.cost_to_go_g[0])]
    assert np.all(np.diff(j) <= 1e-9)
    assert r.infeasible_steps == 0 and r.forced_steps == 0


def test_grid_refinement_converges(vehicle, urban):
    """The DP's own estimate J_0(soc0) approaches the exact cost of its trajectory as the SOC grid
    is refined; the fuel changes less and less."""
    errors, fuels = [], []
    for points in (51, 201, 801):
        r = solve_dp(vehicle, urban, settings=settings(soc_points=points, split_points=51))
        errors.append(abs(r.cost_to_go_start_g - (np.sum(r.fuel_g) + r.terminal_cost_g)))
        fuels.append(r.fuel_kg + r.terminal_cost_g / 1000)
    assert errors[2] < errors[0]
    assert abs(fuels[2] - fuels[1]) <= abs(fuels[1] - fuels[0]) + 1e-6
