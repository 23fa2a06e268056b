"""PIL in full-hybrid operation (issue 16): the full rule, the full DNN-MPC (mode and split
networks, safety layer, mode logic) and the full NMPC (schedule screening, the candidates' NLPs,
integral feedback, fallbacks) as C on the emulated Cortex-A9, in the loop on a full vehicle,
equal to the host build and the Python policies in u and in the engine state; the ports equal
the Python policies on observations across the SOC range and the engine-on times (the NMPC on
its settings' variants too); what does not fit the vehicle is refused in one line."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from tests.unit.test_export_parity import full_policy_folder

from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.pil import run_pil, toolchain
from hevmpc.pil.cli import pil_command
from hevmpc.pil.controllers import controller
from hevmpc.pil.process import ControllerProcess
from hevmpc.pil.protocol import SOURCES
from hevmpc.pil.run import truncate
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import Network, random_network
from hevmpc.policies.neural_full import FullNeuralPolicy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import default_nmpc_settings
from hevmpc.sim.simulator import preview_windows
from hevmpc.vehicle.plant import Plant
from hevmpc.vehicle.registry import resolve_vehicle

pytestmark = pytest.mark.slow  # subprocesses and QEMU: outside make test-fast

STEPS = 200  # the full NMPC first starts the engine after step 150 of UDDS
needs_arm = pytest.mark.skipif(
    shutil.which("arm-linux-gnueabihf-gcc") is None or shutil.which("qemu-arm") is None,
    reason="needs gcc-arm-linux-gnueabihf and qemu-user (make pil-deps)",
)
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(scope="module")
def full():
    return resolve_vehicle("full")


@pytest.fixture(scope="module")
def full_dir(tmp_path_factory, full):
    # a demand-torque range narrower than UDDS's: some steps fall back to the full rule
    return full_policy_folder(tmp_path_factory.mktemp("full") / "p", full, seed=3, torque_nm=(-150.0, 90.0))


@pytest.fixture(scope="module")
def report(full_dir, full, tmp_path_factory):
    if shutil.which("arm-linux-gnueabihf-gcc") is None or shutil.which("qemu-arm") is None:
        pytest.skip("needs gcc-arm-linux-gnueabihf and qemu-user (make pil-deps)")
    out = tmp_path_factory.mktemp("pil")
    cycle = truncate(standard_cycle("udds"), STEPS)
    result = run_pil(
        cycle,
        ["rule", "dnn", "nmpc"],
        target="cortex-a9",
        policy_dir=full_dir,
        vehicle=full,
        count_steps=4,
        output_dir=out,
    )
    result.save(out)
    return result, out


@needs_arm
def test_full_controllers_run_on_the_target_and_match_host_and_python(report) -> None:
    result, out = report
    assert list(result.strategies) == ["rule", "dnn", "nmpc"]
    for name in ("rule", "dnn"):
        s = result.strategies[name]
        assert s.status == "ok", (name, s.message, s.output)
        assert s.steps == STEPS
        assert s.host_difference() <= 1e-9 and s.python_difference() <= 1e-9, name
        assert s.engine_mismatches("host") == 0 and s.engine_mismatches("python") == 0, name
        engine = set(s.policy.engine().tolist())
        assert {1, 2} <= engine, name  # the engine asked on and off
    assert result.matches_host and result.matches_python
    dnn = result.strategies["dnn"]
    python = dnn.policy.shadows["python"].policy
    assert isinstance(python, FullNeuralPolicy)
    # every path of the port: the networks, the rule's fallback, standstill and braking
    assert {r.reply.source for r in dnn.policy.records} == {0, 1, 2}
    assert python.fallbacks > 0 and python.mode_overrides > 0
    # the break-even idle: a state the harness carries and the replay restores
    assert any(r.state_before[0] > 0 for r in dnn.policy.records)

    data = json.loads((out / "pil.json").read_text())
    for name in ("rule", "dnn"):
        s = data["strategies"][name]
        assert s["matches_host"] and s["matches_python"]
        assert s["engine_state_mismatches_host"] == 0 and s["engine_state_mismatches_python"] == 0
        assert 0 < s["instructions_min"] <= s["instructions_mean"] <= s["instructions_max"]
        assert s["instructions_steps"] == 4 and s["instructions_replay_identical"]
        assert s["controller"]["operation"] == "full"
        header = (out / f"trace_{name}.csv").read_text().splitlines()[0]
        assert "engine_target,engine_host,engine_python" in header
    assert (out / "src" / "dnn" / "hevmpc_mode.c").is_file()
    assert (out / "src" / "dnn" / "pil_strategy_dnn_full.c").is_file()
    assert data["strategies"]["dnn"]["instructions_library_mean"] > 0  # libm's tanh


def full_observations(vehicle, cycle_name: str, soc: float, on_time_s: float, horizon: int, every: int):
    """Observations of a cycle at a given SOC and engine-on time, built as the simulator builds them."""
    demand = vehicle.demand(standard_cycle(cycle_name))
    drive = Plant(vehicle).prepare(demand)
    windows = preview_windows(demand, horizon)
    for k in range(0, demand.n_steps, every):
        yield Observation(
            k,
            soc,
            float(demand.speed_mps[k]),
            float(demand.accel_mps2[k]),
            drive.td[k],
            drive.wm[k],
            drive.we[k],
            float(demand.engine_max_torque_nm[k]),
            float(demand.motor_max_torque_nm[k]),
            drive.moving[k],
            Preview(windows, k),
            engine_on_time_s=on_time_s if drive.moving[k] else 0.0,
        )


def with_distance_guard(folder, threshold: float):
    """The policy folder's split network with a Mahalanobis detector (unit precision in the
    normalised space) that flags steps within the box."""
    split = Network.load(folder)
    n = split.n_inputs
    info = {**split.info, "ood": {"method": "mahalanobis", "threshold": threshold}}
    guarded = type(split)(
        **{**split.__dict__, "ood_mean": np.zeros(n), "ood_precision": np.eye(n), "info": info}
    )
    guarded.save(folder)
    return folder


@needs_gcc
@pytest.mark.parametrize(
    ("name", "ood"), [("rule", "box"), ("dnn", "box"), ("dnn", "mahalanobis"), ("dnn", "box, SOC gain")]
)
def test_full_ports_equal_the_python_policies(name, ood, full, full_dir, tmp_path) -> None:
    """On WLTC 3 from the lower to the upper SOC bound, the engine off, just started, within and
    past the minimum on-time: the same u (1e-9), engine state and fallback, step after step (also
    with the mode network's SOC gain)."""
    folder = full_dir
    if ood == "mahalanobis":
        folder = with_distance_guard(shutil.copytree(full_dir, tmp_path / "guarded"), threshold=6.0)
    if ood == "box, SOC gain":
        folder = shutil.copytree(full_dir, tmp_path / "gain")
        meta = json.loads((folder / "policy.json").read_text())
        (folder / "policy.json").write_text(json.dumps({**meta, "mode_soc_gain": 0.5}))
    ctrl = controller(name, full, folder)
    built = toolchain.build(
        toolchain.toolchain("host"), ctrl.files, tmp_path, ctrl.harness_sources, ctrl.controller_sources
    )
    python = ctrl.python_policy
    battery = full.params.battery
    worst, decided, engine = 0.0, 0, set()
    plain = FullNeuralPolicy(full, full_dir, backend="numpy") if ood == "box, SOC gain" else None
    moved = 0  # steps the SOC gain changed (engine state or split)
    with ControllerProcess(
        [str(built.binary)], ctrl.layout, stderr_path=tmp_path / "stderr", cwd=tmp_path, timeout_s=20
    ) as process:
        process.reset()
        python.reset()
        for soc in (
            battery.soc_lower,
            battery.soc_lower + 2e-4,
            0.5,
            0.6,
            battery.soc_upper - 2e-4,
            battery.soc_upper,
        ):
            for on_time in (0.0, 1.0, 4.0, 60.0):
                for obs in full_observations(full, "wltc3", soc, on_time, ctrl.horizon, every=7):
                    reply = process.step(ctrl.layout.pack_observation(obs))
                    decision = python.decide(obs)
                    worst = max(worst, abs(reply.u - decision.u))
                    assert reply.engine_on == decision.engine_on, (soc, on_time, obs.step)
                    assert reply.fallback == decision.fallback, (soc, on_time, obs.step)
                    decided += obs.moving and obs.demand_torque_nm > 0
                    if plain is not None:
                        moved += plain.decide(obs) != decision
                    engine.add(decision.engine_on)
    assert decided > 1000
    # the DNN leaves the engine to the plant once a braking engine has idled its break-even time
    assert engine == ({None, True, False} if name == "dnn" else {True, False})
    assert worst <= ctrl.tolerance, worst
    if name == "dnn":  # the safety layer moved splits and forced modes, the guard fell back
        assert isinstance(python, FullNeuralPolicy)
        assert python.mode_soc_gain == (0.5 if ood == "box, SOC gain" else 0.0)
        # (with the gain, the SOC bounds read outside the mode network's box: the rule, no projection)
        projected = python.split.projections > 0 or ood == "box, SOC gain"
        assert (moved > 0) == (plain is not None)
        assert projected and python.mode_overrides > 0 and python.fallbacks > 0
        assert (python.split.fallbacks_by_cause["distance"] > 0) == (ood == "mahalanobis")


@pytest.fixture(scope="module")
def paper_dir(tmp_path_factory):
    ranges = np.array([(0.5, 0.7)] + [(-1.0, 1.2)] * 10)
    network = random_network(paper_features(10), 10, (6,), ranges, np.random.default_rng(3))
    path = tmp_path_factory.mktemp("paper") / "p"
    path.mkdir()
    network.save(path)
    return path


@pytest.mark.parametrize(
    ("vehicle", "strategies", "policy", "message"),
    [
        ("full", "dnn", "paper", "a paper-operation policy"),
        ("paper", "dnn", "full", "needs a full-operation vehicle"),
        ("no-such-vehicle", "rule", None, "unknown vehicle"),
    ],
)
def test_what_does_not_fit_is_refused_in_one_line(
    tmp_path, paper_dir, full_dir, vehicle, strategies, policy, message
) -> None:
    folder = {"paper": paper_dir, "full": full_dir, None: None}[policy]
    with pytest.raises(InputError, match=message) as error:
        pil_command(
            out=tmp_path / "pil",
            policy=folder,
            vehicle=vehicle,
            strategies=strategies,
            target="host",
            steps=5,
            quiet=True,
        )
    assert "\n" not in str(error.value)
    assert not any(p.name.startswith((".pil", "pil")) for p in tmp_path.iterdir())


@needs_gcc
def test_the_study_and_the_command_run_the_full_nmpc(tmp_path, full, full_dir) -> None:
    """Every strategy has a full-operation port now: none is skipped (``not_ported`` empty), and
    the command's default on a full vehicle is all three."""
    cycle = truncate(standard_cycle("udds"), 20)
    result = run_pil(cycle, ["rule", "nmpc"], target="host", vehicle=full, count_steps=0)
    data = result.to_json()
    assert list(data["strategies"]) == ["rule", "nmpc"] and data["operation"] == "full"
    assert data["not_ported"] == {} and data["matches_host"] and data["matches_python"]
    assert data["strategies"]["nmpc"]["controller"]["operation"] == "full"
    out = tmp_path / "pil"
    pil_command(out=out, policy=full_dir, vehicle="full", target="host", steps=20, count_steps=0, quiet=True)
    saved = json.loads((out / "pil.json").read_text())
    assert list(saved["strategies"]) == ["rule", "dnn", "nmpc"] and saved["not_ported"] == {}
    assert saved["matches_host"] and saved["matches_python"]
    assert (out / "src" / "nmpc" / "pil_strategy_nmpc_full.c").is_file()
    assert (out / "src" / "nmpc" / "pil_nmpc_full_data.h").is_file()


# -- the full NMPC ------------------------------------------------------------------------------------


@needs_arm
def test_full_nmpc_runs_on_the_target_equal_to_host_and_python(report) -> None:
    """The full NMPC on the emulated A9: its decisions equal the host build's bit for bit and the
    Python policy's (CasADi's sqp on the same NLP) within the solvers' tolerance, engine state
    exactly (measured: bit for bit too); the integral feedback's state is the Python policy's;
    its instructions are counted, replayed identically, and set against the DNN-MPC's."""
    result, out = report
    s = result.strategies["nmpc"]
    assert s.status == "ok", (s.message, s.output)
    assert s.steps == STEPS
    assert s.host_difference() == 0.0 and s.engine_mismatches("host") == 0
    assert s.python_difference() <= s.tolerance == 1e-6
    assert s.engine_mismatches("python") == 0
    assert s.matches_host() and s.matches_python()
    sources = {SOURCES["nmpc"][r.reply.source] for r in s.policy.records}
    assert {"nmpc", "standstill"} <= sources
    assert set(s.policy.engine().tolist()) == {1, 2}  # the engine asked on and off
    python = s.policy.shadows["python"].policy
    assert isinstance(python, NmpcPolicy) and python.problem.full
    # the integral of SOC - SOC_ref carried by the C state (its fifth double) is the Python one's
    gain = python.settings.full.lambda_integral_gain
    limit = python.settings.full.lambda_offset_limit_g
    offset = min(max(gain * s.policy.records[-1].reply.state[4], -limit), limit)
    assert offset != 0.0 and offset == python.lambda_offset_g

    data = json.loads((out / "pil.json").read_text())
    assert data["not_ported"] == {} and data["matches_host"] and data["matches_python"]
    n = data["strategies"]["nmpc"]
    assert n["instructions_steps"] == 4 and n["instructions_replay_identical"]
    assert 0 < n["instructions_min"] <= n["instructions_mean"] <= n["instructions_max"]
    assert n["sqp_iterations_mean"] >= 1 and n["controller"]["candidates"] == 2
    ratio = data["instructions_mean_ratio"]["nmpc/dnn"]
    assert ratio == n["instructions_mean"] / data["strategies"]["dnn"]["instructions_mean"] and ratio > 10
    assert (out / "src" / "nmpc" / "pil_nmpc_casadi.c").is_file()
    header = (out / "trace_nmpc.csv").read_text().splitlines()[0]
    assert "engine_target,engine_host,engine_python" in header


@needs_gcc
@pytest.mark.parametrize(
    ("model", "full_settings", "lambda0"),
    [
        ("smooth", {}, None),
        ("smooth", {"candidates": 0}, None),  # the exact enumeration: every schedule's NLP
        ("smooth", {"switches": 2}, None),
        ("polynomial", {"lambda_integral_gain": 0.0}, None),
        # charge worth three times the vehicle's lambda: the seed meets the SOC's upper bound
        ("smooth", {}, -3000.0),
    ],
)
def test_full_nmpc_port_equals_the_python_policy(model, full_settings, lambda0, full, tmp_path) -> None:
    """On WLTC 3 from the lower to the upper SOC bound, the engine off, just started and past the
    minimum on-time (the steps in sequence, so the warm starts, the kept plan and the integral
    carry over as they come): the same u, engine state, fallback and what decided, step after
    step, through every path (the NLPs, the shifted plan, the rule, standstill, no admissible
    schedule). Measured bit for bit; asserted to the solvers' tolerance."""
    base = default_nmpc_settings()
    settings = base.model_copy(update={"model": model, "full": base.full.model_copy(update=full_settings)})
    lam = None if lambda0 is None else EquivalenceFactor("quadratic", lambda0, 0.0, 0.6)
    ctrl = controller("nmpc", full, None, settings, nmpc_lambda=lam)
    built = toolchain.build(
        toolchain.toolchain("host"), ctrl.files, tmp_path, ctrl.harness_sources, ctrl.controller_sources
    )
    python = ctrl.python_policy
    assert isinstance(python, NmpcPolicy)
    assert lam is None or python.problem.equivalence_factor == lam
    battery = full.params.battery
    worst, sources, reasons = 0.0, set(), set()
    with ControllerProcess(
        [str(built.binary)], ctrl.layout, stderr_path=tmp_path / "stderr", cwd=tmp_path, timeout_s=20
    ) as process:
        process.reset()
        python.reset()
        lo, hi = battery.soc_lower, battery.soc_upper
        for soc in (lo, lo + 2e-4, 0.6, hi - 2e-4, hi):
            for on_time in (0.0, 1.0, 60.0):
                for obs in full_observations(full, "wltc3", soc, on_time, ctrl.horizon, every=23):
                    reply = process.step(ctrl.layout.pack_observation(obs))
                    step = python.step(obs)
                    where = (soc, on_time, obs.step)
                    worst = max(worst, abs(reply.u - step.u))
                    assert reply.engine_on == step.engine_on, where
                    assert reply.fallback == step.fallback, where
                    assert SOURCES["nmpc"][reply.source] == step.source, where
                    sources.add(step.source)
                    reasons.add(step.reason)
    assert worst <= ctrl.tolerance, worst
    assert sources == {"nmpc", "shifted-plan", "rule", "standstill"}
    assert "no-admissible-schedule" in reasons


def test_the_full_nmpc_port_refuses_what_it_does_not_have(full) -> None:
    """The screening's SOC step is ported on the battery polynomials: the smooth model's spline
    battery is refused, not approximated."""
    base = default_nmpc_settings()
    smooth = base.smooth_model.model_copy(update={"battery": "spline"})
    spline = base.model_copy(update={"smooth_model": smooth})
    with pytest.raises(ValueError, match="screens on the polynomial battery"):
        controller("nmpc", full, None, spline)
