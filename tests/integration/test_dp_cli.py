"""``hevmpc dp`` as a user meets it: the files of SPEC, exit codes, nothing written on failure."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies.equivalence import EquivalenceFactor

GRID = ("--soc-points", "101", "--split-points", "21")


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "hevmpc.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def short_csv(tmp_path_factory):
    c = standard_cycle("udds")
    path = tmp_path_factory.mktemp("cycles") / "udds_200s.csv"
    Cycle.from_arrays("udds_200s", c.time_s[:201], c.speed_mps[:201]).to_csv(path)
    return path


@pytest.fixture(scope="module")
def dp_out(short_csv, tmp_path_factory):
    out = tmp_path_factory.mktemp("dp") / "out"
    r = run("dp", "--cycle", str(short_csv), "--soc0", "0.62", *GRID, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out, r


def test_writes_the_files_of_spec(dp_out):
    out, r = dp_out
    names = {p.name for p in out.iterdir()}
    expected = {"summary.json", "trace.csv", "lambda.json", "lambda_fits.json", "costtogo.npz"}
    assert expected | {"costtogo.png", "lambda.png"} <= names
    assert [p.name for p in out.parent.iterdir()] == ["out"]  # no temporary folders left
    assert "dp on udds_200s" in r.stdout


def test_summary_has_the_simulate_keys_and_the_dp_keys(dp_out, short_csv, tmp_path):
    out, _ = dp_out
    s = json.loads((out / "summary.json").read_text())
    sim = tmp_path / "rule"
    assert run("simulate", "--cycle", str(short_csv), "--strategy", "rule", "--out", str(sim)).returncode == 0
    assert set(json.loads((sim / "summary.json").read_text())) <= set(s)
    assert s["strategy"] == "dp" and s["soc_initial"] == 0.62
    assert (s["dp_soc_points"], s["dp_split_points"], s["dp_final_soc_method"]) == (101, 21, "penalty")
    assert s["fuel_kg"] == pytest.approx(s["dp_fuel_kg"], rel=1e-12)
    assert s["constraint_violations"] == 0


def test_lambda_json_and_cost_to_go(dp_out):
    out, _ = dp_out
    f = EquivalenceFactor.from_json(out / "lambda.json")
    assert f.form == "quadratic_linear" and f.soc_ref == 0.62 and f.lambda0 < 0
    assert f.source["method"] == "costate" and f.ka == 0.0 and f.kb > 0
    fits = json.loads((out / "lambda_fits.json").read_text())
    assert set(fits["fits"]) == {"quadratic", "quadratic_linear"}
    for form in ("quadratic", "quadratic_linear"):  # the averaged-profile fits, each in its own file
        fit = EquivalenceFactor.from_json(out / f"lambda_{form}.json")
        assert fits["fits"][form]["residual_rms"] == pytest.approx(fit.residual_rms)
    with np.load(out / "costtogo.npz") as z:
        assert z["cost_to_go_g"].shape == (201, 101)
        assert z["soc_grid"].shape == (101,) and z["time_s"].shape == (201,)
        assert z["time_s"][-1] == 200.0


def test_bad_input_exits_2_and_writes_nothing(short_csv, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_mps\n0,0\n1,abc\n")
    for args in (
        ("--cycle", str(short_csv), "--soc0", "0.95"),
        ("--cycle", str(bad)),
        ("--cycle", str(short_csv), "--model", "maps"),
    ):
        out = tmp_path / "never"
        r = run("dp", *args, *GRID, "--out", str(out))
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.startswith("error:") and len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()
    assert {p.name for p in tmp_path.iterdir()} == {"bad.csv"}


def test_existing_out_refused_or_replaced(dp_out, short_csv, tmp_path):
    out = tmp_path / "again"
    out.mkdir()
    (out / "old.txt").write_text("old")
    r = run("dp", "--cycle", str(short_csv), *GRID, "--out", str(out))
    assert r.returncode == 2 and "exists" in r.stderr
    r = run(
        "dp", "--cycle", str(short_csv), *GRID, "--final-soc", "hard", "--force", "--quiet", "--out", str(out)
    )
    assert r.returncode == 0, r.stderr
    assert not (out / "old.txt").exists() and r.stdout == ""
    s = json.loads((out / "summary.json").read_text())
    assert s["dp_final_soc_method"] == "hard" and s["soc_final"] >= 0.6 - 1e-9


def test_simulate_strategy_dp(short_csv, tmp_path):
    out = tmp_path / "sim"
    r = run("simulate", "--cycle", str(short_csv), "--strategy", "dp", "--out", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["strategy"] == "dp" and s["constraint_violations"] == 0
