"""``hevmpc collect --drives DIR --vehicle NAME|FILE``: a folder of cycle CSVs or of route drives
(then its trained drives only, and it says so), and the vehicle the NMPC and the demand use,
recorded in dataset.json (name and content hash) and part of what a rerun resumes."""

from __future__ import annotations

import json
from importlib import resources

import pandas as pd
import pytest
from tests.conftest import urban_cycle

from hevmpc.cli import main
from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.route.drives import DRIVES_FILE, FORMAT, DriveSet
from hevmpc.cycles.route.model import DEFAULT_ROUTE, load_route
from hevmpc.data import collect as collect_module
from hevmpc.data.collect import CollectionConfig, collect, partial_dir, plan_episodes
from hevmpc.errors import InputError
from hevmpc.vehicle.vehicle import Vehicle

HORIZON = 5
COLLECT_TABLE = f"[collect]\nsoc0 = [0.6]\nmin_samples = 1\nhorizon = {HORIZON}\nseed = 1\n"
HEAVY_MASS_KG = 2200.0


def run_main(argv, capsys):
    with pytest.raises(SystemExit) as done:
        main(argv)
    captured = capsys.readouterr()
    return done.value.code, captured.out, captured.err


def one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def short_drives(n=2):
    return [urban_cycle(150, 10.0 + 3.0 * i, f"seg{i}") for i in range(n)]


@pytest.fixture
def csv_folder(tmp_path):
    folder = tmp_path / "cycles"
    folder.mkdir()
    for c in reversed(short_drives()):  # written out of order: collected by file name
        c.to_csv(folder / f"{c.name}.csv")
    (folder / "notes.txt").write_text("not a cycle\n")
    return folder


@pytest.fixture
def collect_file(tmp_path):
    path = tmp_path / "collect.toml"
    path.write_text(COLLECT_TABLE)  # no [drives]: --drives gives them
    return path


@pytest.fixture
def route_folder(tmp_path):
    """A route drives folder as ``hevmpc route drives`` writes it: 2 trained drives, 1 untrained."""
    folder = tmp_path / "route"
    folder.mkdir()
    sets = ["trained", "trained", "untrained"]
    infos = []
    for i, (cycle, drive_set) in enumerate(zip(short_drives(3), sets, strict=True)):
        name = f"drive_{i:03d}"
        cycle.to_csv(folder / f"{name}.csv")
        infos.append({"index": i, "name": name, "file": f"{name}.csv", "set": drive_set})
    data = {
        "format": FORMAT,
        "route": load_route(DEFAULT_ROUTE).model_dump(),
        "seed": 0,
        "n": 3,
        "untrained_fraction": 1 / 3,
        "drives": infos,
    }
    (folder / DRIVES_FILE).write_text(json.dumps(data))
    assert [c.name for c in DriveSet.from_dir(folder).trained] == ["drive_000", "drive_001"]
    return folder


@pytest.fixture
def heavy(tmp_path):
    """A vehicle file (the default vehicle, heavier) and a lambda file made for it."""
    shipped = resources.files("hevmpc.vehicle").joinpath("default_vehicle.toml").read_text()
    text = shipped.replace("mass_kg = 1500.0 ", f"mass_kg = {HEAVY_MASS_KG} ", 1)
    text = text.replace('name = "default-p2-compact-hybrid"', 'name = "heavy"', 1)
    assert text.count(f"mass_kg = {HEAVY_MASS_KG}") == 1 and 'name = "heavy"' in text
    path = tmp_path / "heavy.toml"
    path.write_text(text)
    vehicle = Vehicle.from_file(path)
    factor = json.loads(resources.files("hevmpc.dp").joinpath("default_lambda.json").read_text())
    factor["source"] |= {"vehicle": "heavy", "vehicle_sha256": vehicle.content_hash}
    lambda_file = tmp_path / "heavy_lambda.json"
    lambda_file.write_text(json.dumps(factor))
    return path, vehicle, lambda_file


def dataset(folder):
    meta = json.loads((folder / "dataset.json").read_text())
    return meta, pd.read_parquet(folder / "samples.parquet")


# -- --drives -----------------------------------------------------------------------------------


def test_drives_folder_of_cycle_csvs(tmp_path, capsys, csv_folder, collect_file):
    argv = ["collect", "--config", str(collect_file), "--drives", str(csv_folder), "--workers", "1"]
    code, out, err = run_main([*argv, "--out", str(tmp_path / "ds")], capsys)
    assert code == 0, err
    meta, samples = dataset(tmp_path / "ds")
    assert meta["config"]["drives"] == ["seg0", "seg1"]  # every CSV, by file name
    assert set(samples["drive_id"]) == {"seg0", "seg1"}
    assert meta["vehicle"]["name"] == Vehicle.default().params.name
    assert meta["vehicle"]["content_sha256"] == Vehicle.default().content_hash
    assert "from 2 drives with vehicle 'default-p2-compact-hybrid'" in out


