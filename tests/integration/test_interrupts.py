"""Ctrl-C and SIGTERM, sent for real to ``hevmpc``: it stops within a second or two, exits 130 /
143 with one line, leaves no worker process and no temporary folder, writes nothing partial, and
keeps what a collection can resume from."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from tests.conftest import urban_cycle

from hevmpc.interrupts import Interrupted, signals_deferred, stop_on_signals

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

HEVMPC = (sys.executable, "-m", "hevmpc")
STOP_WITHIN_S = 3.0
"""Wall time from the signal to the exit (a second when the machine is idle; slack for CI)."""


def _children(pid: int) -> set[int]:
    """Every descendant of ``pid`` (psutil if installed, else /proc)."""
    try:
        import psutil
    except ImportError:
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
    try:
        return {c.pid for c in psutil.Process(pid).children(recursive=True)}
    except psutil.NoSuchProcess:
        return set()


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan that init has not reaped yet is gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


class Process:
    """One process in its own session (so that a group signal reaches only it and its workers)."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            argv,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.started = time.monotonic()
        self.seen: set[int] = set()

    def wait_for(self, condition, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert self.proc.poll() is None, f"ended before {what}: {self.proc.communicate()}"
            assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
            time.sleep(0.05)

    def children(self) -> set[int]:
        self.seen |= _children(self.proc.pid)
        return self.seen

    def stop(self, sig: int, *, group: bool = False) -> tuple[int, str, float]:
        """Send ``sig``; the exit code, stderr and seconds from the signal to the exit."""
        self.children()
        t0 = time.monotonic()
        if group:
            os.killpg(self.proc.pid, sig)
        else:
            self.proc.send_signal(sig)
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        return self.proc.returncode, err, time.monotonic() - t0

    def kill(self) -> None:
        for pid in {self.proc.pid, *self.seen}:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
        self.proc.communicate()


@pytest.fixture
def start(tmp_path):
    """Start a process in ``tmp_path``; whatever it leaves running is killed after the test."""
    started: list[Process] = []

    def start(*argv: str) -> Process:
        started.append(Process(list(argv), cwd=tmp_path))
        return started[-1]

    yield start
    for c in started:
        c.children()
        if c.proc.poll() is None or any(_running(p) for p in c.seen):
            c.kill()


def _left_running(c: Process) -> list[int]:
    time.sleep(0.2)  # a terminated worker may take a moment to exit
    return sorted(p for p in c.seen if _running(p))


def _temporaries(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if ".tmp-" in p.name)


# -- the handlers themselves ------------------------------------------------------------------


def test_a_signal_raises_interrupted_with_the_exit_code():
    with stop_on_signals(), pytest.raises(Interrupted) as stopped:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert stopped.value.exit_code == 143
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the previous handler is back


def test_a_deferred_block_ends_before_the_signal_is_raised():
    reached = []
    with stop_on_signals(), pytest.raises(Interrupted) as stopped:
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            reached.append("end of block")
        reached.append("after the block")
    assert reached == ["end of block"] and stopped.value.exit_code == 130


def test_a_second_signal_does_not_wait_for_the_deferred_block():
    with stop_on_signals(), pytest.raises(Interrupted), signals_deferred():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)
        pytest.fail("the second signal did not interrupt the block")


# -- item 1: an NMPC simulation stops -----------------------------------------------------------


@pytest.mark.parametrize(
    ("sig", "code", "line"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_nmpc_simulation_stops_and_writes_nothing(start, tmp_path, sig, code, line):
    # horizon 80 on WLTC class 3: ~10 s of solves, so the signal arrives while solving
    run = start(
        *HEVMPC, "simulate", "--cycle", "wltc3", "--strategy", "nmpc", "--horizon", "80", "--out", "r"
    )
    time.sleep(3.0)
    assert run.proc.poll() is None, run.proc.communicate()
    rc, err, seconds = run.stop(sig)
    assert (rc, err) == (code, f"{line}\n")
    assert seconds < STOP_WITHIN_S
    assert list(tmp_path.iterdir()) == []


# -- item 2: worker pools end with their parent; collection keeps its parts --------------------


def _collection_inputs(folder: Path) -> Path:
    names = []
    for i in range(3):
        path = folder / f"seg{i}.csv"
        urban_cycle(450, 10.0 + 3.0 * i, f"seg{i}").to_csv(path)
        names.append(str(path))
    config = folder / "collect.toml"
    config.write_text(
        "[drives]\ncycles = " + json.dumps(names) + "\n\n[collect]\n"
        "soc0 = [0.5, 0.6, 0.7]\nmin_samples = 10\nhorizon = 10\nseed = 5\n"
    )
    return config


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "group", "code", "word"),
    [(signal.SIGINT, True, 130, "interrupted"), (signal.SIGTERM, False, 143, "terminated")],
)
def test_collection_stops_keeps_its_parts_and_resumes(start, tmp_path, sig, group, code, word):
    config = _collection_inputs(tmp_path)
    args = ("collect", "--config", str(config), "--workers", "2", "--quiet", "--out", "ds")
    run = start(*HEVMPC, *args)
    partial = tmp_path / "ds.partial"
    run.wait_for(lambda: any(partial.glob("episode-*.parquet")), 60, "first episode")
    assert len(run.children()) >= 2  # the pool's workers
    rc, err, seconds = run.stop(sig, group=group)  # group: a Ctrl-C at a terminal

    assert rc == code and seconds < STOP_WITHIN_S, err
    kept = len(list(partial.glob("episode-*.parquet")))
    assert 1 <= kept < 9
    assert err == f"{word}; {kept} of 9 episodes kept in ds.partial (the same command resumes)\n"
    assert _left_running(run) == []
    assert not (tmp_path / "ds").exists() and _temporaries(tmp_path) == []

    again = start(*HEVMPC, *args).proc
    _, err = again.communicate(timeout=120)
    assert again.returncode == 0, err
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["samples"] > 0
    assert not partial.exists()


_FAKE_EVALUATION = textwrap.dedent(
    """
    import signal, sys, time
    from types import SimpleNamespace
    from hevmpc.experiments import evaluate

    def slow_job(job):
        time.sleep(60)

    evaluate.run_job = slow_job
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # any exception that unwinds the pool
    print("started", flush=True)
    evaluate.run_jobs([SimpleNamespace(strategy="rule")] * 6, workers=2, progress=False)
    """
)


def test_evaluation_workers_end_with_their_parent(start, tmp_path):
    script = tmp_path / "evaluate.py"
    script.write_text(_FAKE_EVALUATION)
    run = start(sys.executable, str(script))
    run.wait_for(lambda: len(run.children()) >= 2, 30, "two workers")
    # a SIGTERM landing while the pool is still forking its workers can be lost in CPython (2 of 10
    # runs under load): signal once the workers are up, as the study test below does
    time.sleep(1.0)
    rc, err, seconds = run.stop(signal.SIGTERM)
    assert rc == 143 and seconds < STOP_WITHIN_S, err  # not 60 s: the workers are not waited for
    assert _left_running(run) == []


@pytest.mark.slow
def test_sigterm_on_run_leaves_no_process_and_no_temporary_folder(start, tmp_path):
    run = start(*HEVMPC, "run", "--quick", "--out", "study")
    run.wait_for(lambda: len(run.children()) >= 2, 60, "worker processes")
    time.sleep(1.0)
    rc, err, seconds = run.stop(signal.SIGTERM)
    assert rc == 143 and err == "terminated\n", err
    assert seconds < 15  # the route drives' pool (not ours) lets its running SUMO drives finish
    assert _left_running(run) == []
    assert _temporaries(tmp_path) == []
