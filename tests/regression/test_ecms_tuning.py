"""The shipped ECMS factor is the one that makes UDDS charge-sustaining (regenerate: run
`tune_equivalence_factor(Vehicle.default(), standard_cycle("udds"))` and update
default_strategies.toml)."""

import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies.settings import default_settings
from hevmpc.sim.tuning import tune_equivalence_factor


def test_shipped_equivalence_factor_reproduces(vehicle):
    settings = default_settings().ecms
    tuned = tune_equivalence_factor(vehicle, standard_cycle(settings.reference_cycle), tolerance=2e-3)
    assert tuned == pytest.approx(settings.equivalence_factor, abs=5e-3)
