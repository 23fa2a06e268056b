"""hevmpc sweep: the rows of a tiny sweep, Dask gives the same rows, kill -9 then resume equals an
uninterrupted run, invalid overrides refused before any work."""

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from tests.conftest import urban_cycle

from hevmpc.cli import main
from hevmpc.dp.reference import GRID_TOLERANCE_PCT
from hevmpc.errors import InputError
from hevmpc.sweep import load_sweep, run_sweep, timing_columns
from hevmpc.sweep.run import require_distributed

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

CAPACITIES = [12663.0, 25326.0]


def _write_sweep(tmp_path, capacities=CAPACITIES, name="tiny.toml", extra=""):
    cycle = tmp_path / "short.csv"
    if not cycle.exists():
        urban_cycle(150, 12.0, "short").to_csv(cycle)
    path = tmp_path / name
    path.write_text(
        '[sweep]\nvehicle = "paper"\ncycles = ["short.csv"]\nstrategies = ["rule", "dp"]\n'
        f'dp_reference = true\n\n[grid]\n"battery.capacity_as" = {json.dumps(capacities)}\n{extra}'
    )
    return path


def _without_timing(frame):
    return frame.drop(columns=timing_columns(frame.columns))


def test_tiny_sweep_rows(tmp_path):
    sweep = load_sweep(_write_sweep(tmp_path))
    frame = run_sweep(sweep, tmp_path / "out")
    assert len(frame) == 4
    assert list(frame.columns[:3]) == ["battery.capacity_as", "strategy", "cycle"]
    assert frame["battery.capacity_as"].tolist() == [12663.0, 12663.0, 25326.0, 25326.0]
    assert frame["strategy"].tolist() == ["rule", "dp"] * 2
    assert set(frame["cycle"]) == {"short"}
    assert {"compute_us.median", "vehicle.battery_energy_kwh", "dp_eq_fuel_kg", "vs_dp_eq_pct"} <= set(frame)
    assert frame["vehicle.battery_energy_kwh"].iloc[2] == pytest.approx(
        2 * frame["vehicle.battery_energy_kwh"].iloc[0]
    )
    dp = frame[frame["strategy"] == "dp"]
    assert (dp["vs_dp_eq_pct"].abs() <= GRID_TOLERANCE_PCT).all()  # the DP is its own reference
    assert (frame["vs_dp_eq_pct"] >= -GRID_TOLERANCE_PCT).all()
    assert sorted(p.name for p in (tmp_path / "out" / "parts").iterdir()) == [
        f"job-{i:05d}.json" for i in range(4)
    ]
    # run again: nothing to do, the same rows
    again = run_sweep(sweep, tmp_path / "out")
    pd.testing.assert_frame_equal(frame, again)


def test_dask_cluster_gives_the_same_rows(tmp_path):
    distributed = pytest.importorskip("distributed")
    sweep = load_sweep(_write_sweep(tmp_path))
    local = run_sweep(sweep, tmp_path / "local", workers=2)
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=False,
        dashboard_address=None,
        host="127.0.0.1",
        protocol="tcp://",
    ) as cluster:
        remote = run_sweep(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address)
    pd.testing.assert_frame_equal(_without_timing(local), _without_timing(remote))


def test_interrupted_then_resumed_equals_uninterrupted(tmp_path):
    sweep = load_sweep(_write_sweep(tmp_path))
    full = run_sweep(sweep, tmp_path / "full")

    class Stop(Exception):
        pass

    def stop_after_first(index):
        raise Stop

    with pytest.raises(Stop):
        run_sweep(sweep, tmp_path / "resumed", on_part=stop_after_first)
    assert len(pd.read_parquet(tmp_path / "resumed" / "results.parquet")) == 1
    resumed = run_sweep(sweep, tmp_path / "resumed", workers=2)
    pd.testing.assert_frame_equal(_without_timing(full), _without_timing(resumed))


