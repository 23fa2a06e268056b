"""Route drives with SUMO: determinism, plausibility and reliability (SPEC: Route drives).

Most tests use a 1.5 km test route with three signals, which SUMO drives in a fraction of a
second; one drives the default 9.6 km route twice (through the built-in drives).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hevmpc.cycles.cycle import MAX_ACCEL_MPS2, Cycle
from hevmpc.cycles.route import (
    DriveSet,
    Route,
    SumoError,
    SumoNotFoundError,
    builtin,
    builtin_drive,
    drives,
    generate_drives,
    list_builtin_drives,
    load_route,
    route_app,
    simulation,
    sumo_tools,
)
from hevmpc.cycles.route.network import build_network
from hevmpc.cycles.route.variation import SCENARIOS, draw_settings
from hevmpc.errors import InputError

pytestmark = pytest.mark.slow  # subprocesses, SUMO, QEMU or a cluster: outside make test-fast

TEST_ROUTE = """
name = "test-1.5km"
description = "three signals in 1.5 km"

[traffic]
peak_veh_per_h_per_lane = 500.0
cross_peak_veh_per_h = 150.0
warmup_s = 60.0

[[segments]]
length_m = 300.0
speed_limit_kph = 50.0
lanes = 2
signal = { cycle_s = 80.0, green_split = 0.5, offset_s = 0.0 }

[[segments]]
length_m = 400.0
speed_limit_kph = 60.0
lanes = 2
grade_pct = 2.0
signal = { cycle_s = 80.0, green_split = 0.5, offset_s = 30.0 }

[[segments]]
length_m = 500.0
speed_limit_kph = 50.0
lanes = 2
signal = { cycle_s = 90.0, green_split = 0.5, offset_s = 60.0 }

