"""The NMPC in full-hybrid operation (issue 16): the engine-state schedules against brute force,
the screening against the exact enumeration, admissible requests in closed loop, the minimum
on-time, never below the DP at the run's own final SOC, and the value of the horizon."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from tests.unit.test_full_strategies import FULL_TOLERANCE_PCT, assert_minimum_on_time

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.reference import dp_reference
from hevmpc.dp.study import vehicle_lambda
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_full import admissible_starts, effective_schedules
from hevmpc.policies.nmpc_problem import StageData
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.registry import resolve_vehicle
from hevmpc.vehicle.vehicle import Vehicle


@pytest.fixture(scope="module")
def full() -> Vehicle:
    return resolve_vehicle("full")


@pytest.fixture(scope="module")
def full_lambda(full) -> EquivalenceFactor:
    return vehicle_lambda(full)


def with_full(**update) -> NmpcSettings:
    s = default_nmpc_settings()
    return s.model_copy(update={"full": s.full.model_copy(update=update)})


def switches(b: np.ndarray, on_now: bool) -> int:
    seq = np.concatenate([[on_now], b])
    return int(np.count_nonzero(seq[1:] != seq[:-1]))


@pytest.mark.parametrize("seed", range(40))
def test_schedules_are_every_admissible_one_with_at_most_one_switch(seed):
    """Brute force over all 2^N engine-state sequences: the enumerated schedules are exactly the
    distinct effective ones (off at standstill) with at most one switch of the commanded state
    that the plant accepts, with the same start counts."""
    rng = np.random.default_rng(seed)
    n, min_on = 7, 3
    moving = rng.random(n) > 0.15
    driving = moving & (rng.random(n) > 0.3)
    off_ok = driving & (rng.random(n) > 0.3)
    on_now = bool(rng.random() > 0.5)
    hold = int(rng.integers(0, min_on + 1)) if on_now else 0
    got = {b.tobytes(): s for b, s in effective_schedules(on_now, hold, min_on, moving, driving, off_ok)}
    want: dict[bytes, int] = {}
    for bits in itertools.product([False, True], repeat=n):
        b = np.array(bits)
        if switches(b, on_now) > 1:
            continue
        eff = b & moving
        starts = admissible_starts(eff, on_now, hold, min_on, moving, driving, off_ok)
        if starts is not None:
            want[eff.tobytes()] = starts
    assert got == want


def test_the_plant_rules_of_a_schedule():
    moving = np.array([True, True, True, False, True, True])
    driving = moving.copy()
    off_ok = driving.copy()

    def starts(on: list[int], on_now: bool = False, hold: int = 0, ev=off_ok) -> int | None:
        return admissible_starts(np.array(on, dtype=bool), on_now, hold, 2, moving, driving, ev)

    # a stop of the car stops the engine; running again is a start
    assert starts([1, 1, 1, 0, 1, 1]) == 2
    # stopping before the minimum on-time is refused, also after a restart
    assert starts([1, 0, 0, 0, 0, 0]) is None
    assert starts([0, 0, 0, 0, 1, 0]) is None
    # a running engine that must run one more step
    assert starts([0] * 6, on_now=True, hold=1) is None
    assert starts([1, 0, 0, 0, 0, 0], on_now=True, hold=1) == 0
    # the motor alone where it cannot drive
    no_ev = off_ok.copy()
    no_ev[1] = False
    assert starts([0] * 6, ev=no_ev) is None


def test_closed_loop_requests_are_admissible_and_above_the_dp(full, full_lambda, urban):
    policy = NmpcPolicy(full, equivalence_factor=full_lambda)
    t = simulate(urban, policy, soc0=0.6)
    s = t.summary()
    assert s["constraint_violations"] == 0 and s["overrides"] == 0 and s["fallbacks"] == 0
    traction_on = t["engine_on"] & (t["demand_torque_nm"] > 0) & (t["speed_mps"] > 0)
    assert np.allclose(t["u"][traction_on], t["u_request"][traction_on], rtol=0.0, atol=1e-9)
    assert not t["engine_on"][t["speed_mps"] <= 0].any()
    assert_minimum_on_time(t, full)
    # both operations of a real P2 occur: electric driving and load-point shifting
    assert (t["u"][traction_on] > 1.0).any() and not t["engine_on"][t["demand_torque_nm"] > 0].all()
    ref = dp_reference(full, urban, t.soc_initial, t.soc_final)
    assert ref is not None
    assert 100.0 * (t.fuel_kg / ref.fuel_kg - 1.0) >= -FULL_TOLERANCE_PCT


def test_the_screening_keeps_the_exact_enumerations_choice_on_most_steps(full, full_lambda, urban):
    """Along one drive, the screened NMPC (2 NLPs a step) asks for the engine state the exact
    enumeration (every schedule's NLP) asks for at the same observation on nearly every step."""
    exact = NmpcPolicy(full, equivalence_factor=full_lambda, settings=with_full(candidates=0))
    screened = NmpcPolicy(full, equivalence_factor=full_lambda, settings=with_full(candidates=2))
    agree, total = 0, 0

    class Both(Policy):
        preview_steps = exact.preview_steps

        def decide(self, obs: Observation) -> Decision:
            nonlocal agree, total
            a, b = exact.step(obs), screened.step(obs)
            if obs.moving and obs.demand_torque_nm > 0:
                total += 1
                agree += a.engine_on == b.engine_on
            return Decision(a.u, a.fallback, a.engine_on)

    simulate(urban, Both(full), soc0=0.6)
    assert total > 50 and agree / total >= 0.95, (agree, total)


def test_preview_pays_off(full, full_lambda):
    """The value of the horizon in full operation: N = 10 closer to the DP than N = 1 (which
    weighs a start against one step's saving)."""
    udds = resolve_cycle("udds")
    gaps = {}
    for n in (1, 10):
        t = simulate(udds, NmpcPolicy(full, horizon=n, equivalence_factor=full_lambda), soc0=0.6)
        ref = dp_reference(full, udds, t.soc_initial, t.soc_final)
        assert ref is not None
        gaps[n] = 100.0 * (t.fuel_kg / ref.fuel_kg - 1.0)
    assert gaps[10] < gaps[1] - 2.0, gaps


def test_no_state_across_reset(full, full_lambda, urban):
    fresh = simulate(urban, NmpcPolicy(full, equivalence_factor=full_lambda))
    used = NmpcPolicy(full, equivalence_factor=full_lambda)
    simulate(resolve_cycle("udds"), used)
    again = simulate(urban, used)
    for column in ("u_request", "engine_on", "soc"):
        assert np.allclose(fresh[column], again[column], rtol=0.0, atol=1e-9)


class _Recorder(Policy):
    """The rule's decisions; keeps the observations of the traction steps."""

    preview_steps = 10

    def __init__(self, vehicle: Vehicle) -> None:
        super().__init__(vehicle)
        self.traction: list[Observation] = []

    def decide(self, obs: Observation) -> Decision:
        if obs.moving and obs.demand_torque_nm > 0:
            self.traction.append(obs)
        return Decision(1.0, engine_on=True)


def test_the_nlps_lambda_offset_is_lambda_shifted_by_it(full, full_lambda, urban):
    """A solve with lambda_offset_g = c is the solve of the NLP whose lambda is lambda + c: the
    same plan and objective (the offset is one more NLP parameter, also in the compiled SQP)."""
    c = -60.0
    shifted = dataclasses.replace(full_lambda, lambda0=full_lambda.lambda0 + c)
    base, moved = (
        NmpcPolicy(full, equivalence_factor=full_lambda),
        NmpcPolicy(full, equivalence_factor=shifted),
    )
    assert base.solver.solver_name == "sqp-c"  # the compiled path takes the parameter too
    recorder = _Recorder(full)
    simulate(urban, recorder, soc0=0.6)
    checked, moved_plan = 0, 0.0
    for obs in recorder.traction[::6]:
        on = np.ones(base.horizon, dtype=bool)
        n, gap = base.horizon, base.settings.min_split_interval
        a = base.solver.solve(obs.soc, StageData.for_schedule(obs.preview, n, gap, on, c))
        b = moved.solver.solve(obs.soc, StageData.for_schedule(obs.preview, n, gap, on, 0.0))
        zero = base.solver.solve(obs.soc, StageData.for_schedule(obs.preview, n, gap, on, 0.0))
        if not (a.accepted and b.accepted and zero.accepted) or a.rescued_from or b.rescued_from:
            continue  # a rescue is another solver, with its own tolerance
        checked += 1
        # equal to the SQP's tolerance (a cold start: it stops at tol_pr / tol_du)
        assert np.allclose(a.u, b.u, rtol=0.0, atol=1e-4)
        assert a.objective_g == pytest.approx(b.objective_g, rel=1e-6, abs=1e-6)
        moved_plan = max(moved_plan, float(np.max(np.abs(a.u - zero.u))))
        # and the offset does change the problem: c times the planned SOC change
        soc_change = float(zero.primal[-1] - obs.soc)
        assert a.objective_g <= zero.objective_g + c * soc_change + 1e-6
    assert checked >= 5 and moved_plan > 0.05, (checked, moved_plan)


def test_the_integral_feedback_on_lambda_is_bounded_and_reset(full, full_lambda):
    """lambda's offset is the gain times the integrated SOC error, held at its bound (no wind-up:
    it leaves the bound as soon as the error turns), and zeroed by reset."""
    policy = NmpcPolicy(full, equivalence_factor=full_lambda, settings=with_full(lambda_integral_gain=2.0))
    f, ref = policy.settings.full, full_lambda.soc_ref
    for _ in range(1000):  # 0.1 below the reference for 1000 s: 2 x -100 would be -200
        policy._integrate_soc(ref - 0.1)
    assert policy.lambda_offset_g == pytest.approx(-f.lambda_offset_limit_g)
    policy._integrate_soc(ref + 0.01)
    assert policy.lambda_offset_g > -f.lambda_offset_limit_g
    policy.reset()
    assert policy.lambda_offset_g == 0.0
    off = NmpcPolicy(full, equivalence_factor=full_lambda, settings=with_full(lambda_integral_gain=0.0))
    off._integrate_soc(ref - 0.1)
    assert off.lambda_offset_g == 0.0


def test_the_integral_feedback_holds_charge_where_the_routes_lambda_drifts(full, full_lambda):
    """UDDS drains the battery under the route's lambda (its restoring slope alone does not hold
    it, NEC below -1 %); the integral feedback (the default gain) brings it back by over a point."""
    udds = resolve_cycle("udds")
    nec = {}
    default = default_nmpc_settings().full.lambda_integral_gain
    assert default > 0.0
    for gain in (0.0, default):
        policy = NmpcPolicy(
            full, equivalence_factor=full_lambda, settings=with_full(lambda_integral_gain=gain)
        )
        nec[gain] = simulate(udds, policy, soc0=0.6).summary()["nec_pct"]
    assert nec[0.0] < -1.0 and nec[default] > nec[0.0] + 1.0, nec
