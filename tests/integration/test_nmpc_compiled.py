"""``solver = "sqp-c"``: the SQP as compiled C in-process makes the CasADi SQP's decisions, keeps
its fallbacks and fault handling, is built once into a content-keyed cache, and falls back to
CasADi where it cannot be built.

The library is built in the normal cache (``$HEVMPC_CACHE_DIR/nmpc-c``, default
``~/.cache/hevmpc``): a few seconds on the first run on a machine, then loaded. Every test here
uses the default problem at N = 10 (one library); the cache mechanics are checked on a small C
file.
"""

from __future__ import annotations

import math
import os
import signal
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.route.builtin import builtin_drive
from hevmpc.cycles.standard import standard_cycle
from hevmpc.interrupts import Interrupted, stop_on_signals
from hevmpc.policies import nmpc_compiled
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_compiled import CompiledSqp, build_library, find_compiler, library_key
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings
from hevmpc.sim.simulator import simulate

HORIZON = 10
U_TOLERANCE = 1e-6
"""The SQP's own tolerance (``tol_pr``, ``tol_du``, ``acceptance_tolerance``) and the PIL's: the
same C, compiled with ``-ffp-contract=off``, does the same IEEE operations as CasADi's virtual
machine, so on x86-64 the decisions are bit for bit equal (measured: max |du| = 0 on UDDS, WLTC
class 3 and a route drive); the bound leaves room for a compiler that orders some operations
differently, no more."""
FUEL_TOLERANCE = 1e-7
"""Relative closed-loop fuel."""

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (gcc or cc)")


def udds_head(seconds: int) -> Cycle:
    udds = standard_cycle("udds")
    return Cycle.from_arrays(f"udds-{seconds}", udds.time_s[: seconds + 1], udds.speed_mps[: seconds + 1])


def without_rescue() -> NmpcSettings:
    s = default_nmpc_settings()
    return s.model_copy(update={"sqp": s.sqp.model_copy(update={"rescue": "none"})})


@pytest.fixture(scope="module")
def compiled(vehicle) -> NmpcPolicy:
    policy = NmpcPolicy(vehicle, horizon=HORIZON, solver="sqp-c")
    assert policy.solver.solver_name == "sqp-c", policy.solver.compiled
    return policy


@pytest.fixture(scope="module")
def casadi_sqp(vehicle) -> NmpcPolicy:
    return NmpcPolicy(vehicle, horizon=HORIZON, solver="sqp")


def closed_loops(cycle: Cycle, *policies: NmpcPolicy) -> list[tuple[np.ndarray, dict, dict, dict]]:
    out = []
    for policy in policies:
        t = simulate(cycle, policy)
        out.append(
            (
                np.asarray(t["u_request"]),
                t.summary(),
                dict(policy.fallback_reasons),
                dict(policy.solver.rescues),
            )
        )
    return out


def assert_same_decisions(reference, other) -> None:
    (u_ref, s_ref, fb_ref, rescues_ref), (u, s, fb, rescues) = reference, other
    assert np.max(np.abs(u - u_ref)) <= U_TOLERANCE
    assert s["fuel_kg"] == pytest.approx(s_ref["fuel_kg"], rel=FUEL_TOLERANCE, abs=0)
    assert s["soc_final"] == pytest.approx(s_ref["soc_final"], abs=1e-9)
    assert (s["fallbacks"], s["constraint_violations"]) == (
        s_ref["fallbacks"],
        s_ref["constraint_violations"],
    )
    assert (fb, rescues) == (fb_ref, rescues_ref)


# -- the same decisions ---------------------------------------------------------------------------


@needs_compiler
@pytest.mark.parametrize("cycle_name", ["udds", "route-trained-01"])
def test_sqp_c_decides_as_the_casadi_sqp(compiled, casadi_sqp, cycle_name):
    cycle = standard_cycle(cycle_name) if cycle_name == "udds" else builtin_drive(cycle_name)
    reference, other = closed_loops(cycle, casadi_sqp, compiled)
    assert_same_decisions(reference, other)
    assert other[1]["policy"]["solver"] == "sqp-c"
    if cycle_name == "udds":
        assert reference[3], "UDDS at N = 10 has steps the rescue answers: their path is compared too"


@needs_compiler
def test_without_the_rescue_the_same_steps_fall_back_the_same_way(vehicle):
    """The SQP's failures (iteration limit) are the compiled solver's, with CasADi's status."""
    cycle = standard_cycle("udds")
    reference, other = closed_loops(
        cycle,
        NmpcPolicy(vehicle, horizon=HORIZON, settings=without_rescue(), solver="sqp"),
        NmpcPolicy(vehicle, horizon=HORIZON, settings=without_rescue(), solver="sqp-c"),
    )
    assert reference[2], "this drive has SQP failures"
    assert_same_decisions(reference, other)


@needs_compiler
def test_two_policies_of_one_problem_share_the_library_and_keep_their_own_state(vehicle, compiled):
    cycle = udds_head(200)
    alone = np.asarray(simulate(cycle, compiled)["u_request"])
    second = NmpcPolicy(vehicle, horizon=HORIZON, solver="sqp-c")
    assert second.solver.compiled.startswith("cache:")
    assert second.solver.compiled.split(":", 1)[1] == compiled.solver.compiled.split(":", 1)[1]
    compiled.reset()
    decide = second.decide

    def both(obs):
        compiled.decide(obs)  # the other policy solves in between, on the same library
        return decide(obs)

    second.decide = both  # type: ignore[method-assign]
    assert np.array_equal(np.asarray(simulate(cycle, second)["u_request"]), alone)


