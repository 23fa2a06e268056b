"""Random vehicle files and drive cycles: bad input is refused in one line, anything else runs.

Vehicle files are the default vehicle with up to three of its numbers changed: scaled (within
reason or far out), negated, jittered entry by entry, made NaN or infinite, a list shortened (a
table that no longer matches its axis) or a number replaced by a string. Cycles are short random
traces, some with one bad row. Whatever the input, either reading it raises ``InputError`` with a
one-line message naming the file, or the rule strategy runs to the end with finite, non-negative
fuel and the SOC within the vehicle's bounds.

A valid but extreme vehicle (a tiny engine, a huge mass) may need the plant's overrides, so
constraint violations are allowed; the SOC may then leave its bounds, but only on a step counted
as a violation (for example: creeping uphill below the motor map's first speed, where even
generating draws power, with the SOC at its lower bound). A run without violations keeps it in.
"""

import json
import math
import tomllib
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.policies import make_policy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.params import load_vehicle
from hevmpc.vehicle.plant import SOC_TOLERANCE
from hevmpc.vehicle.vehicle import Vehicle

DEFAULT = Path(__file__).parents[2] / "src/hevmpc/vehicle/default_vehicle.toml"
DEFAULT_DATA = tomllib.loads(DEFAULT.read_text())
CHANGES = ["scale", "scale", "jitter", "negate", "nan", "inf", "shorten", "string"]
CYCLE_FAULTS = ["none", "none", "none", "gap", "grade", "negative", "nan", "jump"]


def _leaves(data, where=()):
    for key, value in data.items():
        if isinstance(value, dict):
            yield from _leaves(value, (*where, key))
        elif not isinstance(value, str):
            yield (*where, key)


LEAVES = list(_leaves(DEFAULT_DATA))


def _toml(data, prefix=""):
    """TOML text of ``data``: tables of numbers, strings and (nested) lists of numbers."""

    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, bool) or not isinstance(v, float) or math.isfinite(v):
            return json.dumps(v)
        return str(v).lower()  # nan, inf, -inf

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{prefix}{k}]", _toml(v, f"{prefix}{k}.")]
    return "\n".join(lines) + "\n"


def _map(v, f):
    """``f`` applied to every number of a scalar or a (nested) list; integers stay integers."""
    if isinstance(v, list):
        return [_map(x, f) for x in v]
    if isinstance(v, str):  # an earlier change made it a string
        return v
    out = f(v)
    return round(out) if isinstance(v, int) and math.isfinite(out) else out


def _first_to(v, x):
    if not isinstance(v, list):
        return x
    return [_first_to(v[0], x), *v[1:]] if v else v


def _shorten(v):
    if not isinstance(v, list) or not v:
        return [v]
    if isinstance(v[0], list):
        return [v[0][:-1], *v[1:]]
    return v[:-1]


@st.composite
def vehicle_files(draw):
    data = json.loads(json.dumps(DEFAULT_DATA))  # a deep copy
    for _ in range(draw(st.integers(0, 3))):
        path = draw(st.sampled_from(LEAVES))
        table = data
        for key in path[:-1]:
            table = table[key]
        leaf, value = path[-1], table[path[-1]]
        change = draw(st.sampled_from(CHANGES))
        if change == "scale":
            factor = 10.0 ** draw(st.floats(-3.0, 3.0))
            table[leaf] = _map(value, lambda x, f=factor: x * f)
        elif change == "jitter":
            rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
            table[leaf] = _map(value, lambda x, r=rng: x * float(r.uniform(0.8, 1.25)))
        elif change == "negate":
            table[leaf] = _map(value, lambda x: -x)
        elif change in ("nan", "inf"):
            table[leaf] = _first_to(value, float(change))
        elif change == "shorten":
            table[leaf] = _shorten(value)
        else:
            table[leaf] = "x"
    return _toml(data)


@st.composite
def cycle_files(draw):
    n = draw(st.integers(5, 40))
    accel = np.array(draw(st.lists(st.floats(-3.0, 2.0), min_size=n, max_size=n)))
    speed = np.concatenate([[0.0], np.clip(np.cumsum(accel), 0.0, 30.0)])
    time = np.arange(n + 1, dtype=float)
    grade = np.full(n + 1, draw(st.floats(-8.0, 8.0)))
    fault = draw(st.sampled_from(CYCLE_FAULTS))
    k = draw(st.integers(1, n))
    if fault == "gap":
        time[k:] += draw(st.floats(100.0, 1e7))
    elif fault == "grade":
        grade[k] = draw(st.floats(-1e4, 1e4))
    elif fault == "negative":
        speed[k] = -1.0
    elif fault == "nan":
        speed[k] = math.nan
    elif fault == "jump":
        speed[k] += 10.0
    rows = (f"{t:.17g},{v:.17g},{g:.17g}" for t, v, g in zip(time, speed, grade, strict=True))
    return "time_s,speed_mps,grade_pct\n" + "\n".join(rows) + "\n"


def _one_line_naming(exc, *paths):
    message = str(exc)
    assert "\n" not in message, message
    assert message.startswith(tuple(f"{p}: " for p in paths)), message


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(vehicle_text=vehicle_files(), cycle_text=cycle_files())
def test_random_input_is_refused_in_one_line_or_runs(tmp_path, vehicle_text, cycle_text):
    vehicle_path, cycle_path = tmp_path / "v.toml", tmp_path / "c.csv"
    vehicle_path.write_text(vehicle_text)
    cycle_path.write_text(cycle_text)
    try:
        vehicle = Vehicle(load_vehicle(vehicle_path))
        cycle = Cycle.from_csv(cycle_path, sample_time_s=vehicle.sample_time_s)
    except InputError as exc:
        _one_line_naming(exc, vehicle_path, cycle_path)
        return
    try:
        policy = make_policy("rule", vehicle)
    except InputError as exc:  # a valid vehicle whose SOC window the rule's thresholds do not fit
        assert "\n" not in str(exc) and "soc" in str(exc).lower()
        return
    trajectory = simulate(cycle, policy)
    columns = trajectory.columns
    battery = vehicle.params.battery
    assert math.isfinite(trajectory.fuel_kg) and trajectory.fuel_kg >= 0
    assert np.all(np.isfinite(columns["fuel_rate_gps"]))
    soc, soc_next = columns["soc"], columns["soc_next"]
    assert np.all(np.isfinite(soc_next))
    outside = (soc_next < battery.soc_lower - SOC_TOLERANCE) | (soc_next > battery.soc_upper + SOC_TOLERANCE)
    assert np.all(columns["violation"][outside & (soc_next != soc)]), "SOC left its bounds unreported"
    if not np.any(columns["violation"]):
        assert not np.any(outside)