def test_route_drives_folder_collects_its_trained_drives_and_says_so(
    tmp_path, capsys, route_folder, collect_file
):
    argv = ["collect", "--config", str(collect_file), "--drives", str(route_folder), "--workers", "1"]
    code, out, err = run_main([*argv, "--out", str(tmp_path / "ds")], capsys)
    assert code == 0, err
    assert f"{route_folder}: route drives: collecting on its 2 trained drives of 3" in out
    meta, samples = dataset(tmp_path / "ds")
    assert meta["config"]["drives"] == ["drive_000", "drive_001"]
    assert set(samples["drive_id"]) == {"drive_000", "drive_001"}


def _made(path, *, folder):
    if folder:
        path.mkdir()
    else:
        path.write_text("time_s,speed_mps\n0,0\n1,1\n")
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda tmp: tmp / "nosuch", "nosuch: not a folder"),
        (lambda tmp: _made(tmp / "empty", folder=True), "empty: no cycle files (*.csv)"),
        (lambda tmp: _made(tmp / "f.csv", folder=False), "f.csv: not a folder"),
    ],
)
def test_bad_drives_folder_is_one_error_line(tmp_path, capsys, collect_file, make, message):
    folder = make(tmp_path)
    argv = ["collect", "--config", str(collect_file), "--drives", str(folder), "--out", str(tmp_path / "ds")]
    code, _, err = run_main(argv, capsys)
    assert code == 2 and message in one_error_line(err)
    assert not (tmp_path / "ds").exists() and not partial_dir(tmp_path / "ds").exists()


def test_a_bad_csv_in_the_folder_is_named(tmp_path, capsys, csv_folder, collect_file):
    (csv_folder / "seg9.csv").write_text("time_s,speed_mps\n0,1\n1,nan\n")
    argv = [
        "collect",
        "--config",
        str(collect_file),
        "--drives",
        str(csv_folder),
        "--out",
        str(tmp_path / "ds"),
    ]
    code, _, err = run_main(argv, capsys)
    assert code == 2 and "seg9.csv" in one_error_line(err)


def test_a_file_without_drives_needs_the_option(tmp_path, capsys, collect_file):
    code, _, err = run_main(["collect", "--config", str(collect_file), "--out", str(tmp_path / "ds")], capsys)
    assert code == 2
    assert one_error_line(err) == f"error: {collect_file}: no drives table (or give --drives DIR)"


def test_force_keeps_the_old_dataset_when_the_drives_are_bad(tmp_path, capsys, collect_file):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "dataset.json").write_text("{}")
    argv = ["collect", "--config", str(collect_file), "--drives", str(tmp_path / "nosuch")]
    code, _, err = run_main([*argv, "--force", "--out", str(tmp_path / "ds")], capsys)
    assert code == 2 and "not a folder" in one_error_line(err)
    assert (tmp_path / "ds" / "dataset.json").exists()


# -- --vehicle ----------------------------------------------------------------------------------


def test_vehicle_reaches_the_nmpc_and_the_demand(tmp_path, capsys, csv_folder, heavy):
    path, vehicle, lambda_file = heavy
    config = tmp_path / "collect.toml"
    config.write_text(COLLECT_TABLE + f'lambda_file = "{lambda_file}"\n')
    common = ["collect", "--config", str(config), "--drives", str(csv_folder), "--workers", "1", "--quiet"]
    code, _, err = run_main([*common, "--out", str(tmp_path / "default")], capsys)
    assert code == 2  # the lambda was made for the heavy vehicle, not the default one
    assert "lambda made for another vehicle" in one_error_line(err)

    code, _, err = run_main([*common, "--vehicle", str(path), "--out", str(tmp_path / "heavy")], capsys)
    assert code == 0, err
    meta, samples = dataset(tmp_path / "heavy")
    assert meta["vehicle"]["name"] == "heavy"
    assert meta["vehicle"]["content_sha256"] == vehicle.content_hash
    assert meta["config"]["vehicle"] == vehicle.content_hash
    assert meta["lambda"] == f"file:{lambda_file}"

    base = collect(
        short_drives(), CollectionConfig(soc0=[0.6], min_samples=1, horizon=HORIZON, seed=1), tmp_path / "b"
    )
    _, default_samples = dataset(tmp_path / "b")
    assert base["vehicle"]["content_sha256"] == Vehicle.default().content_hash
    # the same drives ask more torque of the heavier car; its NMPC plans differently
    merged = samples.merge(default_samples, on=["drive_id", "step"], suffixes=("_heavy", "_default"))
    assert len(merged) > 0.9 * max(len(samples), len(default_samples))
    driving = merged["accel_0_heavy"] > 0.1
    assert (
        merged.loc[driving, "demand_torque_0_heavy"] > merged.loc[driving, "demand_torque_0_default"]
    ).all()
    assert not (merged["u_0_heavy"] == merged["u_0_default"]).all()


