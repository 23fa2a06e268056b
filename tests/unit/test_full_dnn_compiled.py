"""FullNeuralPolicy's compiled back end (issue 16): the PIL's port of the policy built in-process
decides as the NumPy path does (u to 1e-9, the engine state and the fallback flag exactly) step
after step, with the same counts (fallbacks by cause, mode overrides, projections), on drives and
on the edge cases (SOC at its bounds, engine-on times around the minimum on-time, guard
takeovers); and the choice of back end, its fallback and pickling."""

from __future__ import annotations

import itertools
import pickle
import shutil

import pytest
from tests.integration.test_pil_full import full_observations, with_distance_guard
from tests.unit.test_export_parity import full_policy_folder
from tests.unit.test_full_dnn import random_full_policy

from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.policies import nmpc_compiled
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.neural import BACKEND_ENV
from hevmpc.policies.neural_full import FullNeuralPolicy
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.plant import TIME_TOLERANCE_S, Plant
from hevmpc.vehicle.registry import resolve_vehicle
from hevmpc.vehicle.vehicle import Vehicle

TOLERANCE = 1e-9


@pytest.fixture(scope="module")
def full() -> Vehicle:
    return resolve_vehicle("full")


@pytest.fixture(scope="module")
def folders(tmp_path_factory, full):
    """Random (wide ranges: engine mostly on, mostly off) and trained-like policies (narrow
    demand range: box takeovers; with a distance guard: distance takeovers)."""
    root = tmp_path_factory.mktemp("full-c")
    made = {}
    for name, seed, bias in (("random", 1, 0.0), ("random-on", 2, 0.6), ("random-off", 3, -0.6)):
        (root / name).mkdir()
        made[name] = random_full_policy(root / name, full, seed, bias)
    made["trained-like"] = full_policy_folder(root / "trained-like", full, seed=3, torque_nm=(-150.0, 90.0))
    made["distance"] = with_distance_guard(
        shutil.copytree(made["trained-like"], root / "distance"), threshold=6.0
    )
    return made


def pair(full: Vehicle, folder) -> tuple[FullNeuralPolicy, FullNeuralPolicy]:
    """(NumPy, C) policies of one folder; skips where the C cannot be built."""
    numpy_policy = FullNeuralPolicy(full, folder, backend="numpy")
    c_policy = FullNeuralPolicy(full, folder, backend="auto")
    if c_policy.backend != "c":
        pytest.skip(f"no compiled back end: {c_policy.compiled}")
    return numpy_policy, c_policy


class Lockstep(Policy):
    """Drives with the reference's decisions; the other policy decides every step too and must agree."""

    name = "dnn"

    def __init__(self, reference: FullNeuralPolicy, other: FullNeuralPolicy) -> None:
        super().__init__(reference.vehicle)
        self.reference, self.other = reference, other
        self.worst = 0.0
        self.steps = 0

    @property
    def preview_steps(self) -> int:
        return self.reference.preview_steps

    def reset(self) -> None:
        self.reference.reset()
        self.other.reset()

    def decide(self, obs: Observation) -> Decision:
        expected = self.reference.decide(obs)
        self.worst = max(self.worst, check(expected, self.other.decide(obs), obs))
        self.steps += 1
        return expected


def check(expected: Decision, got: Decision, obs: Observation) -> float:
    """The C decision equals the NumPy one: u to TOLERANCE, engine state and fallback exactly."""
    where = (obs.step, obs.soc, obs.engine_on_time_s)
    assert got.engine_on == expected.engine_on, where
    assert got.fallback == expected.fallback, where
    gap = abs(got.u - expected.u)
    assert gap <= TOLERANCE, (where, got.u, expected.u)
    return gap


def counts(policy: FullNeuralPolicy) -> dict[str, int]:
    """The policy's counts as ``describe()`` reports them."""
    d = policy.describe()
    keys = (
        "out_of_range_fallbacks",
        "fallbacks_box",
        "fallbacks_distance",
        "mode_overrides",
        "safety_projections",
    )
    return {k: int(d[k]) for k in keys}  # type: ignore[call-overload]


