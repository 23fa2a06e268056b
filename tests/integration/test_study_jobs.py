"""The study's evaluation through the jobs runner (hevmpc.jobs, the sweep's): one process, local
worker processes and a Dask LocalCluster give the same runs and traces (timing aside); killed
with -9 halfway, `hevmpc run` resumes with every finished run once and the rest run."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import pandas as pd
import pytest

from hevmpc.experiments.config import load_study
from hevmpc.experiments.pipeline import run_stages
from hevmpc.experiments.stages import study_stages

pytestmark = pytest.mark.slow  # subprocesses, SUMO and a cluster: outside make test-fast

STRATEGIES = ["rule", "dp", "nmpc"]  # the NMPC reads the dp stage's lambda.json (a file input)
N_DRIVES = 2
TIMING = "compute_us"


def _small_study(path: Path) -> Path:
    """The default study on two drives, three strategies, a coarse DP grid, no ablations, no
    forecast preview, no PIL: drives, dp, evaluate (6 runs) and report in about 15 s."""
    text = resources.files("hevmpc.experiments").joinpath("default_study.toml").read_text()
    values = {
        ("drives", "n_drives"): str(N_DRIVES),
        ("dp", "soc_points"): "101",
        ("dp", "split_points"): "41",
        ("evaluate", "strategies"): json.dumps(STRATEGIES),
        ("evaluate", "standard_cycles"): "[]",
        ("ablation", "nmpc_horizons"): "[]",
        ("ablation", "nmpc_models"): "[]",
        ("ablation", "nmpc_paper_lambda"): "false",
        ("ablation", "dnn_seeds"): "[]",
        ("preview", "forecasters"): "[]",
        ("pil", "enabled"): "false",
    }
    section, lines = "", []
    for line in text.splitlines():
        if m := re.match(r"^\[(\w+)\]", line):
            section = m[1]
        if (m := re.match(r"^(\w+) = ", line)) and (section, m[1]) in values:
            line = f"{m[1]} = {values.pop((section, m[1]))}"
        lines.append(line)
    assert not values, values
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(*args):
    return [sys.executable, "-m", "hevmpc.cli", "run", *args]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The small study run whole in one process (``--workers 1``)."""
    root = tmp_path_factory.mktemp("study")
    config = _small_study(root / "small.toml")
    out = root / "serial"
    r = subprocess.run(
        _run("--config", str(config), "--out", str(out), "--workers", "1", "--quiet"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return config, out


def _without_evaluation(serial_run: Path, out: Path) -> Path:
    """A copy of the run with its drives and dp stages only: the next run evaluates again."""
    shutil.copytree(serial_run, out)
    for stage in ("evaluate", "report"):
        shutil.rmtree(out / "stages" / stage)
    return out


def _runs(out: Path) -> list[dict]:
    """The evaluation's summaries, the run folder's path and the timing keys left out."""
    text = (out / "stages" / "evaluate" / "results.json").read_text()
    rows = json.loads(text.replace(str(out.resolve()), "RUN"))
    for row in rows:
        del row[TIMING]
    return rows


def _assert_same_evaluation(a: Path, b: Path) -> None:
    runs = _runs(a)
    assert runs == _runs(b)
    assert len(runs) == N_DRIVES * len(STRATEGIES)
    assert len({(r["cycle"], r["label"]) for r in runs}) == len(runs)  # none doubled
    traces = sorted(p.name for p in (a / "stages" / "evaluate" / "traces").iterdir())
    assert traces == sorted(r["trace"] for r in runs)
    assert sorted(p.name for p in (b / "stages" / "evaluate" / "traces").iterdir()) == traces
    for name in traces:
        pd.testing.assert_frame_equal(
            pd.read_parquet(a / "stages" / "evaluate" / "traces" / name).drop(columns=[TIMING]),
            pd.read_parquet(b / "stages" / "evaluate" / "traces" / name).drop(columns=[TIMING]),
        )


def _stages_run(outcomes) -> list[str]:
    return [o.name for o in outcomes if not o.cached]


def test_processes_and_a_dask_cluster_give_the_same_runs(serial, tmp_path):
    distributed = pytest.importorskip("distributed")
    config_file, serial_out = serial
    config = load_study(config_file)
    processes = _without_evaluation(serial_out, tmp_path / "processes")
    outcomes = run_stages(study_stages(config), config, processes, quiet=True, workers=2)
    assert _stages_run(outcomes) == ["evaluate", "report"]  # the key does not hold the workers
    _assert_same_evaluation(serial_out, processes)

    dask = _without_evaluation(serial_out, tmp_path / "dask")
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,  # each job pickled to another process, as on a cluster
        dashboard_address=None,
        host="127.0.0.1",
        protocol="tcp://",
    ) as cluster:
        outcomes = run_stages(
            study_stages(config), config, dask, quiet=True, scheduler=cluster.scheduler_address
        )
    assert _stages_run(outcomes) == ["evaluate", "report"]
    _assert_same_evaluation(serial_out, dask)
    assert not list((dask / "stages").glob(".evaluate.*"))  # the scratch is gone once done


def test_killed_evaluation_resumes_without_lost_or_doubled_runs(serial, tmp_path):
    config, serial_out = serial
    out = _without_evaluation(serial_out, tmp_path / "killed")
    args = ("--config", str(config), "--out", str(out), "--quiet")
    proc = subprocess.Popen(
        _run(*args, "--workers", "1"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    parts = out / "stages"
    deadline = time.time() + 120
    while time.time() < deadline and not list(parts.glob(".evaluate.work-*/parts/job-*.json")):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = {
        int(p.stem.split("-")[1]): json.loads(p.read_text())
        for p in parts.glob(".evaluate.work-*/parts/job-*.json")
    }
    assert 1 <= len(kept) < N_DRIVES * len(STRATEGIES)
    assert not (out / "stages" / "evaluate").exists()

    r = subprocess.run(_run(*args, "--workers", "2"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    _assert_same_evaluation(serial_out, out)
    results = json.loads((out / "stages" / "evaluate" / "results.json").read_text())
    for index, row in kept.items():
        assert results[index] == row  # timing included: kept, not run again
    assert not list((out / "stages").glob(".evaluate.*"))
