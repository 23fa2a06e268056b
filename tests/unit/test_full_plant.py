"""The plant in full-hybrid operation: engine off, load-point shifting, starts, minimum on-time."""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.registry import resolve_vehicle, vehicle_names
from hevmpc.vehicle.vehicle import Vehicle


@pytest.fixture(scope="module")
def full() -> Vehicle:
    return resolve_vehicle("full")


def cruise(speed_mps: float = 10.0, seconds: int = 3) -> Cycle:
    v = [speed_mps] * (seconds + 1)
    return Cycle.from_arrays("cruise", np.arange(len(v), dtype=float), v)


def test_the_paper_vehicle_keeps_its_hash_and_full_is_built_in(vehicle, full):
    lam = json.loads(resources.files("hevmpc.dp").joinpath("default_lambda.json").read_text())
    assert vehicle.content_hash == lam["source"]["vehicle_sha256"]
    assert vehicle.params.operation.mode == "paper"
    assert full.params.operation.mode == "full"
    assert full.content_hash != vehicle.content_hash
    assert "full" in vehicle_names()


def test_paper_operation_refuses_an_accessory_load(vehicle):
    with pytest.raises(InputError, match="accessory_load_w"):
        vehicle.with_params({"operation.accessory_load_w": 300.0})
    with pytest.raises(InputError, match=r"operation\.mode"):
        vehicle.with_params({"operation.mode": "hybrid"})


def test_engine_off_drives_on_the_motor_alone(full):
    plant = Plant(full)
    drive = plant.prepare(full.demand(cruise()))
    r = plant.step(drive, 0, 0.6, 0.5, engine_on=False)
    assert not r.engine_on and not r.overridden and not r.engine_started
    assert r.fuel_rate_gps == 0.0 and r.engine_torque_nm == 0.0
    assert r.motor_torque_nm == drive.td[0] and r.battery_power_w > 0


def test_load_point_shifting_charges_and_a_start_costs_its_fuel(full):
    plant = Plant(full)
    drive = plant.prepare(full.demand(cruise()))
    td = drive.td[0]
    cold = plant.step(drive, 0, 0.6, 2.0, engine_on=True)
    warm = plant.step(drive, 0, 0.6, 2.0, engine_on=True, engine_on_time_s=3.0)
    assert not cold.overridden and cold.engine_started and not warm.engine_started
    assert cold.engine_torque_nm == pytest.approx(2.0 * td) and cold.motor_torque_nm < 0
    assert cold.battery_power_w < 0 and cold.soc_next > 0.6
    start = full.params.operation.engine_start_fuel_g / full.sample_time_s
    assert cold.fuel_rate_gps - warm.fuel_rate_gps == pytest.approx(start)


def test_a_split_beyond_the_engine_is_clipped_and_flagged(full):
    plant = Plant(full)
    drive = plant.prepare(full.demand(cruise()))
    r = plant.step(drive, 0, 0.6, 100.0, engine_on=True)
    assert r.overridden and r.violation
    assert r.engine_torque_nm <= drive.te_max[0] + 1e-9


def test_the_minimum_on_time_holds_a_started_engine(full):
    plant = Plant(full)
    drive = plant.prepare(full.demand(cruise()))
    held = plant.step(drive, 0, 0.6, 0.0, engine_on=False, engine_on_time_s=2.0)
    assert held.engine_on and held.overridden and held.violation
    free = plant.step(drive, 0, 0.6, 0.0, engine_on=False, engine_on_time_s=5.0)
    assert not free.engine_on and not free.overridden


def test_braking_declutches_and_standstill_stops_the_engine(full):
    v = [10.0, 8.0, 6.0, 4.0, 2.0, 0.0, 0.0]
    plant = Plant(full)
    drive = plant.prepare(full.demand(Cycle.from_arrays("stop", np.arange(7.0), v)))
    off = plant.step(drive, 0, 0.6, 0.0, engine_on=False, engine_on_time_s=10.0)
    idle = plant.step(drive, 0, 0.6, 0.0, engine_on=True, engine_on_time_s=10.0)
    auto = plant.step(drive, 0, 0.6, 0.0, engine_on=None, engine_on_time_s=1.0)
    assert not off.engine_on and off.fuel_rate_gps == 0.0 and off.battery_power_w < 0
    assert idle.engine_on and idle.fuel_rate_gps == pytest.approx(drive.idle_fuel_gps)
    assert idle.battery_power_w == off.battery_power_w and idle.engine_speed_radps == drive.idle_speed_radps
    assert auto.engine_on and not auto.overridden  # None: held on by the minimum on-time, not flagged
    stand = plant.step(drive, 5, 0.6, 1.0, engine_on=True, engine_on_time_s=1.0)
    assert not stand.engine_on and stand.fuel_rate_gps == 0.0 and stand.soc_next == 0.6


def test_the_accessory_load_drains_the_battery_also_at_standstill(full):
    loaded = full.with_params({"operation.accessory_load_w": 400.0})
    plant = Plant(loaded)
    drive = plant.prepare(loaded.demand(Cycle.from_arrays("stand", np.arange(3.0), [0.0, 0.0, 0.0])))
    r = plant.step(drive, 0, 0.6, 0.0)
    assert r.battery_power_w == 400.0 and r.soc_next < 0.6 and not r.engine_on


class _Pulse(Policy):
    """Asks for the engine on every other step: the minimum on-time must win."""

    name = "pulse"

    def decide(self, obs: Observation) -> Decision:
        return Decision(1.0, engine_on=obs.step % 4 == 0)


def test_every_trace_respects_the_minimum_on_time_and_counts_starts(full, urban):
    t = simulate(urban, _Pulse(full))
    on, start = t["engine_on"], t["engine_start"]
    moving = t["speed_mps"] > 0
    assert np.array_equal(start, on & ~np.concatenate([[False], on[:-1]]))
    # every run of the engine lasts the minimum on-time unless the car stops first
    need = int(full.params.operation.min_engine_on_s / full.sample_time_s)
    for k in np.flatnonzero(start):
        run = on[k : k + need]
        stops = ~moving[k : k + need]
        first_stop = int(np.argmax(stops)) if stops.any() else need
        assert run[:first_stop].all()
    s = t.summary()
    assert s["engine_starts"] == int(start.sum()) and s["engine_on_s"] == float(on.sum())
    assert s["overrides"] > 0  # the refused stops are counted
    assert s["fuel_kg"] == pytest.approx(np.sum(t["fuel_rate_gps"]) / 1000.0)
