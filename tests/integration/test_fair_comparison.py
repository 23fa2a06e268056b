"""The fair comparison: J1711 net energy change, and no strategy below the DP held to its own final SOC."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from tests.conftest import urban_cycle
from tests.unit.test_neural_policy import save_random_policy

from hevmpc.cli import main
from hevmpc.cycles.standard import standard_cycle
from hevmpc.dp.reference import GRID_TOLERANCE_PCT, dp_reference, dp_references
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.sim.trajectory import battery_energy_change_j, is_charge_sustaining

STRATEGIES = ["rule", "ecms", "aecms", "nmpc", "dnn"]


@pytest.fixture(scope="module")
def two_cycles():
    """A standard cycle and a synthetic stop-and-go drive."""
    udds = standard_cycle("udds")
    first = udds.time_s <= 505.0  # UDDS's first hill: 505 s, ends at rest
    return (
        type(udds).from_arrays("udds-505", udds.time_s[first], udds.speed_mps[first]),
        urban_cycle(450, 16.0, "urban-450"),
    )


@pytest.fixture(scope="module")
def dnn_dir(tmp_path_factory):
    return save_random_policy(tmp_path_factory.mktemp("dnn") / "policy")


def test_nec_is_the_battery_energy_over_the_fuel_energy(vehicle, urban):
    t = simulate(urban, make_policy("rule", vehicle), soc0=0.55)
    s = t.summary()
    soc = np.linspace(s["soc_initial"], s["soc_final"], 20001)
    voc = vehicle.battery.voc(soc)
    stored_j = float(np.sum(0.5 * (voc[1:] + voc[:-1]) * np.diff(soc))) * vehicle.params.battery.capacity_as
    fuel_j = s["fuel_kg"] * vehicle.params.engine.lower_heating_value_jpkg
    assert s["nec_pct"] == pytest.approx(100.0 * stored_j / fuel_j, rel=1e-6)
    assert np.sign(s["nec_pct"]) == np.sign(s["soc_final"] - s["soc_initial"])
    assert s["charge_sustaining"] == (abs(s["nec_pct"]) <= 1.0)


def test_j1711_tolerance_is_one_percent():
    assert is_charge_sustaining(1.0) and is_charge_sustaining(-0.999)
    assert not is_charge_sustaining(1.0001) and not is_charge_sustaining(-3.0)


def test_battery_energy_change_is_antisymmetric(vehicle):
    up = battery_energy_change_j(vehicle, 0.5, 0.7)
    assert up > 0 and battery_energy_change_j(vehicle, 0.7, 0.5) == pytest.approx(-up)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_no_strategy_beats_the_dp_at_its_own_final_soc(vehicle, two_cycles, dnn_dir, strategy):
    """On two cycles, every strategy's fuel is at least the equal-final-SOC DP's, to the DP's
    measured grid tolerance (docs/dp.md)."""
    for cycle in two_cycles:
        options = {"policy_dir": dnn_dir} if strategy == "dnn" else {}
        t = simulate(cycle, make_policy(strategy, vehicle, **options), soc0=0.6)
        assert int(t["violation"].sum()) == 0
        ref = dp_reference(vehicle, cycle, t.soc_initial, t.soc_final, use_cache=False)
        assert ref is not None
        assert ref.soc_final >= t.soc_final - 1e-9
        gap = ref.keys(t.fuel_kg)["vs_dp_eq_pct"]
        assert gap >= -GRID_TOLERANCE_PCT, f"{strategy} on {cycle.name}: {gap:+.4f} % below the DP"


def test_references_rise_with_the_final_soc_and_reach_the_upper_bound(vehicle):
    """UDDS can end at soc_upper from 0.6 (the target 0.799999 was once refused as infeasible)."""
    cycle = standard_cycle("udds")
    upper = vehicle.params.battery.soc_upper
    targets = [0.58, 0.6, 0.62, upper - 1e-6, upper]
    refs = dp_references(vehicle, cycle, 0.6, targets, use_cache=False)
    fuel = [r.fuel_kg for r in refs if r is not None]
    assert len(fuel) == len(targets), "a final target at or just below soc_upper must be solvable"
    assert all(a <= b + 1e-12 for a, b in itertools.pairwise(fuel))


def test_reference_cache_returns_the_same_answer(vehicle, two_cycles, tmp_path, monkeypatch):
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path))
    cycle = two_cycles[1]
    first = dp_reference(vehicle, cycle, 0.6, 0.61)
    assert len(list((tmp_path / "dp-reference").glob("*.json"))) == 1
    assert dp_reference(vehicle, cycle, 0.6, 0.61) == first
    assert dp_reference(vehicle, cycle, 0.6, 0.62) != first


def test_simulate_dp_reference_and_dp_soc_final(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path / "cache"))
    csv = tmp_path / "urban.csv"
    csv.write_text(urban_cycle(225, 12.0, "u").to_csv_text())
    with pytest.raises(SystemExit) as done:
        main(
            [
                "simulate",
                "--cycle",
                str(csv),
                "--strategy",
                "ecms",
                "--dp-reference",
                "--out",
                str(tmp_path / "s"),
            ]
        )
    assert done.value.code in (0, None)
    s = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert s["vs_dp_eq_pct"] == pytest.approx(100.0 * (s["fuel_kg"] / s["dp_eq_fuel_kg"] - 1.0))
    assert s["vs_dp_eq_pct"] >= -GRID_TOLERANCE_PCT
    assert {"nec_pct", "charge_sustaining"} <= set(s)
    with pytest.raises(SystemExit) as done:
        main(
            ["dp", "--cycle", str(csv), "--soc0", "0.6", "--soc-final", "0.615", "--out", str(tmp_path / "d")]
        )
    assert done.value.code in (0, None)
    d = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert d["dp_final_soc_method"] == "hard" and d["dp_soc_target"] == 0.615
    assert d["soc_final"] >= 0.615 - 1e-9
    capsys.readouterr()
    with pytest.raises(SystemExit) as done:
        main(
            [
                "dp",
                "--cycle",
                str(csv),
                "--soc-final",
                "0.63",
                "--final-soc",
                "penalty",
                "--out",
                str(tmp_path / "e"),
            ]
        )
    assert done.value.code == 2
    assert capsys.readouterr().err.startswith("error: --soc-final")
    assert not (tmp_path / "e").exists()
