import casadi as ca
import numpy as np
import pytest

from hevmpc.vehicle.components import RPM_TO_RADPS
from hevmpc.vehicle.equations import battery_current_a, battery_power_for_current, soc_next


def test_engine_fuel_rate_reproduces_map_points(vehicle):
    e = vehicle.engine
    p = vehicle.params.engine
    for i, torque in enumerate(p.map_torque_nm):
        for j, rpm in enumerate(p.map_speed_rpm):
            expected = p.fuel_map_ugpj[i][j] * torque * rpm * RPM_TO_RADPS * 1e-6
            assert e.fuel_rate(torque, rpm * RPM_TO_RADPS) == pytest.approx(expected, rel=1e-12)


def test_engine_zero_torque_row_is_extrapolated_and_nonnegative(vehicle):
    e = vehicle.engine
    assert np.all(e.fuel_rate_gps[0] >= 0)
    assert np.all(e.fuel_rate_gps[0] < e.fuel_rate_gps[1])
    # fuel rises with torque at every speed
    assert np.all(np.diff(e.fuel_rate_gps, axis=0) >= 0)  # never falls with torque


def test_motor_power_sign_and_losses(vehicle):
    m = vehicle.motor
    w = 2000 * RPM_TO_RADPS
    for torque in (20.0, 80.0, 150.0):
        p = m.power(torque, w)
        assert p > torque * w  # motoring draws more than the shaft power
        pg = m.power(-torque, w)
        assert -torque * w < pg < 0  # generating returns less than the shaft power
    assert m.max_motor_torque(0.0) == 274.4
    assert m.max_generator_torque(8500 * RPM_TO_RADPS) == 50.5


def test_battery_current_inverts_power():
    voc, r = 238.7, 0.333
    for power in (-30e3, -1e3, 0.0, 5e3, 35e3):
        i = battery_current_a(voc, r, power)
        assert battery_power_for_current(voc, r, i) == pytest.approx(power, abs=1e-6)


def test_soc_equation_float_numpy_casadi_agree():
    args = (0.6, 238.7, 0.333, 12e3, 25326.0, 1.0)
    x = soc_next(*args)
    y = soc_next(*(np.asarray(a) for a in args))
    s = ca.SX.sym("p")
    f = ca.Function("f", [s], [soc_next(0.6, 238.7, 0.333, s, 25326.0, 1.0)])
    assert x == pytest.approx(float(y), abs=1e-15)
    assert x == pytest.approx(float(f(12e3)), abs=1e-15)
    assert x < 0.6  # discharge lowers SOC


def test_demand_signs_and_standstill(vehicle, urban):
    d = vehicle.demand(urban)
    assert np.all(d.demand_torque_nm[~d.moving] == 0)
    assert np.all(d.engine_speed_radps[~d.moving] == 0)
    accelerating = d.accel_mps2 > 0.5
    braking = d.accel_mps2 < -0.5
    assert np.all(d.demand_torque_nm[accelerating] > 0)
    assert np.all(d.demand_torque_nm[braking] < 0)
    idle = vehicle.engine.idle_speed_radps
    assert np.all(d.engine_speed_radps[d.moving] >= idle - 1e-9)
    assert np.all(d.engine_speed_radps[d.moving] >= d.motor_speed_radps[d.moving] - 1e-9)


def test_gear_schedule_by_speed(vehicle):
    speeds = np.array([0.0, 1.0, 5.0, 10.0, 16.0, 25.0])
    gears = vehicle.gear_of_speed(speeds)
    assert gears[0] == 0
    assert list(gears[1:]) == sorted(gears[1:])
    assert gears[-1] == 5
