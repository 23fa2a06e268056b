"""For random feasible cycles and every strategy: SOC in bounds, fuel non-negative, identities."""

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hevmpc.cycles.cycle import Cycle
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.equations import soc_next
from hevmpc.vehicle.vehicle import Vehicle

VEHICLE = Vehicle.default()
STRATEGIES = ["rule", "ecms", "nmpc"]


@st.composite
def feasible_cycles(draw):
    n = draw(st.integers(min_value=20, max_value=90))
    accel = draw(st.lists(st.floats(-3.0, 2.0), min_size=n, max_size=n))
    v = np.clip(np.cumsum(accel), 0.0, 33.0)
    v = np.concatenate([[0.0], v, [max(v[-1] - 3.0, 0.0)]])
    cycle = Cycle.from_arrays("random", np.arange(len(v)), v)
    d = VEHICLE.demand(cycle)
    # feasible: the demand is within engine plus motor capability
    assume(np.all(d.demand_torque_nm <= d.engine_max_torque_nm + d.motor_max_torque_nm))
    return cycle


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cycle=feasible_cycles(), soc0=st.floats(0.42, 0.78), which=st.sampled_from(STRATEGIES))
def test_invariants_hold_for_every_strategy(cycle, soc0, which):
    traj = simulate(cycle, make_policy(which, VEHICLE), soc0=soc0)
    c = traj.columns
    b = VEHICLE.params.battery
    assert np.all(c["soc_next"] >= b.soc_lower - 1e-9) and np.all(c["soc_next"] <= b.soc_upper + 1e-9)
    assert np.all(c["fuel_rate_gps"] >= 0)
    assert np.all((c["u"] >= 0) & (c["u"] <= 1))
    predicted = soc_next(
        c["soc"], c["battery_voc_v"], c["battery_r_ohm"], c["battery_power_w"], b.capacity_as, 1.0
    )
    assert np.array_equal(predicted[:-1], c["soc"][1:])
    assert np.array_equal(predicted, c["soc_next"])
    assert traj.fuel_kg == np.sum(c["fuel_rate_gps"]) / 1000.0
    assert int(np.sum(c["violation"])) == 0
