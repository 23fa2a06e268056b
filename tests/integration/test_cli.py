"""The command line as a user meets it: exit codes, one-line errors, nothing written on failure."""

import json
import subprocess
import sys

import pytest

from hevmpc import __version__


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "hevmpc.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_version():
    r = run("--version")
    assert r.returncode == 0 and __version__ in r.stdout


def test_cycles_list_json():
    r = run("cycles", "list", "--json", "--no-route")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    names = {row["name"] for row in rows}
    assert {"udds", "hwfet", "wltc3", "nedc"} <= names
    for row in rows:
        assert {"name", "duration_s", "distance_km", "source"} <= set(row)


def test_cycles_export_roundtrip(tmp_path):
    out = tmp_path / "udds.csv"
    assert run("cycles", "export", "udds", "--out", str(out)).returncode == 0
    r = run("simulate", "--cycle", str(out), "--strategy", "rule", "--out", str(tmp_path / "r"))
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["steps"] == 1369
    again = run("cycles", "export", "udds", "--out", str(out))
    assert again.returncode == 2 and again.stderr.startswith("error:")


def test_simulate_writes_trace_and_summary(tmp_path):
    out = tmp_path / "r"
    r = run("simulate", "--cycle", "nedc", "--strategy", "ecms", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert (out / "trace.csv").exists() and (out / "summary.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["r"]  # no temporary folders left


def error_line(r):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    return lines[0]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--cycle", "nosuch", "--strategy", "rule"], "unknown cycle"),
        (["--cycle", "udds", "--strategy", "magic"], "unknown strategy"),
        (["--cycle", "udds", "--strategy", "rule", "--soc0", "0.95"], "outside the SOC bounds"),
        (["--cycle", "udds", "--strategy", "rule", "--vehicle", "missing.toml"], "cannot read vehicle file"),
        (
            ["--cycle", "udds", "--strategy", "ecms", "--policy", "p"],
            "--policy does not apply to --strategy ecms",
        ),
        (["--cycle", "udds", "--strategy", "ecms", "--lambda", "l.json"], "--lambda does not apply"),
        (["--cycle", "udds", "--strategy", "nmpc", "--horizon", "0"], "--horizon 0: must be at least 1"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, args, match):
    out = tmp_path / "r"
    line = error_line(run("simulate", *args, "--out", str(out)))
    assert match in line
    assert list(tmp_path.iterdir()) == []


def test_bad_cycle_file_names_row_and_column(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_mps\n0,0\n1,x\n")
    line = error_line(
        run("simulate", "--cycle", str(bad), "--strategy", "rule", "--out", str(tmp_path / "r"))
    )
    assert "bad.csv: row 3, column 'speed_mps'" in line
    assert not (tmp_path / "r").exists()


def test_existing_output_refused_then_replaced_with_force(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "old.txt").write_text("x")
    error_line(run("simulate", "--cycle", "nedc", "--strategy", "rule", "--out", str(out)))
    assert (out / "old.txt").exists()
    r = run("simulate", "--cycle", "nedc", "--strategy", "rule", "--out", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "old.txt").exists() and (out / "summary.json").exists()


def test_usage_error_exits_2():
    r = run("simulate", "--strategy", "rule")
    assert r.returncode == 2


def test_vehicle_fit_reports_quality():
    r = run("vehicle", "fit", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["quality"]["fuel_rate_gps"]["r2"] > 0.99


def test_vehicle_list_and_vehicle_by_name(tmp_path):
    r = run("vehicle", "list")
    assert r.returncode == 0 and r.stdout.split()[0] == "paper"
    out = tmp_path / "r"
    assert (
        run(
            "simulate", "--cycle", "udds", "--strategy", "rule", "--vehicle", "paper", "--out", str(out)
        ).returncode
        == 0
    )
    line = error_line(
        run(
            "simulate",
            "--cycle",
            "udds",
            "--strategy",
            "rule",
            "--vehicle",
            "warp",
            "--out",
            str(tmp_path / "w"),
        )
    )
    assert "unknown vehicle 'warp'" in line


def test_nmpc_on_a_changed_vehicle_derives_its_own_lambda(tmp_path, monkeypatch, capsys):
    """The packaged lambda is the default vehicle's: simulate derives one for another vehicle
    (on stand-in drives here) and says so; --force takes the default one instead."""
    import json
    import re
    from importlib import resources

    from tests.conftest import urban_cycle

    from hevmpc.cli import main
    from hevmpc.cycles.route import builtin

    text = resources.files("hevmpc.vehicle").joinpath("default_vehicle.toml").read_text()
    heavier = tmp_path / "heavier.toml"
    heavier.write_text(re.sub(r"(?m)^mass_kg = ([0-9.]+)", lambda m: f"mass_kg = {1.1 * float(m[1])}", text))
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(builtin, "builtin_trained_drives", lambda: [urban_cycle(225, 14.0, "a")])
    csv = tmp_path / "c.csv"
    csv.write_text(urban_cycle(150, 12.0, "c").to_csv_text())
    args = [
        "simulate",
        "--cycle",
        str(csv),
        "--strategy",
        "nmpc",
        "--vehicle",
        str(heavier),
        "--horizon",
        "3",
    ]
    with pytest.raises(SystemExit) as done:
        main([*args, "--out", str(tmp_path / "own")])
    assert done.value.code in (0, None)
    assert "lambda derived for this vehicle" in capsys.readouterr().out
    own = json.loads((tmp_path / "own" / "summary.json").read_text())["policy"]
    assert own["lambda_origin"] == "given"
    from hevmpc.vehicle.vehicle import Vehicle

    assert own["lambda"]["source"]["vehicle_sha256"] == Vehicle.from_file(heavier).content_hash
    with pytest.raises(SystemExit) as done:
        main([*args, "--force", "--out", str(tmp_path / "forced")])
    assert done.value.code in (0, None)
    forced = json.loads((tmp_path / "forced" / "summary.json").read_text())["policy"]
    assert forced["lambda_origin"] == "default_lambda.json" and forced["lambda"] != own["lambda"]
