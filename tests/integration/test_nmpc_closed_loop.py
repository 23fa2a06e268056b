"""The NMPC in the closed loop on a short drive (the first 200-300 s of UDDS), with each
prediction model: bounds, no violations, repeatability, solver agreement, never better than the
DP, faults never stop it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.dp import default_dp_settings, solve_dp
from hevmpc.policies import make_policy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings
from hevmpc.sim.simulator import simulate

MODELS = ("polynomial", "smooth")
DP_RESOLUTION = 1e-4
"""Relative fuel by which the DP on its grids (SOC 0.00025, u 0.01 apart) can miss the optimum
that a continuous split reaches."""


def udds_head(seconds: int) -> Cycle:
    udds = standard_cycle("udds")
    return Cycle.from_arrays(f"udds-{seconds}", udds.time_s[: seconds + 1], udds.speed_mps[: seconds + 1])


def with_model(model: str) -> NmpcSettings:
    return default_nmpc_settings().model_copy(update={"model": model})


@pytest.fixture(scope="module")
def short() -> Cycle:
    return udds_head(300)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("soc0", [0.45, 0.6, 0.75])
def test_closed_loop_in_bounds_without_violations_or_fallbacks(vehicle, short, soc0, model):
    t = simulate(short, NmpcPolicy(vehicle, settings=with_model(model)), soc0=soc0)
    u = t["u_request"]
    assert np.all(np.isfinite(u)) and np.all((u >= 0.0) & (u <= 1.0))
    s = t.summary()
    assert s["constraint_violations"] == 0 and s["fallbacks"] == 0
    b = vehicle.params.battery
    assert b.soc_lower <= s["soc_min"] and s["soc_max"] <= b.soc_upper
    assert s["policy"]["name"] == "nmpc" and s["policy"]["model"] == model


def test_repeated_runs_are_identical_and_reset_forgets(vehicle, short):
    a = simulate(short, NmpcPolicy(vehicle))
    b = simulate(short, NmpcPolicy(vehicle))
    assert np.array_equal(a["u_request"], b["u_request"]) and np.array_equal(a["soc"], b["soc"])
    reused = NmpcPolicy(vehicle)
    simulate(udds_head(120), reused, soc0=0.7)
    again = simulate(short, reused)
    assert np.array_equal(again["u_request"], a["u_request"])


@pytest.mark.parametrize(("model", "u_tol", "fuel_rel"), [("polynomial", 2e-3, 3e-5), ("smooth", 5e-3, 5e-5)])
def test_solvers_agree_at_every_horizon(vehicle, model, u_tol, fuel_rel):
    """Every solver gets the same NLP: the closed loops agree to the solvers' tolerance (u to 2e-3:
    the co-state lambda makes the optimum in u flat where motor and engine cost alike; looser on
    the smooth model, nonconvex in u, where a step's optimum is flatter)."""
    cycle = udds_head(150)
    for horizon in (10, 20, 30):
        runs = {
            solver: simulate(
                cycle,
                NmpcPolicy(vehicle, horizon=horizon, solver=solver, settings=with_model(model)),
                horizon=horizon,
            )
            for solver in ("ipopt", "fatrop", "sqp")
        }
        ref = runs["ipopt"]
        for solver, t in runs.items():
            assert t.summary()["fallbacks"] == 0, solver
            assert np.max(np.abs(t["u"] - ref["u"])) < u_tol, solver
            assert t.fuel_kg == pytest.approx(ref.fuel_kg, rel=fuel_rel), solver


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("soc0", [0.45, 0.6, 0.75])
def test_nmpc_never_beats_dp(vehicle, soc0, model):
    """The DP is the optimum on the same plant. The strict form: held to end at (or above) the
    NMPC's final SOC, it burns no more fuel (to its grids' resolution). The SOC-corrected fuel
    is no bound here: its rate for the SOC difference (LHV x 0.40) is not what the charge is worth
    to the DP, and the NMPC on the smooth model is within 0.1 % of the DP."""
    cycle = udds_head(200)
    nmpc = simulate(cycle, NmpcPolicy(vehicle, settings=with_model(model)), soc0=soc0).summary()
    assert nmpc["fallbacks"] == 0 and nmpc["constraint_violations"] == 0
    fine = default_dp_settings().model_copy(update={"final_soc_method": "hard", "soc_points": 1601})
    dp = solve_dp(vehicle, cycle, soc0=soc0, soc_target=nmpc["soc_final"], settings=fine)
    assert dp.soc_final >= nmpc["soc_final"] - 1e-9
    assert nmpc["fuel_kg"] >= dp.fuel_kg * (1.0 - DP_RESOLUTION)


def test_faults_never_stop_the_loop(vehicle, short):
    """Infeasible bounds on every step: each step falls back to the rule, and the drive ends."""
    s = default_nmpc_settings()
    impossible = s.model_copy(
        update={"soc_bounds": s.soc_bounds.model_copy(update={"mode": "hard", "lower_backoff": 0.3})}
    )
    policy = NmpcPolicy(vehicle, settings=impossible)
    t = simulate(short, policy)
    rule = simulate(short, make_policy("rule", vehicle))
    d = vehicle.demand(short)
    drive = d.moving & (d.demand_torque_nm > 0)
    assert np.all(t["fallback"])
    assert t.summary()["fallbacks"] == t.steps == sum(policy.fallback_reasons.values())
    assert np.array_equal(t["u"][drive], rule["u"][drive])


def test_cli_simulate_nmpc(tmp_path, short):
    csv = tmp_path / "short.csv"
    short.to_csv(csv)
    out = tmp_path / "run"
    args = ["simulate", "--cycle", str(csv), "--strategy", "nmpc", "--horizon", "20", "--out", str(out)]
    r = subprocess.run(
        [sys.executable, "-m", "hevmpc.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["strategy"] == "nmpc" and summary["policy"]["horizon"] == 20
    assert summary["fallbacks"] == 0 and summary["constraint_violations"] == 0
