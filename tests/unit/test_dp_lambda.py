"""The equivalence factor from the DP cost-to-go: profile, fits, lambda.json (paper Eqs. 5-7)."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.dp.lambda_fit import LambdaProfile, fit_lambda
from hevmpc.dp.solver import solve_dp
from hevmpc.dp.study import equivalence_from_result
from hevmpc.policies.equivalence import EquivalenceFactor

SOC_RANGE = np.linspace(0.4, 0.8, 81)


def first_seconds(name: str, seconds: int) -> Cycle:
    c = standard_cycle(name)
    return Cycle.from_arrays(f"{name}-{seconds}s", c.time_s[: seconds + 1], c.speed_mps[: seconds + 1])


@pytest.fixture(scope="module")
def udds_fits(vehicle):
    cycle = first_seconds("udds", 300)
    result = solve_dp(vehicle, cycle)
    return result, *equivalence_from_result(result, cycle)


def test_profile_is_negative_and_rises_with_soc(udds_fits):
    _, profile, _ = udds_fits
    ok = np.isfinite(profile.lambda_avg)
    assert ok.mean() > 0.9
    assert np.all(profile.lambda_avg[ok] < 0)
    # charge is worth more when the battery is low
    low, high = np.interp([0.45, 0.75], profile.soc[ok], profile.lambda_avg[ok])
    assert low < high


@pytest.mark.parametrize("form", ["quadratic", "quadratic_linear"])
def test_fits_negative_and_finite_on_the_soc_range(udds_fits, form):
    _, _, fits = udds_fits
    f = fits[form].factor
    values = f(SOC_RANGE)
    assert np.all(np.isfinite(values)) and np.all(values < 0)
    assert f.soc_ref == pytest.approx(0.6)
    assert set(f.source["fits"]) == {"quadratic", "quadratic_linear"}


def test_richer_form_fits_better(udds_fits):
    _, _, fits = udds_fits
    assert fits["quadratic_linear"].factor.residual_rms < fits["quadratic"].factor.residual_rms
    assert fits["quadratic"].factor.kb == 0.0


def test_lambda_json_round_trip(udds_fits, tmp_path):
    _, _, fits = udds_fits
    for fit in fits.values():
        path = tmp_path / f"{fit.factor.form}.json"
        fit.factor.to_json(path)
        assert EquivalenceFactor.from_json(path) == fit.factor


def test_fit_recovers_known_coefficients():
    soc = np.linspace(0.4, 0.8, 41)
    truth = EquivalenceFactor("quadratic_linear", lambda0=-300.0, ka=-800.0, soc_ref=0.6, kb=900.0)
    profile = LambdaProfile(soc, truth(soc), np.ones_like(soc))
    fit = fit_lambda(profile, "quadratic_linear", 0.6, (0.4, 0.8))
    assert (fit.factor.lambda0, fit.factor.kb, fit.factor.ka) == pytest.approx((-300.0, 900.0, -800.0))
    assert fit.factor.residual_rms < 1e-9
    with pytest.raises(ValueError, match="cannot fit"):
        fit_lambda(profile, "quadratic", 0.6, (0.9, 1.0))


def test_shipped_default_lambda_is_valid():
    """The NMPC's default: loads, negative and finite over the SOC bounds."""
    resource = resources.files("hevmpc.dp").joinpath("default_lambda.json")
    with resources.as_file(resource) as path:
        factor = EquivalenceFactor.from_json(path)
    values = factor(SOC_RANGE)
    assert np.all(np.isfinite(values)) and np.all(values < 0)
    assert factor.source["method"] == "costate" and factor.kb > 0  # restoring: charge dearer below SOC_ref
    assert len(factor.source["costate_median_by_drive"]) >= 6


def test_costate_is_the_marginal_fuel_of_final_charge(vehicle):
    """Along the optimum, dJ/dSOC is (minus) what one more unit of final SOC costs in fuel: the
    co-state lambda against a finite difference of the DP at two final targets."""
    from tests.conftest import urban_cycle

    from hevmpc.dp.lambda_fit import costate_along
    from hevmpc.dp.reference import reference_settings
    from hevmpc.dp.solver import DpProblem

    problem = DpProblem(vehicle, urban_cycle(450, 16.0), reference_settings())
    costate = float(np.nanmedian(costate_along(problem.solve(0.6))))
    delta = 0.005
    fuel_up = problem.solve(0.6, soc_target=0.6 + delta).fuel_kg * 1000.0
    fuel_down = problem.solve(0.6, soc_target=0.6 - delta).fuel_kg * 1000.0
    marginal = (fuel_up - fuel_down) / (2 * delta)
    assert costate < 0
    assert -costate == pytest.approx(marginal, rel=0.05)