@pytest.mark.parametrize(
    ("kind", "events"),
    [
        ("random", ()),
        ("random-on", ("safety_projections",)),
        ("random-off", ("mode_overrides", "safety_projections")),
        ("trained-like", ("fallbacks_box",)),
        ("distance", ("fallbacks_distance",)),
    ],
)
def test_a_drive_decides_as_numpy(full, folders, kind, events) -> None:
    """UDDS from SOC 0.6 (0.45 for the guarded: more charging), both back ends on every step's
    observation: the same decisions and the same counts, with the events the policy exists for."""
    numpy_policy, c_policy = pair(full, folders[kind])
    lockstep = Lockstep(numpy_policy, c_policy)
    trace = simulate(standard_cycle("udds"), lockstep, soc0=0.45 if kind == "distance" else 0.6)
    assert lockstep.steps == len(trace["u"]) > 1000
    assert lockstep.worst <= TOLERANCE
    assert counts(c_policy) == counts(numpy_policy)
    for event in events:
        assert counts(numpy_policy)[event] > 0, (kind, event, counts(numpy_policy))
    assert c_policy.describe()["backend"] == "c" and numpy_policy.describe()["backend"] == "numpy"


@pytest.mark.parametrize(
    ("kind", "events"),
    [
        ("random-off", ("mode_overrides", "safety_projections")),
        ("trained-like", ("mode_overrides", "safety_projections", "fallbacks_box")),
        ("distance", ("fallbacks_box", "fallbacks_distance")),
    ],
)
def test_edge_cases_decide_as_numpy(full, folders, kind, events) -> None:
    """WLTC 3 at the SOC bounds and just inside, the engine off, just started, either side of the
    minimum on-time (and of its tolerance) and long on: each step the same decision and counts."""
    numpy_policy, c_policy = pair(full, folders[kind])
    plant, battery = Plant(full), full.params.battery
    dt, min_on = float(full.sample_time_s), float(plant.min_on_s)
    on_times = (
        0.0,
        dt,
        min_on - dt,
        min_on - 2 * TIME_TOLERANCE_S,
        min_on - TIME_TOLERANCE_S / 2,
        min_on,
        60.0,
    )
    socs = (battery.soc_lower, battery.soc_lower + 2e-4, 0.6, battery.soc_upper - 2e-4, battery.soc_upper)
    engine = set()
    for soc in socs:
        for on_time in on_times:
            for obs in full_observations(full, "wltc3", soc, on_time, numpy_policy.preview_steps, every=5):
                expected = numpy_policy.decide(obs)
                check(expected, c_policy.decide(obs), obs)
                engine.add(expected.engine_on)
    assert engine == {None, True, False}
    assert counts(c_policy) == counts(numpy_policy)
    for event in events:
        assert counts(numpy_policy)[event] > 0, (kind, event, counts(numpy_policy))


def test_policies_of_one_library_keep_their_own_state(full, folders) -> None:
    """Two C policies of one folder share the extension; each keeps its braking idle (the port's
    state) through the other's steps."""
    numpy_policy, first = pair(full, folders["random-on"])
    second = FullNeuralPolicy(full, folders["random-on"], backend="c")
    assert second.compiled.startswith("cache:")
    horizon = numpy_policy.preview_steps
    others = itertools.cycle(list(full_observations(full, "udds", 0.7, 5.0, horizon, every=1)))
    for obs in full_observations(full, "wltc3", 0.55, 30.0, horizon, every=1):
        second.decide(next(others))
        check(numpy_policy.decide(obs), first.decide(obs), obs)
    assert counts(first) == counts(numpy_policy)


def test_backend_choice_fallback_and_pickling(full, folders, tmp_path, monkeypatch) -> None:
    folder = folders["trained-like"]
    numpy_policy, c_policy = pair(full, folder)
    with pytest.raises(InputError, match="backend 'fortran': one of auto, numpy, c"):
        FullNeuralPolicy(full, folder, backend="fortran")
    assert c_policy._step is not None and c_policy._step.decisions_in_c
    again = pickle.loads(pickle.dumps(c_policy))
    assert again.backend == "c" and again.compiled.startswith("cache:")
    obs = [o for o in full_observations(full, "udds", 0.6, 4.0, c_policy.preview_steps, every=3) if o.moving]
    for o in obs:
        check(numpy_policy.decide(o), again.decide(o), o)
    monkeypatch.setenv(BACKEND_ENV, "numpy")
    assert FullNeuralPolicy(full, folder).backend == "numpy"
    monkeypatch.delenv(BACKEND_ENV)
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path / "empty-cache"))
    monkeypatch.setattr(nmpc_compiled, "find_compiler", lambda: None)
    fallback = FullNeuralPolicy(full, folder)
    assert fallback.backend == "numpy" and fallback.backend_requested == "auto"
    assert "no C compiler" in str(fallback.describe()["compiled"])
    with pytest.raises(InputError, match=r"backend 'c' unavailable \(CompileError: no C compiler") as error:
        FullNeuralPolicy(full, folder, backend="c")
    assert "\n" not in str(error.value)
