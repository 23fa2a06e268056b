"""Interrupt safety left over: ``hevmpc route drives`` stops at once on a real SIGINT or SIGTERM
(its SUMO workers are ended, not waited for), and the NMPC's shifted-plan check, a CasADi call,
defers a signal as a solve does instead of letting CasADi swallow it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import urban_cycle

from hevmpc.cycles.route.sumo_tools import SumoNotFoundError, find_sumo
from hevmpc.interrupts import Interrupted, stop_on_signals
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_problem import StageData
from hevmpc.sim.simulator import preview_windows

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

HEVMPC = (sys.executable, "-m", "hevmpc")
STOP_WITHIN_S = 1.0
"""From the signal to the exit (0.1 s when idle); the pool used to let its running drives finish
first (a drive takes 1 to 5 s)."""


def _descendants(pid: int) -> set[int]:
    found: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = {int(k) for k in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += list(kids - found)
            found |= kids
    return found


def _running(pid: int) -> bool:
    """Alive and not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def _sumo_available() -> bool:
    try:
        find_sumo()
    except SumoNotFoundError:
        return False
    return True


def _sumo_processes(pids: set[int]) -> list[int]:
    names = {}
    for p in pids:
        try:
            names[p] = Path(f"/proc/{p}/comm").read_text().strip()
        except OSError:
            continue
    return [p for p, name in names.items() if name == "sumo"]


@pytest.mark.skipif(not _sumo_available(), reason="SUMO is not installed")
@pytest.mark.parametrize("when", ["sumo-starting", "mid-drive"])
@pytest.mark.parametrize(
    ("sig", "group", "code", "line"),
    [(signal.SIGINT, True, 130, "interrupted"), (signal.SIGTERM, False, 143, "terminated")],
)
def test_route_drives_stop_at_once_and_leave_nothing(tmp_path, sig, group, code, line, when):
    # 8 drives on 2 workers: about 10 s of SUMO, so the signal arrives while drives run;
    # "sumo-starting": a SUMO has just started (it waits for its TraCI connection)
    proc = subprocess.Popen(
        [*HEVMPC, "route", "drives", "--n", "8", "--out", "X"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a group signal reaches it and its workers only
    )
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 30
        while not _sumo_processes(seen := seen | _descendants(proc.pid)):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"no SUMO running within 30 s: {seen}"
            time.sleep(0.005)
        if when == "mid-drive":
            time.sleep(0.5)
            seen |= _descendants(proc.pid)
        t0 = time.monotonic()
        if group:  # a Ctrl-C at a terminal reaches the whole process group
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
        seconds = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert (proc.returncode, err) == (code, f"{line}\n")
    assert out == ""
    assert seconds < STOP_WITHIN_S
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary folder
    time.sleep(0.5)  # time enough for a SUMO whose TraCI socket closed to quit
    left = sorted(p for p in seen if _running(p))
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert left == [], f"left running: {left}, SUMO among them: {_sumo_processes(set(left))}"


# -- the NMPC's shifted plan --------------------------------------------------------------------


def _observations(vehicle, horizon: int):
    demand = vehicle.demand(urban_cycle(150, 12.0, "short"))
    windows = preview_windows(demand, horizon)

    def obs(k: int, soc: float) -> Observation:
        d = demand
        return Observation(
            k,
            soc,
            float(d.speed_mps[k]),
            float(d.accel_mps2[k]),
            float(d.demand_torque_nm[k]),
            float(d.motor_speed_radps[k]),
            float(d.engine_speed_radps[k]),
            float(d.engine_max_torque_nm[k]),
            float(d.motor_max_torque_nm[k]),
            bool(d.moving[k]),
            Preview(windows, k),
        )

    driving = [int(k) for k in np.flatnonzero(demand.moving & (demand.demand_torque_nm > 0))]
    return obs, driving


class _SignalledRollout:
    """The solver's rollout, with a SIGINT arriving while it runs."""

    def __init__(self, rollout) -> None:
        self.rollout = rollout
        self.finished = False

    def __call__(self, *args):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs here, in the middle of the call
        result = self.rollout(*args)
        self.finished = True
        return result


def test_the_shifted_plan_check_defers_a_signal(vehicle):
    horizon = 10
    policy = NmpcPolicy(vehicle, horizon=horizon)
    obs, driving = _observations(vehicle, horizon)
    k = driving[5]
    assert policy.step(obs(k, 0.6)).reason == "ok"
    nxt = obs(k + 1, 0.6)
    stage = StageData.from_preview(nxt.preview, horizon, policy.settings.min_split_interval)
    rollout = _SignalledRollout(policy.solver.rollout)
    policy.solver.rollout = rollout
    with stop_on_signals(), pytest.raises(Interrupted) as stopped:
        policy._shifted_plan(0.6, stage)
    assert rollout.finished  # the call ran to its end; the signal was raised after it
    assert stopped.value.exit_code == 130