# -- faults ---------------------------------------------------------------------------------------


@needs_compiler
def test_wall_time_cap(vehicle):
    """Every answer late: each step falls back, for the same reasons as with CasADi's SQP."""
    capped = default_nmpc_settings().model_copy(update={"max_solve_time_s": 1e-9})
    runs = []
    for solver in ("sqp", "sqp-c"):
        policy = NmpcPolicy(vehicle, horizon=HORIZON, settings=capped, solver=solver)  # type: ignore[arg-type]
        assert policy.solver.solver_name == solver
        t = simulate(udds_head(60), policy)
        assert t.summary()["fallbacks"] == t.steps
        runs.append((np.asarray(t["u_request"]), dict(policy.fallback_reasons)))
    assert runs[1][1]["time-cap"] > 0
    assert runs[1][1] == runs[0][1] and np.array_equal(runs[1][0], runs[0][0])


@needs_compiler
def test_a_non_finite_answer_is_refused_then_rescued_or_fallen_back_from(vehicle, compiled, monkeypatch):
    cycle = udds_head(120)
    real = CompiledSqp.solve
    calls = [0]

    def glitch(self, *args, **kwargs):
        answer = real(self, *args, **kwargs)
        calls[0] += 1
        if calls[0] % 7 == 0:
            x = answer.x.copy()
            x[3] = math.nan
            return replace(answer, x=x)
        return answer

    monkeypatch.setattr(CompiledSqp, "solve", glitch)
    plain = NmpcPolicy(vehicle, horizon=HORIZON, settings=without_rescue(), solver="sqp-c")
    for policy in (compiled, plain):
        calls[0] = 0
        t = simulate(cycle, policy)
        u = np.asarray(t["u_request"])
        assert np.all(np.isfinite(u)) and np.all((u >= 0) & (u <= 1))
        assert t.summary()["constraint_violations"] == 0
    # the rescue answers such a step; without it the step falls back
    assert compiled.solver.rescues["non-finite"] > 0 and not compiled.fallback_reasons
    assert plain.fallback_reasons["non-finite"] > 0


@needs_compiler
def test_a_signal_during_a_compiled_solve_is_raised_after_it(compiled, monkeypatch):
    """The solve runs inside ``signals_deferred``: the signal waits for the C call to end."""
    cycle = udds_head(60)
    real = CompiledSqp.solve
    events: list[str] = []

    def interrupted_solve(self, *args, **kwargs):
        if not events:
            os.kill(os.getpid(), signal.SIGINT)
        answer = real(self, *args, **kwargs)
        events.append("solved")
        return answer

    monkeypatch.setattr(CompiledSqp, "solve", interrupted_solve)
    with stop_on_signals(), pytest.raises(Interrupted) as stopped:
        simulate(cycle, compiled)
    assert events == ["solved"] and stopped.value.exit_code == 130


# -- building and the fallback to CasADi ----------------------------------------------------------


def test_without_a_compiler_the_casadi_sqp_runs_and_says_so(vehicle, casadi_sqp, monkeypatch, tmp_path):
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(nmpc_compiled.shutil, "which", lambda name: None)
    policy = NmpcPolicy(vehicle, horizon=HORIZON, solver="sqp-c")
    described = policy.solver.describe()
    assert described["solver"] == "sqp" and described["solver_requested"] == "sqp-c"
    assert "no C compiler" in str(described["compiled"])
    assert policy.describe()["solver"] == "sqp"
    cycle = udds_head(120)
    a, b = closed_loops(cycle, casadi_sqp, policy)
    assert np.array_equal(a[0], b[0])


def test_a_failed_build_falls_back_with_the_compiler_s_message(vehicle, monkeypatch, tmp_path):
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(nmpc_compiled, "find_compiler", lambda: "/bin/false")
    policy = NmpcPolicy(vehicle, horizon=HORIZON, solver="sqp-c")
    assert policy.solver.solver_name == "sqp"
    assert policy.solver.compiled.startswith("CompileError") and "/bin/false" in policy.solver.compiled
    assert list((tmp_path / "nmpc-c").iterdir()) == []  # nothing half-built left behind


SMALL_C = "double twice(double x) { return 2 * x; }\n"


@needs_compiler
def test_a_library_is_built_once_into_its_content_key_and_then_reused(tmp_path, monkeypatch):
    path = build_library(SMALL_C, folder=tmp_path)
    assert path == tmp_path / f"{library_key(SMALL_C)}.so" and path.is_file()
    assert library_key(SMALL_C + " ") != library_key(SMALL_C)
    monkeypatch.setattr(nmpc_compiled.subprocess, "run", lambda *a, **k: pytest.fail("built again"))
    assert build_library(SMALL_C, folder=tmp_path) == path


@needs_compiler
def test_concurrent_builds_of_one_library_do_not_clash(tmp_path):
    source = SMALL_C + "double thrice(double x) { return 3 * x; }\n"
    paths: list[Path] = []
    errors: list[BaseException] = []

    def build() -> None:
        try:
            paths.append(build_library(source, folder=tmp_path))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=build) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(paths)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [paths[0].name]  # no partial file left
