import casadi as ca
import numpy as np
import pytest

# PARAMS.md: one check of the paper's Eq. 2 fit on this engine map
PARAMS_A = [4.7217e-1, -5.2640e-3, -2.0764e-3, 2.9781e-5, 6.4069e-5, 6.3534e-6]


def test_fuel_fit_matches_published_check(vehicle):
    m = vehicle.control_model
    assert np.allclose(m.fuel_coefficients, PARAMS_A, rtol=2e-4)
    q = m.quality["fuel_rate_gps"]
    assert q.r2 == pytest.approx(0.997, abs=5e-4)
    assert q.rmse == pytest.approx(0.094, abs=1e-3)


def test_battery_power_fit_quality(vehicle):
    m = vehicle.control_model
    assert m.quality["battery_power_w"].r2 > 0.999
    assert m.battery_power_coefficients[4] == pytest.approx(1.0, abs=0.01)  # shaft power term


def test_model_tracks_plant_within_fit_error(vehicle):
    m = vehicle.control_model
    soc = np.linspace(0.4, 0.8, 9)
    assert np.max(np.abs(m.voc_v(soc) - vehicle.battery.voc(soc))) < 0.5
    for p in (-10e3, 10e3):
        r = vehicle.battery.resistance(soc, np.full_like(soc, p))
        assert np.max(np.abs(m.resistance_ohm(soc, np.full_like(soc, p)) - r)) < 0.03


def test_fuel_rate_never_negative(vehicle):
    m = vehicle.control_model
    te, we = np.meshgrid(np.linspace(0, 170, 35), np.linspace(50, 650, 31))
    assert np.all(m.fuel_rate_gps(te, we) >= 0)


def test_same_model_on_casadi_symbols(vehicle):
    m = vehicle.control_model
    soc, u = ca.SX.sym("soc"), ca.SX.sym("u")
    td, w = 120.0, 250.0
    expr = m.soc_next(soc, m.battery_power_w((1 - u) * td, w))
    f = ca.Function("f", [soc, u], [expr, m.fuel_rate_gps(u * td, w)])
    for s, uu in ((0.5, 0.2), (0.7, 0.9)):
        sym_soc, sym_fuel = f(s, uu)
        assert float(sym_soc) == pytest.approx(m.soc_next(s, m.battery_power_w((1 - uu) * td, w)), abs=1e-14)
        assert float(sym_fuel) == pytest.approx(m.fuel_rate_gps(uu * td, w), abs=1e-14)