[[segments]]
length_m = 300.0
speed_limit_kph = 50.0
lanes = 1
"""
LENGTH_TOLERANCE = 0.02
"""Every drive's length within 2 % of the route's (the issue's acceptance criterion)."""


@pytest.fixture(scope="module")
def route_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("route") / "test_route.toml"
    path.write_text(TEST_ROUTE)
    return path


@pytest.fixture(scope="module")
def route(route_file: Path) -> Route:
    return load_route(route_file)


@pytest.fixture(scope="module")
def drive_set(route: Route) -> DriveSet:
    return generate_drives(route, 6, seed=11, untrained_fraction=0.5, workers=2)


@pytest.fixture(scope="module")
def drive_dir(drive_set: DriveSet, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return drive_set.to_dir(tmp_path_factory.mktemp("drives") / "out")


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_same_seed_gives_byte_identical_files(route: Route, drive_dir: Path, tmp_path: Path) -> None:
    again = generate_drives(route, 6, seed=11, untrained_fraction=0.5, workers=1)  # serial, too
    files = _files(again.to_dir(tmp_path / "again"))
    first = _files(drive_dir)
    assert sorted(files) == sorted(first)
    assert {"drives.json", "drive_000.csv", "drive_005.csv"} <= set(files)
    assert "drives.png" not in files  # saving draws nothing: the figure is the caller's
    for name, content in first.items():
        assert files[name] == content, name


def test_another_seed_gives_other_drives(route: Route, drive_set: DriveSet) -> None:
    other = generate_drives(route, 1, seed=12, workers=1)
    assert not np.array_equal(other.drives[0].speed_mps, drive_set.drives[0].speed_mps)


def test_drives_differ_from_each_other(drive_set: DriveSet) -> None:
    durations = [c.duration_s for c in drive_set.drives]
    assert len({c.speed_mps.tobytes() for c in drive_set.drives}) == len(drive_set.drives)
    assert max(durations) > min(durations)


def test_every_drive_covers_the_route(route: Route, drive_set: DriveSet) -> None:
    for cycle, info in zip(drive_set.drives, drive_set.info, strict=True):
        assert cycle.distance_km * 1000.0 == pytest.approx(route.length_m, rel=LENGTH_TOLERANCE)
        assert info["length_m"] == pytest.approx(cycle.distance_km * 1000.0, abs=0.01)
        assert info["duration_s"] == cycle.duration_s
        assert cycle.speed_mps[0] == 0.0 and cycle.speed_mps[-1] == 0.0


def test_accelerations_and_speeds_are_plausible(route: Route, drive_set: DriveSet) -> None:
    top_kph = max(s.speed_limit_kph for s in route.segments)
    for cycle in drive_set.drives:
        assert np.max(np.abs(cycle.accel_mps2)) <= MAX_ACCEL_MPS2
        assert (
            np.max(cycle.speed_mps) * 3.6 <= top_kph * SCENARIOS["other-driver"].driver.speed_factor.high + 1
        )
        assert cycle.sample_time_s == 1.0


def test_grade_follows_the_route(drive_set: DriveSet) -> None:
    for cycle in drive_set.drives:
        assert set(np.unique(cycle.grade_pct)) <= {0.0, 2.0}
        assert np.any(cycle.grade_pct == 2.0)


def test_stops_at_red_signals_appear(drive_set: DriveSet) -> None:
    at_red = [s for info in drive_set.info for s in info["stop_list"] if s.get("signal_state") in ("r", "y")]
    assert at_red, "no drive stopped at a red signal"
    assert sum(i["stops_at_red"] for i in drive_set.info) == len(at_red)
    for stop in at_red:
        assert stop["signal"] in {"n1", "n2", "n3"}
        assert 0 <= stop["signal_distance_m"] <= simulation.STOP_AT_SIGNAL_M


def test_trained_and_untrained_sets(drive_set: DriveSet) -> None:
    sets = [i["set"] for i in drive_set.info]
    assert sets == ["trained"] * 3 + ["untrained"] * 3
    assert [i["scenario"] for i in drive_set.info[3:]] == ["heavy-traffic", "other-driver", "heavy-traffic"]
    assert len(drive_set.trained) == 3 and len(drive_set.untrained) == 3
    for info in drive_set.info:
        assert 0.0 <= info["outside_band_fraction"] <= 1.0


def test_drives_json_holds_the_spec_fields(route: Route, drive_dir: Path) -> None:
    data = json.loads((drive_dir / "drives.json").read_text())
    assert data["seed"] == 11 and data["n"] == 6
    assert Route.model_validate(data["route"]) == route
    for k, info in enumerate(data["drives"]):
        assert info["file"] == f"drive_{k:03d}.csv"
        assert {"traffic", "driver", "set", "length_m", "duration_s", "stops", "redraws"} <= set(info)
        assert {"time_of_day_h", "demand_factor", "signal_offsets_s", "ego_depart_s"} <= set(info["traffic"])
        assert set(info["driver"]) == {"speed_factor", "accel_mps2", "decel_mps2", "sigma", "tau_s"}
    from hevmpc.cycles.route.figure import plot_drives

    figure = plot_drives(DriveSet.from_dir(drive_dir), drive_dir.parent / "drives.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_files_are_cycle_csvs_and_read_back(drive_set: DriveSet, drive_dir: Path) -> None:
    cycle = Cycle.from_csv(drive_dir / "drive_000.csv")
    assert np.array_equal(cycle.speed_mps, drive_set.drives[0].speed_mps)
    back = DriveSet.from_dir(drive_dir)
    assert back.route == drive_set.route and back.seed == drive_set.seed
    assert back.info == json.loads(json.dumps(drive_set.info))
    for a, b in zip(back.drives, drive_set.drives, strict=True):
        assert np.array_equal(a.speed_mps, b.speed_mps) and np.array_equal(a.grade_pct, b.grade_pct)


def test_from_dir_rejects_a_plain_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"no drives\.json"):
        DriveSet.from_dir(tmp_path)


def test_bad_arguments_are_input_errors(route: Route) -> None:
    with pytest.raises(InputError, match="number of drives"):
        generate_drives(route, 0, seed=1)
    with pytest.raises(InputError, match="seed"):
        generate_drives(route, 1, seed=-1)
    with pytest.raises(InputError, match="untrained fraction"):
        generate_drives(route, 1, seed=1, untrained_fraction=1.5)


def _sumo_children() -> list[int]:
    """Processes named sumo whose parent is this test process."""
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        if ppid == os.getpid() and name in ("sumo", "sleep", "fake-sumo"):
            out.append(int(pid))
    return out


def test_no_temporary_files_are_left(route: Route, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    work, scratch = tmp_path / "cwd", tmp_path / "tmp"
    work.mkdir()
    scratch.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    generate_drives(route, 1, seed=3, workers=1)
    assert list(work.iterdir()) == []
    assert list(scratch.iterdir()) == []
    assert _sumo_children() == []


def _fake_sumo_home(tmp_path: Path, script: str) -> Path:
    """A SUMO_HOME whose sumo is a shell script; netconvert and tools are the real ones."""
    real = sumo_tools.find_sumo()
    home = tmp_path / "fake_sumo"
    (home / "bin").mkdir(parents=True)
    (home / "bin" / "netconvert").symlink_to(real.netconvert)
    (home / "tools").symlink_to(real.tools)
    fake = home / "bin" / "sumo"
    fake.write_text("#!/bin/sh\n" + script + "\n")
    fake.chmod(0o755)
    return home


def test_sumo_missing_is_a_clear_error(route: Route, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(sumo_tools, "_home_candidates", lambda: [tmp_path / "nowhere"])
    with pytest.raises(SumoNotFoundError, match=r"SUMO not found .*pip install eclipse-sumo"):
        generate_drives(route, 1, seed=1)
    assert issubclass(SumoNotFoundError, InputError)


def test_sumo_failing_is_a_clear_error(route: Route, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    home = _fake_sumo_home(tmp_path, 'echo "Error: broken build" >&2; exit 3')
    monkeypatch.setenv("SUMO_HOME", str(home))
    with pytest.raises(SumoError, match=r"exited with code 3.*broken build"):
        generate_drives(route, 1, seed=1, workers=1)
    assert _sumo_children() == []


def test_hung_sumo_times_out_and_is_killed(
    route: Route, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    home = _fake_sumo_home(tmp_path, "exec sleep 600")
    monkeypatch.setenv("SUMO_HOME", str(home))
    monkeypatch.setattr(simulation, "CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(SumoError, match="no TraCI connection"):
        generate_drives(route, 1, seed=1, workers=1)
    assert _sumo_children() == []


def test_sumo_is_killed_on_ctrl_c(route: Route, monkeypatch: pytest.MonkeyPatch) -> None:
    seen = []

    def interrupted(conn, *args, **kwargs):  # type: ignore[no-untyped-def]
        conn.simulationStep()
        seen.extend(_sumo_children())
        raise KeyboardInterrupt

    monkeypatch.setattr(simulation, "_drive_loop", interrupted)
    with pytest.raises(KeyboardInterrupt):
        generate_drives(route, 1, seed=1, workers=1)
    assert len(seen) == 1  # SUMO was running ...
    assert _sumo_children() == []  # ... and is gone


def test_wall_clock_limit(route: Route, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(simulation, "DRIVE_WALL_TIMEOUT_S", 0.0)
    with pytest.raises(SumoError, match="longer than 0 s of wall time"):
        generate_drives(route, 1, seed=1, workers=1)
    assert _sumo_children() == []


def _one_run(route: Route, tmp_path: Path, seed: int) -> simulation.DriveRun:
    tools = sumo_tools.find_sumo()
    network = build_network(route, tmp_path, tools)
    settings = draw_settings(route, SCENARIOS["nominal"], np.random.default_rng(seed))
    return simulation.run_drive(route, network, settings, tools, tmp_path, "one")


def test_a_stuck_ego_is_detected(route: Route, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(simulation, "EGO_STUCK_S", 3.0)  # any wait at a red is "stuck"
    failures = [_one_run(route, tmp_path, seed).failure for seed in range(4)]
    assert any(f and "stuck" in f for f in failures), failures


def test_a_teleported_ego_is_detected(route: Route, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(simulation, "TIME_TO_TELEPORT_S", 3.0)  # SUMO teleports anyone waiting 3 s
    failures = [_one_run(route, tmp_path, seed).failure for seed in range(4)]
    assert any(f and "teleported" in f for f in failures), failures


def test_failed_drives_are_redrawn_and_recorded(
    route: Route, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    real = drives.run_drive
    calls = {"n": 0}

    def first_attempt_fails(*args, **kwargs):  # type: ignore[no-untyped-def]
        run = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 1:
            run.failure = "the ego vehicle was teleported at 42 s into the drive"
        return run

    monkeypatch.setattr(drives, "run_drive", first_attempt_fails)
    with caplog.at_level("WARNING", logger="hevmpc.cycles.route.drives"):
        result = generate_drives(route, 2, seed=5, workers=1)
    info = result.info[0]
    assert info["attempts"] == 2 and info["seed_spawn_key"] == [0, 1]
    assert info["redraws"][0]["reason"].startswith("the ego vehicle was teleported")
    assert result.info[1]["attempts"] == 1 and result.info[1]["redraws"] == []
    assert "route drive 0, attempt 0: the ego vehicle was teleported" in caplog.text
    clean = generate_drives(route, 2, seed=5, workers=1)
    assert np.array_equal(clean.drives[1].speed_mps, result.drives[1].speed_mps)  # others unchanged


def test_cli_writes_the_folder_and_refuses_to_mix(route_file: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "drives"
    args = ["drives", "--route", str(route_file), "--n", "2", "--seed", "4", "--out", str(out)]
    done = runner.invoke(route_app, args)
    assert done.exit_code == 0, done.output
    assert {"drives.json", "drives.png", "drive_000.csv", "drive_001.csv"} == {p.name for p in out.iterdir()}
    assert "2 drives of test-1.5km" in done.output
    again = runner.invoke(route_app, args)
    assert isinstance(again.exception, InputError) and "exists" in str(again.exception)
    forced = runner.invoke(route_app, [*args, "--force", "--quiet"])
    assert forced.exit_code == 0 and forced.output == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drives"]  # no temporary folder left


def test_cli_bad_input_writes_nothing(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "drives"
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[segments]]\nlength_m = 100.0\nspeed_limit_kph = 50.0\nlanes = 9\n')
    done = runner.invoke(route_app, ["drives", "--route", str(bad), "--out", str(out)])
    assert isinstance(done.exception, InputError) and "segments[0].lanes" in str(done.exception)
    done = runner.invoke(route_app, ["drives", "--n", "0", "--out", str(out)])
    assert isinstance(done.exception, InputError)
    assert list(tmp_path.iterdir()) == [bad]


def test_default_route_builtin_drives(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The one test on the 9.6 km default route: two drives, via the built-in set and its cache."""
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(builtin, "BUILTIN_N_DRIVES", 2)
    monkeypatch.setattr(builtin, "BUILTIN_UNTRAINED_FRACTION", 0.5)
    builtin._builtin_set.cache_clear()
    try:
        rows = list_builtin_drives()
        names = [r["name"] for r in rows]
        assert names == ["route-trained-01", "route-untrained-01", "route-average"]
        default = load_route("default")
        for row in rows:
            assert row["distance_km"] * 1000.0 == pytest.approx(default.length_m, rel=LENGTH_TOLERANCE)
            assert set(row) >= {"name", "duration_s", "distance_km", "source"}
        cycle = builtin_drive("route-untrained-01")
        assert cycle.name == "route-untrained-01" and np.max(np.abs(cycle.accel_mps2)) <= MAX_ACCEL_MPS2
        assert 9.6 / 80 * 3600 < cycle.duration_s < 9.6 / 10 * 3600  # between 80 and 10 km/h
        # a second process finds the cache: no SUMO run
        builtin._builtin_set.cache_clear()
        monkeypatch.setattr(builtin, "generate_drives", lambda *a, **k: pytest.fail("regenerated"))
        assert builtin_drive("route-untrained-01").speed_mps.tobytes() == cycle.speed_mps.tobytes()
        cached = list((tmp_path / "cache" / "route-drives").iterdir())
        assert len(cached) == 1 and not cached[0].name.startswith(".")
        with pytest.raises(InputError, match="unknown route drive"):
            builtin_drive("route-trained-99")
    finally:
        builtin._builtin_set.cache_clear()
