"""The smooth control-oriented model (hevmpc.vehicle.smooth_model): fit against the maps, the
same values on floats, NumPy and CasADi, and a gradient smooth enough for Newton-type solvers."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from hevmpc.vehicle.components import bilinear
from hevmpc.vehicle.smooth_model import fit_smooth_model, smooth_model


@pytest.fixture(scope="module")
def model(vehicle):
    return smooth_model(vehicle)


def engine_points(vehicle):
    e = vehicle.engine
    te, we = np.meshgrid(e.source_torque_nm, e.speed_radps, indexing="ij")
    inside = te <= e.max_torque_at_speed_nm[None, :] + 1e-9
    return te[inside], we[inside], e.source_fuel_rate_gps[inside]


def motor_points(vehicle):
    m = vehicle.motor
    wm, tm = np.meshgrid(m.speed_radps, m.torque_nm, indexing="ij")
    inside = (tm <= m.max_motor_torque_at_speed_nm[:, None] + 1e-9) & (
        tm >= -m.max_generator_torque_at_speed_nm[:, None] - 1e-9
    )
    return tm[inside], wm[inside], m.battery_power_w[inside]


def test_matches_the_maps_within_its_reported_error(vehicle, model):
    q = model.quality
    te, we, fuel = engine_points(vehicle)
    error = model.fuel_rate_gps(te, we) - fuel
    assert np.max(np.abs(error)) <= q["fuel_rate_gps"].max_abs_error + 1e-12
    assert np.sqrt(np.mean(error**2)) == pytest.approx(q["fuel_rate_gps"].rmse, rel=1e-9)
    e = vehicle.engine
    zero = model.fuel_rate_gps(np.zeros_like(e.speed_radps), e.speed_radps) - e.fuel_rate_gps[0]
    assert np.max(np.abs(zero)) <= q["fuel_rate_gps_at_zero_torque"].max_abs_error + 1e-12
    tm, wm, power = motor_points(vehicle)
    error = model.battery_power_w(tm, wm) - power
    assert np.max(np.abs(error)) <= q["battery_power_w"].max_abs_error + 1e-9
    # and the errors are small: far below the paper's polynomials (0.22 g/s, 0.44 g/s at zero
    # torque, 1.2 kW), at the points and between them against the plant's interpolation
    poly = vehicle.control_model.quality
    assert q["fuel_rate_gps"].max_abs_error < 0.05 < poly["fuel_rate_gps"].max_abs_error
    assert q["fuel_rate_gps_at_zero_torque"].max_abs_error < 0.05
    assert q["fuel_rate_gps_dense"].rmse < 0.01 and q["fuel_rate_gps_dense"].max_abs_error < 0.05
    assert q["battery_power_w"].max_abs_error < 300.0 < poly["battery_power_w"].max_abs_error
    assert q["battery_power_w_dense"].rmse < 20.0
    assert q["fuel_rate_gps_at_zero_torque"].r2 > 0.99 > poly["fuel_rate_gps_at_zero_torque"].r2


def test_dense_error_is_against_the_plants_interpolation(vehicle, model):
    e = vehicle.engine
    rng = np.random.default_rng(3)
    we = rng.uniform(e.speed_radps[0], e.speed_radps[-1], 400)
    te = rng.uniform(0.0, 1.0, 400) * e.max_torque(we)
    plant = bilinear(e.torque_nm, e.speed_radps, e.fuel_rate_gps, te, we)
    assert (
        np.max(np.abs(model.fuel_rate_gps(te, we) - plant))
        <= model.quality["fuel_rate_gps_dense"].max_abs_error * 1.5
    )


def test_same_values_on_floats_numpy_and_casadi(model):
    te = np.array([0.0, 7.3, 15.6, 60.0, 150.0])
    we = np.array([84.0, 120.0, 200.0, 333.3, 600.0])
    tm = np.array([-200.0, -23.6, 0.0, 30.0, 270.0])
    soc = np.array([0.41, 0.5, 0.6, 0.7, 0.79])
    pb = np.array([-30e3, -5e3, 0.0, 4e3, 35e3])
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    mx_x, mx_y = ca.MX.sym("x"), ca.MX.sym("y")
    functions = {
        "fuel": (model.fuel_rate_gps, te, we),
        "power": (model.battery_power_w, tm, we),
        "soc_next": (model.soc_next, soc, pb),
    }
    for name, (f, a, b) in functions.items():
        vectorised = f(a, b)
        assert vectorised.shape == a.shape, name
        sx = ca.Function("sx", [x, y], [f(x, y)])
        mx = ca.Function("mx", [mx_x, mx_y], [f(mx_x, mx_y)])
        for i in range(a.size):
            scalar = f(float(a[i]), float(b[i]))
            assert type(scalar) is float, name
            assert scalar == vectorised[i], name
            assert float(sx(a[i], b[i])) == scalar, name
            assert float(mx(a[i], b[i])) == scalar, name
    # broadcasting a scalar speed over a torque array, as ECMS does
    assert np.array_equal(model.fuel_rate_gps(te, 200.0), [model.fuel_rate_gps(float(t), 200.0) for t in te])
    assert float(model.voc_v(0.6)) == pytest.approx(float(model.polynomial.voc_v(0.6)))


def test_gradient_is_continuous_where_the_solver_works(vehicle, model):
    """C2 in torque over the operating range, in particular at zero engine torque and at the
    motor's torque limits (the map's edges, where a clamp would put a kink)."""
    t, w = ca.SX.sym("t"), ca.SX.sym("w")
    for f, torques, speed in (
        (model.fuel_rate_gps, vehicle.engine.torque_nm, 150.0),
        (model.battery_power_w, vehicle.motor.torque_nm, 150.0),
    ):
        expr = f(t, w)
        grad = ca.Function("g", [t, w], [ca.jacobian(expr, t), ca.hessian(expr, t)[0]])
        h = 1e-7
        for edge in (torques[0], 0.0, torques[-1]):
            left, right = grad(edge - h, speed), grad(edge + h, speed)
            assert float(left[0]) == pytest.approx(float(right[0]), rel=1e-4, abs=1e-9)
            assert abs(float(left[1]) - float(right[1])) < 1e-3 * (1.0 + abs(float(left[1])))
        # and the derivative is finite and bounded across the whole grid
        fine = np.linspace(torques[0], torques[-1], 997)
        d, dd = grad(fine[None, :], speed)
        assert np.all(np.isfinite(np.asarray(d))) and np.all(np.isfinite(np.asarray(dd)))
    # outside the extended grid the inputs are clamped: still finite
    assert np.isfinite(model.fuel_rate_gps(-1e3, 0.0)) and np.isfinite(model.battery_power_w(1e4, 1e4))


def test_spline_battery_option_and_bad_smoothing(vehicle):
    spline = fit_smooth_model(vehicle, battery="spline")
    soc = np.linspace(0.4, 0.8, 41)
    b = vehicle.battery
    assert np.max(np.abs(spline.voc_v(soc) - b.voc(soc))) < 0.1
    for p in (-10e3, 10e3):
        r = b.resistance(soc, np.full_like(soc, p))
        assert np.max(np.abs(spline.resistance_ohm(soc, np.full_like(soc, p)) - r)) < 0.01
    assert (
        spline.quality["resistance_discharge_ohm"].rmse
        < vehicle.control_model.quality["resistance_discharge_ohm"].rmse
    )
    with pytest.raises(ValueError, match="smoothing"):
        fit_smooth_model(vehicle, smoothing=0.5)
    with pytest.raises(ValueError, match="battery model"):
        fit_smooth_model(vehicle, battery="table")  # type: ignore[arg-type]
    assert smooth_model(vehicle) is smooth_model(vehicle)
    assert smooth_model(vehicle, smoothing=0.3) is not smooth_model(vehicle)
    report = spline.report()
    assert report["kind"] == "smooth" and report["battery"] == "spline"
    assert "fuel_rate_gps_at_zero_torque" in report["quality"]
