"""NMPC data collection: samples, resumption after kill -9, Dask gives the same samples."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from tests.conftest import urban_cycle

from hevmpc.data.collect import CollectionConfig, collect, plan_episodes
from hevmpc.errors import InputError
from hevmpc.learn.dataset import load_dataset

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

HORIZON = 5


def segments(n=3, length=150):
    """Stop-and-go drives of different peak speeds."""
    return [urban_cycle(length, 10.0 + 3.0 * i, f"seg{i}") for i in range(n)]


def config(**kw):
    base = {"soc0": [0.55, 0.65], "min_samples": 50, "horizon": HORIZON, "seed": 3}
    base.update(kw)
    return CollectionConfig(**base)


def test_samples_and_metadata(tmp_path):
    meta = collect(segments(2), config(), tmp_path / "ds", workers=1)
    ds = load_dataset(tmp_path / "ds")
    assert meta["samples"] == ds.rows_total and ds.n_samples == meta["trainable"] > 0
    assert ds.features[: HORIZON + 1] == ("soc", *(f"accel_{i}" for i in range(HORIZON)))
    assert np.all((ds.targets >= 0) & (ds.targets <= 1))
    assert set(ds.drives) == {"seg0", "seg1"}
    assert not (tmp_path / "ds.partial").exists()
    frame = pd.read_parquet(tmp_path / "ds" / "samples.parquet")
    assert {"drive_id", "step", "status", "solve_us", "u_0", f"u_{HORIZON - 1}"} <= set(frame.columns)


def test_min_samples_adds_episodes():
    drives = segments(2)
    few = plan_episodes(drives, config(min_samples=1))
    many = plan_episodes(drives, config(min_samples=2000))
    assert len(few) == 4 and len(many) > len(few)
    assert [e.soc0 for e in many] == [e.soc0 for e in plan_episodes(drives, config(min_samples=2000))]


def test_bad_input(tmp_path):
    with pytest.raises(InputError, match="no drives"):
        collect([], config(), tmp_path / "x")
    (tmp_path / "exists").mkdir()
    with pytest.raises(InputError, match="exists"):
        collect(segments(1), config(), tmp_path / "exists")


def _write_inputs(tmp_path):
    names = []
    for c in segments(3, 225):
        path = tmp_path / f"{c.name}.csv"
        c.to_csv(path)
        names.append(str(path))
    cfg = tmp_path / "collect.toml"
    cfg.write_text(
        "[drives]\ncycles = " + json.dumps(names) + "\n\n[collect]\n"
        f"soc0 = [0.5, 0.6, 0.7]\nmin_samples = 10\nhorizon = {HORIZON}\nseed = 5\n"
    )
    return cfg


def _cli(*args):
    return [sys.executable, "-m", "hevmpc.cli", "collect", *args]


def test_kill_9_then_resume_equals_uninterrupted(tmp_path):
    cfg = _write_inputs(tmp_path)
    full = tmp_path / "full"
    r = subprocess.run(
        _cli("--config", str(cfg), "--workers", "1", "--out", str(full)), capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr

    out = tmp_path / "resumed"
    partial = tmp_path / "resumed.partial"
    proc = subprocess.Popen(_cli("--config", str(cfg), "--workers", "1", "--out", str(out)))
    deadline = time.time() + 120
    while time.time() < deadline and not list(partial.glob("episode-*.parquet")):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(partial.glob("episode-*.parquet")))
    assert 1 <= done_before < 9 and not out.exists()

    r = subprocess.run(
        _cli("--config", str(cfg), "--workers", "2", "--out", str(out)), capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    a = pd.read_parquet(full / "samples.parquet").drop(columns="solve_us")
    b = pd.read_parquet(out / "samples.parquet").drop(columns="solve_us")
    pd.testing.assert_frame_equal(a, b)
    assert (
        json.loads((full / "dataset.json").read_text())["hash"]
        == json.loads((out / "dataset.json").read_text())["hash"]
    )


def test_dask_cluster_gives_the_same_samples(tmp_path):
    distributed = pytest.importorskip("distributed")
    drives = segments(2)
    local = collect(drives, config(), tmp_path / "local", workers=1)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        remote = collect(drives, config(), tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert local["hash"] == remote["hash"]
