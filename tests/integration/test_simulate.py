"""The simulator and its files: the physics identities hold row by row."""

import csv
import json
import math

import numpy as np
import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.sim.trajectory import Trajectory
from hevmpc.vehicle.equations import soc_next


def read_trace(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


@pytest.mark.parametrize("strategy", ["rule", "ecms"])
def test_trace_obeys_eq3_and_fuel_sum_from_files(tmp_path, vehicle, urban, strategy):
    traj = simulate(urban, make_policy(strategy, vehicle))
    traj.save(tmp_path)
    t = read_trace(tmp_path / "trace.csv")
    summary = json.loads((tmp_path / "summary.json").read_text())
    cap, dt = summary["vehicle"]["battery_capacity_as"], summary["vehicle"]["sample_time_s"]
    predicted = soc_next(t["soc"], t["battery_voc_v"], t["battery_r_ohm"], t["battery_power_w"], cap, dt)
    assert np.array_equal(predicted[:-1], t["soc"][1:])  # exactly, the file round-trips doubles
    assert predicted[-1] == summary["soc_final"]
    assert summary["fuel_kg"] == pytest.approx(np.sum(t["fuel_rate_gps"]) * dt / 1000.0, rel=1e-12)
    assert np.all((t["u"] >= 0) & (t["u"] <= 1))
    assert summary["constraint_violations"] == 0
    drive = t["demand_torque_nm"] > 0
    assert np.allclose(t["engine_torque_nm"][drive], t["u"][drive] * t["demand_torque_nm"][drive])
    assert np.allclose(
        t["engine_torque_nm"] + t["motor_torque_nm"] + t["brake_torque_nm"], t["demand_torque_nm"]
    )


def test_summary_has_the_spec_keys_and_prices_the_run_with_the_vehicles_prices(vehicle, urban):
    s = simulate(urban, make_policy("rule", vehicle)).summary()
    for key in [
        "strategy",
        "cycle",
        "steps",
        "duration_s",
        "distance_km",
        "fuel_kg",
        "fuel_l_per_100km",
        "soc_initial",
        "soc_final",
        "soc_min",
        "soc_max",
        "fuel_kg_soc_corrected",
        "cost_usd",
        "compute_us",
        "fallbacks",
        "constraint_violations",
        "vehicle",
    ]:
        assert key in s
    assert set(s["compute_us"]) == {"min", "mean", "median", "p99", "max"}
    for key in ("battery_capacity_as", "soc_lower", "soc_upper", "sample_time_s"):
        assert key in s["vehicle"]
    # prices change the cost, never the run: a dearer fuel costs fuel_kg more per US$/kg; dearer
    # electricity costs more for a pack that ends below full, at most refilling all of it
    e = vehicle.params.economics
    dearer_fuel = vehicle.with_params({"economics.fuel_price_usd_per_kg": e.fuel_price_usd_per_kg + 1.0})
    f = simulate(urban, make_policy("rule", dearer_fuel)).summary()
    assert (f["fuel_kg"], f["soc_final"]) == (s["fuel_kg"], s["soc_final"])
    assert f["cost_usd"] - s["cost_usd"] == pytest.approx(s["fuel_kg"], rel=1e-9)
    price = e.electricity_price_usd_per_kwh + 1.0
    dearer_power = vehicle.with_params({"economics.electricity_price_usd_per_kwh": price})
    g = simulate(urban, make_policy("rule", dearer_power)).summary()
    assert (g["fuel_kg"], g["soc_final"]) == (s["fuel_kg"], s["soc_final"]) and s["soc_final"] < 1.0
    assert 0.0 < g["cost_usd"] - s["cost_usd"] < vehicle.params.battery.energy_kwh


def test_soc_correction_sign(vehicle, urban):
    s = simulate(urban, make_policy("rule", vehicle), soc0=0.6).summary()
    delta = s["fuel_kg_soc_corrected"] - s["fuel_kg"]
    assert math.copysign(1, delta) == math.copysign(1, s["soc_initial"] - s["soc_final"])


def test_save_load_roundtrip(tmp_path, vehicle, urban):
    traj = simulate(urban, make_policy("ecms", vehicle))
    traj.save(tmp_path)
    back = Trajectory.load(tmp_path)
    for name, col in traj.columns.items():
        assert np.array_equal(col, back.columns[name]), name
    assert back.summary()["fuel_kg"] == traj.summary()["fuel_kg"]
    assert len(traj.to_dataframe()) == traj.steps
    assert traj.steps == len(urban.time_s) - 1  # N samples, N - 1 steps (rows)
    cells = [c for row in csv.reader((tmp_path / "trace.csv").read_text().splitlines()) for c in row[1:]]
    assert "238.7" in cells and not any(c.endswith(".0") or len(c) > 24 for c in cells[24:])  # shortest repr


@pytest.mark.parametrize("name", ["udds", "wltc3"])
def test_standard_cycles_plausible_consumption(vehicle, name):
    for strategy in ("rule", "ecms"):
        s = simulate(standard_cycle(name), make_policy(strategy, vehicle)).summary()
        assert 3.0 < s["fuel_l_per_100km"] < 6.0
        assert s["constraint_violations"] == 0
        assert abs(s["soc_final"] - s["soc_initial"]) < 0.07  # charge-sustaining


def test_ecms_beats_rule_on_udds(vehicle):
    cycle = standard_cycle("udds")
    rule = simulate(cycle, make_policy("rule", vehicle)).summary()
    ecms = simulate(cycle, make_policy("ecms", vehicle)).summary()
    assert ecms["fuel_kg_soc_corrected"] < rule["fuel_kg_soc_corrected"]


def test_the_simulator_builds_the_preview_the_policy_declares(vehicle, urban):
    from hevmpc.errors import InputError
    from hevmpc.policies.nmpc import NmpcPolicy

    assert make_policy("rule", vehicle).preview_steps == 1
    nmpc = NmpcPolicy(vehicle, horizon=4)
    assert nmpc.preview_steps == 4
    t = simulate(urban, nmpc)  # no horizon given: the policy's
    assert t.summary()["fallbacks"] == 0
    with pytest.raises(InputError, match="horizon 3: strategy nmpc reads a preview of 4 steps"):
        simulate(urban, nmpc, horizon=3)
