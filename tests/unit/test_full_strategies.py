"""Rule, ECMS and A-ECMS in full-hybrid operation (issue 15): admissible requests only (the plant
never overrides), the minimum on-time and the start count as the plant keeps them, J1711 on UDDS,
never below the DP at the run's own final SOC, and the paper operation unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from tests.regression.reference_runs import CYCLES, TOLERANCES, beyond, differences, load, run

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.dp.reference import dp_reference
from hevmpc.errors import InputError
from hevmpc.policies import make_policy
from hevmpc.policies.base import Decision, Observation
from hevmpc.policies.ecms import EcmsPolicy
from hevmpc.policies.settings import default_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.registry import resolve_vehicle
from hevmpc.vehicle.vehicle import Vehicle

STRATEGIES = ("rule", "ecms", "aecms")
FULL_TOLERANCE_PCT = 0.5
"""How far a run may lie below the full-operation reference: the full DP's grid error (its own
replay is 0.5 % below its reference on UDDS, docs/dp.md "Full operation")."""


@pytest.fixture(scope="module")
def full() -> Vehicle:
    return resolve_vehicle("full")


@pytest.fixture(scope="module")
def udds():
    return resolve_cycle("udds")


def assert_minimum_on_time(t, vehicle: Vehicle) -> None:
    """Starts are the off -> on steps, and every run lasts the minimum on-time unless the car stops."""
    on, start = t["engine_on"], t["engine_start"]
    moving = t["speed_mps"] > 0
    assert np.array_equal(start, on & ~np.concatenate([[False], on[:-1]]))
    need = round(vehicle.params.operation.min_engine_on_s / vehicle.sample_time_s)
    for k in np.flatnonzero(start):
        stops = ~moving[k : k + need]
        first_stop = int(np.argmax(stops)) if stops.any() else need
        assert on[k : k + first_stop].all(), f"the run started at step {k} ends early"


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_requests_are_admissible_and_keep_the_minimum_on_time(full, urban, udds, strategy):
    for cycle in (urban, udds):
        t = simulate(cycle, make_policy(strategy, full))
        s = t.summary()
        assert s["constraint_violations"] == 0 and s["overrides"] == 0 and s["fallbacks"] == 0
        traction_on = t["engine_on"] & (t["demand_torque_nm"] > 0) & (t["speed_mps"] > 0)
        # the plant applied every engine-on split unchanged: u was within its admissible range
        assert np.allclose(t["u"][traction_on], t["u_request"][traction_on], rtol=0.0, atol=1e-9)
        assert (t["u"][traction_on] >= 0.0).all()
        assert not t["engine_on"][t["speed_mps"] <= 0].any()
        assert_minimum_on_time(t, full)
        assert s["engine_starts"] == int(t["engine_start"].sum()) > 0
    assert (t["u"][traction_on] > 1.0).any() and not t["engine_on"][t["demand_torque_nm"] > 0].all()


def test_the_observation_carries_the_plants_engine_time(full, urban):
    seen: list[float] = []

    class Recorder(EcmsPolicy):
        def decide(self, obs: Observation) -> Decision:
            seen.append(obs.engine_on_time_s)
            return super().decide(obs)

    t = simulate(urban, Recorder(full))
    on = t["engine_on"]
    expected = np.zeros(len(on))
    for k in range(1, len(on)):
        expected[k] = expected[k - 1] + full.sample_time_s if on[k - 1] else 0.0
    assert np.allclose(seen, expected)


@pytest.mark.parametrize("strategy", ["ecms", "aecms"])
def test_ecms_is_charge_sustaining_on_udds(full, udds, strategy):
    s = simulate(udds, make_policy(strategy, full), soc0=0.6).summary()
    assert s["charge_sustaining"], s["nec_pct"]


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_no_strategy_beats_the_dp_at_its_own_final_soc(full, urban, strategy):
    t = simulate(urban, make_policy(strategy, full), soc0=0.6)
    ref = dp_reference(full, urban, t.soc_initial, t.soc_final)
    assert ref is not None
    assert 100.0 * (t.fuel_kg / ref.fuel_kg - 1.0) >= -FULL_TOLERANCE_PCT


def test_a_dearer_start_is_made_less_often(full, udds):
    starts = []
    for factor in (1.0, 4.0):
        grams = factor * full.params.operation.engine_start_fuel_g
        vehicle = full.with_params({"operation.engine_start_fuel_g": grams})
        starts.append(simulate(udds, make_policy("ecms", vehicle)).summary()["engine_starts"])
    assert starts[1] < starts[0]


def test_full_operation_minimises_on_the_maps_only(full):
    polynomial = default_settings().ecms.model_copy(update={"model": "polynomial"})
    with pytest.raises(InputError, match="maps"):
        EcmsPolicy(full, polynomial)


@pytest.mark.parametrize("cycle_name", sorted(CYCLES))
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_the_paper_operation_is_unchanged(vehicle, strategy, cycle_name):
    """The regression references of the paper operation (tests/regression), step by step."""
    stored, _ = load(strategy, cycle_name)
    fresh, _ = run(strategy, cycle_name, vehicle)
    assert not beyond(TOLERANCES[strategy], differences(fresh, stored))


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_no_state_across_reset(full, urban, udds, strategy):
    """The braking idle and the A-ECMS integral are per drive: a policy that drove UDDS first
    decides the urban cycle as a fresh one."""
    fresh = simulate(urban, make_policy(strategy, full))
    used = make_policy(strategy, full)
    simulate(udds, used)
    again = simulate(urban, used)
    for column in ("u_request", "engine_on", "soc"):
        assert np.array_equal(fresh[column], again[column])
