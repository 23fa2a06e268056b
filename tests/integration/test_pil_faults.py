"""PIL faults: a controller that crashes or stalls on the target is reported, with its output, and
never hangs the run (HEVMPC_PIL_FAULT injects the fault into the target process only)."""

from __future__ import annotations

import json
import shutil
import time

import pytest

from hevmpc.cycles.standard import standard_cycle
from hevmpc.pil import run_pil
from hevmpc.pil.c_harness import FAULT_VARIABLE
from hevmpc.pil.cli import pil_command
from hevmpc.pil.run import truncate

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

TARGETS = [
    pytest.param("host", marks=pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")),
    pytest.param(
        "cortex-a9",
        marks=pytest.mark.skipif(
            shutil.which("arm-linux-gnueabihf-gcc") is None or shutil.which("qemu-arm") is None,
            reason="needs gcc-arm-linux-gnueabihf and qemu-user (make pil-deps)",
        ),
    ),
]


@pytest.fixture(scope="module")
def cycle():
    return truncate(standard_cycle("udds"), 60)


@pytest.mark.parametrize("target", TARGETS)
def test_a_crash_is_reported_with_its_output(monkeypatch, cycle, target) -> None:
    monkeypatch.setenv(FAULT_VARIABLE, "crash@25")
    report = run_pil(cycle, ["rule"], target=target, count_steps=2, timeout_s=20.0)
    result = report.strategies["rule"]
    assert result.status == "crashed"
    assert result.steps == 25  # the steps before the fault were decided and recorded
    assert "SIGSEGV" in result.message and "step 25" in result.message
    assert "pil: injected crash at step 25" in result.output
    summary = report.to_json()
    assert summary["matches_host"] is False
    assert summary["strategies"]["rule"]["status"] == "crashed"
    assert "instructions_mean" not in summary["strategies"]["rule"]
    assert result.policy is not None and result.policy.process._proc.poll() is not None


@pytest.mark.parametrize("target", TARGETS)
def test_a_stall_is_killed_after_the_timeout(monkeypatch, cycle, target) -> None:
    monkeypatch.setenv(FAULT_VARIABLE, "stall@5")
    start = time.monotonic()
    report = run_pil(cycle, ["rule"], target=target, count_steps=2, timeout_s=1.0)
    assert time.monotonic() - start < 30.0
    result = report.strategies["rule"]
    assert result.status == "stalled"
    assert result.steps == 5
    assert "no reply within 1 s" in result.message and "killed" in result.message
    assert "pil: injected stall at step 5" in result.output
    assert result.policy is not None and result.policy.process._proc.poll() is not None


def test_the_command_reports_a_crash_and_goes_on(monkeypatch, tmp_path, capsys) -> None:
    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    monkeypatch.setenv(FAULT_VARIABLE, "crash@3")
    out = tmp_path / "pil"
    pil_command(out=out, strategies="rule,nmpc", target="host", steps=12, quiet=True)
    data = json.loads((out / "pil.json").read_text())
    # the fault hits every target process: each strategy is reported, neither hangs the run
    assert [s["status"] for s in data["strategies"].values()] == ["crashed", "crashed"]
    assert all(s["steps"] == 3 for s in data["strategies"].values())
    assert "injected crash" in data["strategies"]["nmpc"]["output"]
    assert data["matches_host"] is False
    assert "warning: rule crashed on host" in capsys.readouterr().err
    assert "injected crash" in (out / "logs" / "rule-host.stderr").read_text()
