"""PIL: each controller as C on the emulated Cortex-A9, in the loop, against the host build and the
Python policy (the NMPC on both of its models); the instruction count is exact (a loop of known
length, and the same as QEMU's -singlestep count on the controllers); the command's output and
its bad inputs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.pil import c_harness, counting, run_pil, toolchain
from hevmpc.pil.cli import pil_command
from hevmpc.pil.controllers import controller
from hevmpc.pil.process import ControllerProcess
from hevmpc.pil.protocol import Layout
from hevmpc.pil.run import select_steps, truncate
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import random_network
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import default_nmpc_settings
from hevmpc.sim.simulator import preview_windows
from hevmpc.vehicle.plant import Plant

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

HORIZON = 10
STEPS = 90
needs_arm = pytest.mark.skipif(
    shutil.which("arm-linux-gnueabihf-gcc") is None or shutil.which("qemu-arm") is None,
    reason="needs gcc-arm-linux-gnueabihf and qemu-user (make pil-deps)",
)
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    # narrow acceleration ranges: some steps of the cycle fall back to the rule (the OOD guard)
    ranges = np.array([(0.5, 0.7)] + [(-1.0, 1.2)] * HORIZON)
    network = random_network(paper_features(HORIZON), HORIZON, (12, 8), ranges, np.random.default_rng(3))
    path = tmp_path_factory.mktemp("policy") / "p"
    path.mkdir()
    network.save(path)
    return path


@pytest.fixture(scope="module")
def cycle():
    return truncate(standard_cycle("udds"), STEPS)


@pytest.fixture(scope="module")
def report(policy_dir, cycle, tmp_path_factory):
    if shutil.which("arm-linux-gnueabihf-gcc") is None or shutil.which("qemu-arm") is None:
        pytest.skip("needs gcc-arm-linux-gnueabihf and qemu-user (make pil-deps)")
    out = tmp_path_factory.mktemp("pil")
    result = run_pil(cycle, target="cortex-a9", policy_dir=policy_dir, count_steps=3, output_dir=out)
    result.save(out)
    return result, out


@needs_arm
def test_every_controller_runs_on_the_target_and_matches_host_and_python(report) -> None:
    result, _ = report
    assert list(result.strategies) == ["rule", "dnn", "nmpc"]
    for name, s in result.strategies.items():
        assert s.status == "ok", (name, s.message, s.output)
        assert s.steps == STEPS
        host, python = s.host_difference(), s.python_difference()
        assert host is not None and python is not None
        tolerance = 1e-9 if name in ("rule", "dnn") else 1e-6
        assert s.tolerance == tolerance
        assert host <= tolerance, (name, host)
        assert python <= tolerance, (name, python)
        u = s.u()
        assert np.all((u >= 0.0) & (u <= 1.0))
    assert result.matches_host and result.matches_python
    # every path of the ports was exercised: the rule's split, the network and its OOD fallback,
    # the NMPC's solves
    sources = {name: {r.reply.source for r in s.policy.records} for name, s in result.strategies.items()}
    assert sources["rule"] == {0, 1}
    assert {0, 1, 2} <= sources["dnn"]
    assert 0 in sources["nmpc"]
    # the NMPC is the default settings' (the model included), without the rescue on both ends
    nmpc = result.strategies["nmpc"]
    assert nmpc.describe["model"] == default_nmpc_settings().model
    python = nmpc.policy.shadows["python"].policy
    assert python.solver.rescue_name is None and python.problem.model_name == nmpc.describe["model"]
    fallbacks = [r.reply.fallback for r in nmpc.policy.records]
    assert sum(fallbacks) == sum(python.fallback_reasons.values())


@needs_arm
def test_pil_json_and_instruction_counts(report) -> None:
    _, out = report
    data = json.loads((out / "pil.json").read_text())
    assert data["target"] == "cortex-a9" and data["cycle"] == "udds" and data["emulated"]
    assert data["matches_host"] is True
    assert "emulated" in data["timing"] and "nochain,in_asm,exec" in data["instructions"]
    means = {}
    for name in ("rule", "dnn", "nmpc"):
        s = data["strategies"][name]
        assert s["steps"] == STEPS
        assert 0 < s["us_min"] <= s["us_mean"] <= s["us_max"]
        assert 0 < s["instructions_min"] <= s["instructions_mean"] <= s["instructions_max"]
        assert s["instructions_steps"] == 3 and s["instructions_replay_identical"]
        assert float(s["instructions_min"]).is_integer()
        assert 0 < s["instructions_own_mean"] <= s["instructions_mean"]
        assert "estimate" in s["estimate_ms_cortex_a9_1p5ghz"]["assumption"]
        assert s["matches_host"] and s["matches_python"]
        means[name] = s["instructions_mean"]
        trace = (out / f"trace_{name}.csv").read_text().splitlines()
        assert len(trace) == STEPS + 1 and trace[0].startswith("step,u_target,u_host,u_python")
        assert (out / "src" / name / "pil_main.c").is_file()
        assert (out / "logs" / f"build-{name}-cortex-a9.log").is_file()
    # the network calls libm's tanh, counted with it; the NMPC is the costliest by far
    assert data["strategies"]["dnn"]["instructions_library_mean"] > 0
    assert means["nmpc"] > 10 * max(means["rule"], means["dnn"])
    assert (out / "src" / "nmpc" / "pil_nmpc_casadi.c").is_file()
    assert (out / "src" / "dnn" / "hevmpc_policy.c").is_file()


def observations_at(vehicle, cycle_name: str, soc: float, horizon: int, every: int):
    """Observations of a cycle at a given SOC, built as the simulator builds them."""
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
        )


@needs_gcc
@pytest.mark.parametrize(
    ("name", "nmpc_model"), [("rule", None), ("dnn", None), ("nmpc", "smooth"), ("nmpc", "polynomial")]
)
def test_ports_equal_the_python_policies_up_to_the_soc_bounds(
    name, nmpc_model, vehicle, policy_dir, tmp_path
) -> None:
    settings = default_nmpc_settings().model_copy(update={"model": nmpc_model}) if nmpc_model else None
    ctrl = controller(name, vehicle, policy_dir, settings)
    chain = toolchain.toolchain("host")
    built = toolchain.build(chain, ctrl.files, tmp_path, ctrl.harness_sources, ctrl.controller_sources)
    python = ctrl.python_policy
    model = vehicle.control_model
    worst, decided = 0.0, 0
    with ControllerProcess(
        [str(built.binary)], ctrl.layout, stderr_path=tmp_path / "stderr", cwd=tmp_path, timeout_s=20
    ) as process:
        process.reset()
        python.reset()
        for soc in (
            model.soc_lower,
            model.soc_lower + 2e-4,
            0.47,
            0.6,
            model.soc_upper - 2e-4,
            model.soc_upper,
        ):
            for obs in observations_at(vehicle, "wltc3", soc, ctrl.horizon, every=11):
                reply = process.step(ctrl.layout.pack_observation(obs))
                decision = python.decide(obs)
                worst = max(worst, abs(reply.u - decision.u))
                assert reply.fallback == decision.fallback, (soc, obs.step)
                decided += obs.moving and obs.demand_torque_nm > 0
    assert decided > 500
    assert worst <= ctrl.tolerance, worst
    if name == "dnn":  # the safety layer's projection and the OOD guard both acted
        assert isinstance(python, NeuralPolicy) and python.projections > 0 and python.fallbacks > 0
    if name == "nmpc":
        assert isinstance(python, NmpcPolicy) and python.problem.model_name == nmpc_model


@needs_arm
@needs_gcc
@pytest.mark.parametrize("name", ["dnn", "nmpc"])
def test_block_counts_equal_singlestep_counts(name, vehicle, policy_dir, report, tmp_path) -> None:
    """The translation-block count (the default) equals QEMU's -singlestep count, instruction by
    instruction, on steps of the closed loop: the network with libm's tanh, the NMPC's solver."""
    result, _ = report
    records = result.strategies[name].policy.records
    ctrl = controller(name, vehicle, policy_dir)
    chain = toolchain.toolchain("cortex-a9")
    built = toolchain.build(
        chain, ctrl.files, tmp_path / "build", ctrl.harness_sources, ctrl.controller_sources
    )
    counter = counting.build_counter(tmp_path)
    steps = select_steps(len(records), 12 if name == "dnn" else 2)
    args = (
        chain,
        built.binary,
        ctrl.layout,
        counter,
        steps,
        [r.observation for r in records],
        [r.state_before for r in records],
        [r.reply.u for r in records],
    )
    blocks = counting.count_instructions(*args, cwd=tmp_path, log_dir=tmp_path, timeout_s=300, label="tb")
    single = counting.count_instructions(
        *args, cwd=tmp_path, log_dir=tmp_path, timeout_s=300, label="ss", singlestep=True
    )
    assert blocks.replay_identical and single.replay_identical
    assert np.array_equal(blocks.total, single.total) and np.array_equal(blocks.own, single.own)
    assert blocks.total.min() > 0
    assert "0 stopped, 0 errors" in (tmp_path / "tb.counter.log").read_text()


LOOP_CONTROLLER = r"""
#include "pil_controller.h"
/* exactly 2 instructions per iteration: the counter's difference between two steps is exact */
__attribute__((noinline)) static void spin(int n)
{
    __asm__ volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(n) : : "cc");
}
void pil_controller_reset(void) {}
void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    spin((int)obs->step);
    decision->u = 0.5;
}
void pil_controller_get_state(double *state) { (void)state; }
void pil_controller_set_state(const double *state) { (void)state; }
"""


@needs_arm
@needs_gcc
def test_instruction_count_is_exact_on_a_known_loop(tmp_path) -> None:
    from hevmpc.pil.protocol import header_text

    chain = toolchain.toolchain("cortex-a9")
    layout = Layout(1, 0)
    files = {
        "pil_protocol.h": header_text(layout, "rule"),
        c_harness.CONTROLLER_HEADER: c_harness.CONTROLLER_HEADER_TEXT,
        c_harness.MAIN_SOURCE: c_harness.MAIN_TEXT,
        "loop.c": LOOP_CONTROLLER,
    }
    built = toolchain.build(chain, files, tmp_path / "build", [c_harness.MAIN_SOURCE], ["loop.c"])
    counter = counting.build_counter(tmp_path)
    spins = [1, 10, 1000, 54321]
    observations = []
    for n in spins:
        obs = np.zeros(layout.observation_doubles)
        obs[0] = n
        observations.append(obs)
    counts = counting.count_instructions(
        chain,
        built.binary,
        layout,
        counter,
        list(range(len(spins))),
        observations,
        [np.zeros(0)] * len(spins),
        [0.5] * len(spins),
        cwd=tmp_path,
        log_dir=tmp_path,
        timeout_s=60,
    )
    assert counts.replay_identical
    overhead = counts.total - 2 * np.array(spins)
    assert np.all(overhead == overhead[0]) and 0 < overhead[0] < 50
    assert np.array_equal(counts.own, counts.total)  # no library call in this controller


@needs_gcc
def test_command_on_the_host_writes_its_folder_whole(tmp_path, policy_dir) -> None:
    out = tmp_path / "pil"
    pil_command(
        out=out,
        policy=policy_dir,
        target="host",
        cycle="udds",
        strategies="rule,dnn",
        steps=40,
        count_steps=5,
        timeout=20.0,
        vehicle=None,
        force=False,
        quiet=True,
    )
    data = json.loads((out / "pil.json").read_text())
    assert data["target"] == "host" and not data["emulated"] and data["steps"] == 40
    assert data["matches_host"] and data["matches_python"]
    for name in ("rule", "dnn"):
        s = data["strategies"][name]
        assert {"steps", "us_min", "us_mean", "us_max"} <= set(s)
        assert "instructions_mean" not in s  # the host cannot count them
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pil"]
    # an existing folder is refused, then replaced whole with --force
    with pytest.raises(InputError, match="exists"):
        pil_command(out=out, strategies="rule", target="host", steps=5, quiet=True)
    pil_command(out=out, strategies="rule", target="host", steps=5, force=True, quiet=True)
    assert list(json.loads((out / "pil.json").read_text())["strategies"]) == ["rule"]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"strategies": "rule,ecms"}, "unknown ecms"),
        ({"strategies": "dnn"}, r"needs a trained policy folder"),
        ({"target": "m68k"}, "--target 'm68k'"),
        ({"cycle": "no-such-cycle"}, "unknown cycle"),
        ({"steps": 0}, "--steps 0"),
        ({"count_steps": -1}, "--count-steps -1"),
        ({"policy": "absent", "strategies": "dnn"}, "does not exist"),
    ],
)
def test_bad_input_is_an_input_error_and_writes_nothing(tmp_path, options, message) -> None:
    if "policy" in options:
        options = {**options, "policy": tmp_path / options["policy"]}
    args = {"out": tmp_path / "pil", "target": "host", "strategies": "rule", "steps": 5, "quiet": True}
    with pytest.raises(InputError, match=message):
        pil_command(**(args | options))
    assert not any(p.name.startswith((".pil", "pil")) for p in tmp_path.iterdir())
