"""The plant step: torque split, braking, standstill and self-protection."""

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.vehicle.plant import Plant


def prepared(vehicle, speeds):
    cycle = Cycle.from_arrays("p", np.arange(len(speeds)), speeds)
    plant = Plant(vehicle)
    return plant, plant.prepare(vehicle.demand(cycle))


def test_split_follows_paper_eq1(vehicle):
    plant, drive = prepared(vehicle, [5.0, 6.0, 7.0])
    td = drive.td[0]
    assert td > 0
    for u in (0.0, 0.3, 1.0):
        r = plant.step(drive, 0, 0.6, u)
        assert not r.overridden and not r.violation
        assert r.engine_torque_nm == pytest.approx(u * td)
        assert r.motor_torque_nm == pytest.approx((1 - u) * td)
        assert r.fuel_rate_gps > 0  # the engine runs (B = 1) also at u = 0
        assert r.u == pytest.approx(u)


def test_braking_regenerates_within_limits_and_cuts_fuel(vehicle):
    plant, drive = prepared(vehicle, [20.0, 16.0, 12.0])
    r = plant.step(drive, 0, 0.6, 0.7)
    td = drive.td[0]
    assert td < 0
    assert r.fuel_rate_gps == 0.0 and r.engine_torque_nm == 0.0
    assert r.motor_torque_nm >= -drive.tgen[0] - 1e-9
    assert r.motor_torque_nm + r.brake_torque_nm == pytest.approx(td)
    assert r.battery_power_w < 0 and r.soc_next > 0.6
    assert not r.violation


def test_regen_stops_at_soc_upper_bound(vehicle):
    plant, drive = prepared(vehicle, [20.0, 16.0, 12.0])
    soc = vehicle.battery.soc_upper - 1e-6
    r = plant.step(drive, 0, soc, 1.0)
    assert r.soc_next <= vehicle.battery.soc_upper + 1e-12
    assert r.brake_torque_nm < 0  # friction takes what the battery cannot


def test_standstill_is_inert(vehicle):
    plant, drive = prepared(vehicle, [0.0, 0.0, 0.0])
    r = plant.step(drive, 0, 0.55, 0.0)
    assert r.fuel_rate_gps == 0 and r.battery_power_w == 0 and r.soc_next == 0.55
    assert not r.violation


def test_motor_torque_limit_is_overridden_and_counted(vehicle):
    plant, drive = prepared(vehicle, [18.0, 20.0, 21.0])  # hard acceleration at speed
    td = drive.td[0]
    assert td > drive.tm_max[0]
    r = plant.step(drive, 0, 0.6, 0.0)
    assert r.overridden and r.violation
    assert r.motor_torque_nm <= drive.tm_max[0] + 1e-9
    assert r.engine_torque_nm + r.motor_torque_nm == pytest.approx(td)


def test_soc_lower_bound_is_protected(vehicle):
    plant, drive = prepared(vehicle, [8.0, 9.0, 10.0])
    soc = vehicle.battery.soc_lower + 2e-5
    r = plant.step(drive, 0, soc, 0.0)
    assert r.soc_next >= vehicle.battery.soc_lower - 1e-9
    assert r.overridden and r.violation
    ok = plant.step(drive, 0, 0.6, 0.0)
    assert not ok.overridden


def test_nan_request_is_overridden(vehicle):
    plant, drive = prepared(vehicle, [5.0, 6.0, 7.0])
    r = plant.step(drive, 0, 0.6, float("nan"))
    assert r.overridden and r.u == pytest.approx(1.0)


def test_power_bounds_keep_soc_in_bounds(vehicle):
    plant = Plant(vehicle)
    for soc in (0.40001, 0.5, 0.79999):
        lo, hi = plant.power_bounds_w(soc)
        assert lo < 0 < hi or soc > 0.7999
        assert hi <= vehicle.battery.power_limit_w and lo >= -vehicle.battery.power_limit_w
