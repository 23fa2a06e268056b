"""Fresh runs of rule, ECMS, A-ECMS, NMPC and DP equal the stored reference runs, step by step.

u, SOC and the fuel rate of each strategy on a piece of UDDS and on a synthetic urban cycle are
compared with ``references/*.npz`` to the tolerances of ``reference_runs.TOLERANCES`` (rule and
DP 1e-12, the ECMS 1e-9, the NMPC its solvers' tolerance). A change that moves them on purpose
regenerates them with ``tools/regenerate_references.py`` (its docstring says when).
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from tests.regression.reference_runs import (
    COLUMNS,
    CYCLES,
    REFERENCE_DIR,
    STRATEGIES,
    TOLERANCES,
    beyond,
    differences,
    load,
    make,
    path,
    run,
)

from hevmpc.policies import make_policy
from hevmpc.policies.nmpc_settings import default_nmpc_settings
from hevmpc.sim.simulator import simulate

REGENERATE = "if the change is meant to move them: .venv/bin/python tools/regenerate_references.py"
CASES = list(itertools.product(STRATEGIES, CYCLES))


def _changed_settings(stored: object, fresh: object, prefix: str = "") -> list[str]:
    """The keys whose values differ between two ``describe()`` records (for the failure message)."""
    if isinstance(stored, dict) and isinstance(fresh, dict):
        keys = sorted(set(stored) | set(fresh))
        return [c for k in keys for c in _changed_settings(stored.get(k), fresh.get(k), f"{prefix}{k}.")]
    return [] if stored == fresh else [prefix.rstrip(".")]


@pytest.mark.parametrize(("strategy", "cycle_name"), CASES)
def test_a_fresh_run_equals_the_stored_reference(vehicle, strategy, cycle_name) -> None:
    stored, about = load(strategy, cycle_name)
    fresh, fresh_about = run(strategy, cycle_name, vehicle)
    over = beyond(TOLERANCES[strategy], differences(fresh, stored))
    if over:
        first = {
            c: int(np.argmax(~np.isclose(fresh[c], stored[c], rtol=0.0, atol=TOLERANCES[strategy].of(c))))
            for c in COLUMNS
            if c in over and fresh[c].shape == stored[c].shape
        }
        changed = _changed_settings(about.get("policy"), fresh_about["policy"])
        same_vehicle = about.get("vehicle_sha256") == vehicle.content_hash
        pytest.fail(
            f"{strategy} on {cycle_name}: beyond the tolerance ({TOLERANCES[strategy]}): {over}; "
            f"first differing step per column {first}; settings that differ from the stored "
            f"run's: {changed or 'none'}, vehicle {'same' if same_vehicle else 'changed'}. "
            f"{REGENERATE}"
        )


def test_every_stored_reference_is_a_case_and_small() -> None:
    stored = sorted(REFERENCE_DIR.glob("*.npz"))
    assert stored == sorted(path(s, c) for s, c in CASES), REGENERATE
    for file in stored:
        assert file.stat().st_size < 16 * 1024, file.name
        with np.load(file, allow_pickle=False) as data:
            assert set(data.files) == {*COLUMNS, "about"}
            assert json.loads(str(data["about"]))["made_by"] == "tools/regenerate_references.py"


def test_the_nmpc_tolerance_catches_a_change_of_the_solvers_tolerance(vehicle) -> None:
    """The NMPC's tolerance is not so loose that a solver setting could change unnoticed: the SQP
    run to 1e-7 instead of 1e-6 already moves the closed loop beyond it."""
    cycle = CYCLES["udds"]()
    policy = make("nmpc", vehicle, cycle)
    sqp = policy.settings.sqp.model_copy(update={"tol_pr": 1e-7, "tol_du": 1e-7})
    settings = policy.settings.model_copy(update={"sqp": sqp})
    assert settings != default_nmpc_settings()
    trajectory = simulate(cycle, make_policy("nmpc", vehicle, settings=settings), vehicle=vehicle)
    fresh = {c: np.asarray(trajectory[c], dtype=np.float64) for c in COLUMNS}
    stored, _ = load("nmpc", "udds")
    assert {"u", "soc"} <= set(beyond(TOLERANCES["nmpc"], differences(fresh, stored)))