def test_the_collection_files_vehicle_key(tmp_path, capsys, csv_folder, heavy):
    path, vehicle, lambda_file = heavy
    config = tmp_path / "collect.toml"
    config.write_text(f'vehicle = "{path}"\n\n' + COLLECT_TABLE + f'lambda_file = "{lambda_file}"\n')
    argv = ["collect", "--config", str(config), "--drives", str(csv_folder), "--workers", "2", "--quiet"]
    code, _, err = run_main([*argv, "--out", str(tmp_path / "ds")], capsys)
    assert code == 0, err
    meta, _ = dataset(tmp_path / "ds")
    assert meta["vehicle"]["content_sha256"] == vehicle.content_hash


def test_unknown_vehicle_is_one_error_line(tmp_path, capsys, csv_folder, collect_file):
    argv = ["collect", "--config", str(collect_file), "--drives", str(csv_folder), "--vehicle", "nosuch"]
    code, _, err = run_main([*argv, "--out", str(tmp_path / "ds")], capsys)
    assert code == 2 and "unknown vehicle 'nosuch'" in one_error_line(err)


def test_a_vehicle_without_its_own_lambda_gets_one_derived_once(tmp_path, monkeypatch, heavy):
    _, vehicle, lambda_file = heavy
    from hevmpc.dp import study
    from hevmpc.policies.equivalence import EquivalenceFactor

    calls = []

    def derived(v):  # the real one runs the DP on the built-in drives (15 s): its own tests
        calls.append(v.content_hash)
        return EquivalenceFactor.from_json(lambda_file)

    monkeypatch.setattr(study, "vehicle_lambda", derived)
    config = CollectionConfig(soc0=[0.55, 0.65], min_samples=1, horizon=HORIZON, seed=1)
    meta = collect(short_drives(), config, tmp_path / "ds", vehicle=vehicle, workers=2)
    assert calls == [vehicle.content_hash]  # once, before the episodes, for every worker
    assert meta["lambda"].startswith("derived for this vehicle")


def test_plan_counts_the_vehicles_demand(heavy):
    _, vehicle, _ = heavy
    config = CollectionConfig(soc0=[0.6], min_samples=10_000, horizon=HORIZON, seed=1)
    drives = short_drives()
    assert len(plan_episodes(drives, config, vehicle)) >= len(plan_episodes(drives, config))
    half_second = [Cycle.from_arrays("fine", [0, 1, 2], [0, 1, 0], sample_time_s=0.5)]
    with pytest.raises(InputError, match=r"drive 'fine' has sample time 0.5 s, the vehicle 'heavy' 1 s"):
        plan_episodes(half_second, config, vehicle)


def test_a_collection_interrupted_with_one_vehicle_does_not_resume_with_another(tmp_path, heavy):
    _, vehicle, lambda_file = heavy
    config = CollectionConfig(soc0=[0.55, 0.65], min_samples=1, horizon=HORIZON, seed=1)

    class Stop(Exception):
        pass

    def stop(index):
        raise Stop

    with pytest.raises(Stop):
        collect(short_drives(), config, tmp_path / "ds", workers=1, on_part=stop)
    assert len(list(partial_dir(tmp_path / "ds").glob("episode-*.parquet"))) == 1
    heavy_config = config.model_copy(update={"lambda_file": str(lambda_file)})
    with pytest.raises(InputError, match="another configuration"):
        collect(short_drives(), heavy_config, tmp_path / "ds", vehicle=vehicle, workers=1)
    meta = collect(short_drives(), config, tmp_path / "ds", workers=1)  # the same vehicle resumes
    assert meta["vehicle"]["content_sha256"] == Vehicle.default().content_hash


def test_run_episode_defaults_to_the_default_vehicle():
    config = CollectionConfig(soc0=[0.6], min_samples=1, horizon=HORIZON, seed=1)
    episode = plan_episodes(short_drives(1), config)[0]
    frame = collect_module.run_episode(episode, config)
    assert len(frame) > 0 and set(frame["drive_id"]) == {"seg0"}
