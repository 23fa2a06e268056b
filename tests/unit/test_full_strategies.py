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
from hevmpc.policies.base import PREVIEW_FIELDS, Decision, Observation, Preview
from hevmpc.policies.ecms import EcmsPolicy, FullCandidates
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


def cruising(full: Vehicle, *, demand_torque_nm: float, engine_on_time_s: float) -> Observation:
    """A traction step of UDDS at 40-50 km/h (its shaft speed and limits) asking for
    ``demand_torque_nm``, the engine running for ``engine_on_time_s`` (0: off)."""
    d = full.demand(resolve_cycle("udds"))
    k = int(np.flatnonzero((d.speed_mps > 11.0) & (d.speed_mps < 14.0) & d.moving)[0])
    row = {name: float(getattr(d, name)[k]) for name in PREVIEW_FIELDS}
    row["demand_torque_nm"] = demand_torque_nm
    return Observation(
        step=k,
        soc=0.6,
        speed_mps=row["speed_mps"],
        accel_mps2=row["accel_mps2"],
        demand_torque_nm=demand_torque_nm,
        motor_speed_radps=row["motor_speed_radps"],
        engine_speed_radps=row["engine_speed_radps"],
        engine_max_torque_nm=row["engine_max_torque_nm"],
        motor_max_torque_nm=row["motor_max_torque_nm"],
        moving=True,
        preview=Preview({name: np.full((1, 1), value) for name, value in row.items()}, 0),
        engine_on_time_s=engine_on_time_s,
    )


def stop_saving_g(policy: EcmsPolicy, obs: Observation) -> float:
    """What engine off saves in this step against the best engine-on candidate (the Hamiltonian
    recomputed here from ``FullCandidates``), g; the engine running."""
    c = FullCandidates(policy.vehicle, policy.settings.full.engine_torque_points)
    battery = policy.vehicle.battery
    lhv_jpg = policy.vehicle.params.engine.lower_heating_value_jpkg / 1000.0
    price = policy.equivalence_factor(obs.soc) * battery.capacity_as * float(battery.voc(obs.soc)) / lhv_jpg
    _, fuel_gps, power, ok = c.engine_on(obs)
    dt = policy.vehicle.sample_time_s
    on = np.where(ok, fuel_gps * dt - price * (c.soc_next(obs.soc, power) - obs.soc), np.inf).min()
    off_ok, off_power = c.engine_off(obs)
    assert off_ok
    return float(on + price * (c.soc_next(obs.soc, np.array([off_power]))[0] - obs.soc))


def ecms_with(full: Vehicle, **full_changes: float) -> EcmsPolicy:
    settings = default_settings().ecms
    return EcmsPolicy(
        full, settings.model_copy(update={"full": settings.full.model_copy(update=full_changes)})
    )


def test_a_running_engine_stops_only_once_the_savings_reach_the_restart_share(full):
    """Stop hysteresis: a one-step saving below the restart share keeps the engine on; the savings
    of consecutive steps add up and stop it when they reach the share; an engine that is off is
    not held off by it."""
    minimum = full.params.operation.min_engine_on_s
    obs = cruising(full, demand_torque_nm=5.0, engine_on_time_s=minimum + 2.0)
    saving = stop_saving_g(ecms_with(full), obs)
    assert saving > 0.0
    assert ecms_with(full, stop_restart_share=0.0).decide(obs).engine_on is False
    share = 2.5 * saving / full.params.operation.engine_start_fuel_g
    policy = ecms_with(full, stop_restart_share=share)
    assert [policy.decide(obs).engine_on for _ in range(4)] == [True, True, False, True]
    off = cruising(full, demand_torque_nm=5.0, engine_on_time_s=0.0)
    assert policy.decide(off).engine_on is False


def test_a_step_favouring_the_engine_restarts_the_stop_savings(full):
    minimum = full.params.operation.min_engine_on_s
    light = cruising(full, demand_torque_nm=5.0, engine_on_time_s=minimum + 2.0)
    heavy = cruising(full, demand_torque_nm=40.0, engine_on_time_s=minimum + 3.0)
    policy = ecms_with(full)
    assert stop_saving_g(policy, light) > 0.0 > stop_saving_g(policy, heavy)
    share = 1.5 * stop_saving_g(policy, light) / full.params.operation.engine_start_fuel_g
    policy = ecms_with(full, stop_restart_share=share)
    decisions = [policy.decide(o).engine_on for o in (light, heavy, light, light)]
    assert decisions == [True, True, True, False]
    policy.reset()
    assert policy.decide(light).engine_on is True


@pytest.mark.parametrize("strategy", ["ecms", "aecms"])
def test_the_stop_hysteresis_cuts_the_starts_and_keeps_the_rules(full, strategy):
    """On a route drive (stop-and-go with a noisy demand) the shipped stop hysteresis starts the
    engine less often than none, with zero violations and the minimum on-time kept."""
    cycle = resolve_cycle("route-trained-01")
    settings = default_settings()
    table = getattr(settings, strategy)
    assert table.full.stop_restart_share > 0.0
    none = table.model_copy(update={"full": table.full.model_copy(update={"stop_restart_share": 0.0})})
    runs = [simulate(cycle, make_policy(strategy, full, settings=s), soc0=0.6) for s in (table, none)]
    shipped, without = (t.summary() for t in runs)
    assert shipped["engine_starts"] < without["engine_starts"]
    assert shipped["constraint_violations"] == shipped["overrides"] == 0
    assert_minimum_on_time(runs[0], full)


@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_a_running_engine_idles_through_braking_for_its_share_of_the_break_even(full, share):
    """The engine idles (declutched) through a braking phase for ``braking_idle_share`` of the
    break-even idle (a start's fuel over the idle fuel rate), then stops."""
    minimum = full.params.operation.min_engine_on_s
    policy = ecms_with(full, braking_idle_share=share)
    idle_gps = float(full.engine.fuel_rate(0.0, full.engine.idle_speed_radps))
    break_even_s = full.params.operation.engine_start_fuel_g / idle_gps
    kept = []
    for k in range(30):
        obs = cruising(full, demand_torque_nm=-40.0, engine_on_time_s=minimum + k * full.sample_time_s)
        kept.append(policy.decide(obs).engine_on)
    idle_steps = int(np.floor(share * break_even_s / full.sample_time_s + 1e-9))
    assert kept[: idle_steps + 1] == [True] * idle_steps + [False]
