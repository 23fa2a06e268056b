"""Adaptive ECMS: bounds, state, charge sustenance, anti-windup, causality, and no better than DP."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from hevmpc.cycles.registry import resolve_cycle
from hevmpc.cycles.route import list_builtin_drives
from hevmpc.cycles.standard import standard_cycle
from hevmpc.dp.settings import default_dp_settings, with_overrides
from hevmpc.dp.solver import solve_dp
from hevmpc.policies import make_policy
from hevmpc.policies.aecms import AecmsPolicy
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.settings import AecmsSettings, default_settings
from hevmpc.sim.simulator import simulate
from hevmpc.sim.trajectory import Trajectory
from hevmpc.vehicle.vehicle import Vehicle

J1711_LIMIT_PCT = 1.0
DP_TOLERANCE = 1e-3
"""A causal strategy may not beat the DP held to its own final SOC by more than 0.1 % (grids)."""


def nec_pct(vehicle: Vehicle, t: Trajectory) -> float:
    """SAE J1711 net energy change, 100 x C int(Voc dSOC) / (fuel x LHV), computed here on purpose
    rather than read from the summary."""
    grid = np.linspace(t.soc_initial, t.soc_final, 129)
    energy_j = vehicle.battery.capacity_as * float(np.trapezoid(vehicle.battery.voc(grid), grid))
    return 100.0 * energy_j / (t.fuel_kg * vehicle.params.engine.lower_heating_value_jpkg)


@pytest.fixture(scope="module")
def udds():
    return standard_cycle("udds")


@pytest.fixture(scope="module")
def udds_run(vehicle, udds):
    return simulate(udds, make_policy("aecms", vehicle), soc0=0.6)


def observation(soc: float, preview: Preview, *, demand_torque_nm: float = 60.0) -> Observation:
    return Observation(
        step=0,
        soc=soc,
        speed_mps=12.0,
        accel_mps2=0.3,
        demand_torque_nm=demand_torque_nm,
        motor_speed_radps=250.0,
        engine_speed_radps=250.0,
        engine_max_torque_nm=110.0,
        motor_max_torque_nm=100.0,
        moving=True,
        preview=preview,
    )


def preview(n: int, demand_torque_nm: float, *, future_scale: float = 1.0) -> Preview:
    """A preview whose step 0 is fixed and whose steps 1.. are scaled by ``future_scale``."""
    scale = np.r_[1.0, np.full(n - 1, future_scale)][None, :]
    windows = {
        name: np.full((1, n), value) * scale
        for name, value in {
            "accel_mps2": 0.3,
            "speed_mps": 12.0,
            "demand_torque_nm": demand_torque_nm,
            "motor_speed_radps": 250.0,
            "engine_speed_radps": 250.0,
            "motor_max_generator_torque_nm": -100.0,
            "engine_max_torque_nm": 110.0,
            "motor_max_torque_nm": 100.0,
            "moving": 1.0,
        }.items()
    }
    return Preview(windows, 0)


def test_is_registered_and_describes_its_settings(vehicle):
    policy = make_policy("aecms", vehicle)
    assert isinstance(policy, AecmsPolicy) and policy.name == "aecms"
    shipped = default_settings().aecms
    assert policy.describe() == {"name": "aecms", **shipped.model_dump()}
    assert shipped.equivalence_factor_min < shipped.equivalence_factor < shipped.equivalence_factor_max


def test_tuned_on_trained_drives_only():
    names = {str(d["name"]) for d in list_builtin_drives()}
    tuning = default_settings().aecms.tuning_drives
    assert tuning and set(tuning) <= names
    assert all(name.startswith("route-trained-") for name in tuning)


def test_settings_reject_unknown_keys_and_inverted_bounds():
    data = default_settings().aecms.model_dump()
    with pytest.raises(ValidationError, match="typo"):
        AecmsSettings.model_validate({**data, "typo": 1.0})
    with pytest.raises(ValidationError, match="equivalence_factor_min"):
        AecmsSettings.model_validate({**data, "equivalence_factor_min": 5.0, "equivalence_factor_max": 4.0})


def test_splits_in_bounds_without_violations_on_udds(udds_run):
    u = udds_run["u_request"]
    assert np.all(np.isfinite(u)) and np.all((u >= 0.0) & (u <= 1.0))
    summary = udds_run.summary()
    assert summary["constraint_violations"] == 0
    assert summary["fallbacks"] == 0


def test_integrator_is_reset_between_drives(vehicle, udds):
    policy = make_policy("aecms", vehicle)
    first = simulate(udds, policy, soc0=0.7)
    assert policy.integral_soc_s != 0.0  # (it held state within the drive)
    second = simulate(udds, policy, soc0=0.7)
    assert np.array_equal(first["u_request"], second["u_request"])
    policy.reset()
    assert policy.integral_soc_s == 0.0


@pytest.mark.parametrize("cycle_name", ["udds", "route-untrained-01"])
def test_charge_sustaining_by_j1711(vehicle, cycle_name):
    t = simulate(resolve_cycle(cycle_name), make_policy("aecms", vehicle), soc0=0.6)
    assert abs(nec_pct(vehicle, t)) <= J1711_LIMIT_PCT


def test_anti_windup_clamps_the_factor_and_holds_the_integral(vehicle):
    shipped = default_settings().aecms
    settings = shipped.model_copy(update={"soc_feedback_gain": 0.0, "soc_integral_gain_per_s": 0.05})
    policy = AecmsPolicy(vehicle, settings)
    lo, hi = settings.equivalence_factor_min, settings.equivalence_factor_max
    low_soc = observation(0.45, preview(10, 60.0))
    for _ in range(2000):  # a long time far below SOC_ref: s would grow without bound
        policy.decide(low_soc)
        assert lo <= policy.equivalence_factor(low_soc.soc) <= hi
    assert policy.equivalence_factor(low_soc.soc) == hi
    # the integral stopped at the step that reached the clamp, not 2000 s of error later
    reach_s = (hi - settings.equivalence_factor) / settings.soc_integral_gain_per_s
    assert policy.integral_soc_s <= reach_s + (0.6 - 0.45) * vehicle.sample_time_s
    # so once SOC is above SOC_ref the factor leaves the clamp at once
    high_soc = observation(0.75, preview(10, 60.0))
    policy.decide(high_soc)
    assert policy.equivalence_factor(high_soc.soc) < hi


def test_decision_ignores_the_preview_beyond_this_step(vehicle):
    a, b = make_policy("aecms", vehicle), make_policy("aecms", vehicle)
    assert isinstance(a, AecmsPolicy) and isinstance(b, AecmsPolicy)
    calm, busy = preview(10, 60.0), preview(10, 60.0, future_scale=3.0)  # same step 0, other future
    for soc in (0.5, 0.6, 0.7):
        assert a.decide(observation(soc, calm)) == b.decide(observation(soc, busy))
        assert a.integral_soc_s == b.integral_soc_s


def test_no_better_than_the_dp_at_its_own_final_soc(vehicle, udds, udds_run):
    settings = with_overrides(default_dp_settings(), final_soc_method="hard")
    dp = solve_dp(vehicle, udds, soc0=0.6, soc_target=udds_run.soc_final, settings=settings)
    assert udds_run.fuel_kg >= dp.fuel_kg * (1.0 - DP_TOLERANCE)