def _cli(*args):
    return [sys.executable, "-m", "hevmpc.cli", "sweep", *args]


def test_kill_9_then_resume_equals_uninterrupted(tmp_path):
    config = _write_sweep(tmp_path, capacities=[12663.0, 18994.5, 25326.0])
    full = tmp_path / "full"
    r = subprocess.run(
        _cli("--config", str(config), "--out", str(full), "--quiet"), capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cli("--config", str(config), "--out", str(out), "--quiet"))
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "parts").glob("job-*.json")):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list((out / "parts").glob("job-*.json")))
    assert 1 <= done_before < 6
    r = subprocess.run(
        _cli("--config", str(config), "--out", str(out), "--workers", "2", "--quiet"),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    a = pd.read_parquet(full / "results.parquet")
    b = pd.read_parquet(out / "results.parquet")
    pd.testing.assert_frame_equal(_without_timing(a), _without_timing(b))
    assert (out / "report.md").is_file() and (out / "figures" / "pareto_fuel_battery.png").is_file()


def test_bad_key_is_one_error_line_and_nothing_written(tmp_path, capsys):
    config = _write_sweep(tmp_path, extra='"battery.capacty_as" = [1.0]\n')
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        main(["sweep", "--config", str(config), "--out", str(out)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "battery.capacty_as" in err[0]
    assert not out.exists()


def test_invalid_value_names_the_key(tmp_path):
    with pytest.raises(InputError, match=r"battery\.capacity_as"):
        load_sweep(_write_sweep(tmp_path, capacities=[-1.0]))


def test_another_sweep_is_refused_unless_forced(tmp_path):
    run_sweep(load_sweep(_write_sweep(tmp_path, capacities=[25326.0])), tmp_path / "out")
    other = load_sweep(_write_sweep(tmp_path, capacities=[12663.0], name="other.toml"))
    with pytest.raises(InputError, match="another sweep"):
        run_sweep(other, tmp_path / "out")
    frame = run_sweep(other, tmp_path / "out", force=True)
    assert frame["battery.capacity_as"].tolist() == [12663.0, 12663.0]


def test_scale_groups_and_missing_dask(tmp_path, monkeypatch):
    keys = '"motor.max_motor_torque_nm", "motor.map_torque_nm"'
    group = "\n[scale.motor_torque]\nkeys = [{}]\nfactors = [0.5, 2.0]\n"
    torque = group.format(keys + ', "motor.max_generator_torque_nm"')
    sweep = load_sweep(_write_sweep(tmp_path, capacities=[25326.0], extra=torque))
    assert [v.columns["scale.motor_torque"] for v in sweep.variants] == [0.5, 2.0]
    base = sweep.variants[0].vehicle.params.motor.max_motor_torque_nm[0]
    assert sweep.variants[1].vehicle.params.motor.max_motor_torque_nm[0] == pytest.approx(4 * base)
    # the map's torque axis shrunk below the generator's limit: refused, naming the key
    with pytest.raises(InputError, match="max_generator_torque_nm"):
        load_sweep(_write_sweep(tmp_path, capacities=[25326.0], extra=group.format(keys), name="bad.toml"))
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(InputError, match=r"hevmpc\[cluster\]"):
        require_distributed()


def test_shipped_example_is_valid():
    from pathlib import Path

    import hevmpc.sweep

    example = Path(hevmpc.sweep.__file__).parent / "examples" / "battery_motor.toml"
    sweep = load_sweep(example)
    assert len(sweep.variants) == 30 and [c.name for c in sweep.cycles] == ["udds", "route-trained-01"]
    assert sweep.parameters == ["operation.mode", "battery.capacity_as", "scale.motor_torque"]
    assert sweep.base_columns == {
        "operation.mode": "paper",
        "battery.capacity_as": 25326.0,
        "scale.motor_torque": 1.0,
    }
    assert {v.vehicle.params.operation.mode for v in sweep.variants} == {"paper", "full"}
