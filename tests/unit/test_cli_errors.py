"""Every exit-2 path is one ``error:`` line; outputs land in missing folders with the umask's mode;
help shows flags as flags."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from hevmpc.cli import main
from hevmpc.errors import InputError
from hevmpc.outputs import atomic_output_dir, temporary_dir


def run_main(argv, capsys):
    with pytest.raises(SystemExit) as done:
        main(argv)
    captured = capsys.readouterr()
    return done.value.code, captured.out, captured.err


def one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["simulate", "--cycle", "udds", "--out", "r"], "hevmpc simulate: Missing option '--strategy'"),
        (["simulat", "--cycle", "udds"], "No such command 'simulat'"),
        (["simulate", "--bogus", "1"], "hevmpc simulate: No such option: --bogus"),
        (["cycles", "export", "--out", "x.csv"], "hevmpc cycles export: Missing argument"),
        (["cycles", "list", "extra"], "Got unexpected extra argument"),
        (
            ["simulate", "--cycle", "udds", "--strategy", "rule", "--out", "r", "--soc0", "abc"],
            "Invalid value for '--soc0'",
        ),
        (["dp", "--cycle", "udds", "--out", "r", "--soc-points", "many"], "Invalid value for '--soc-points'"),
    ],
)
def test_usage_errors_are_one_line(tmp_path, capsys, monkeypatch, argv, match):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_main(argv, capsys)
    assert code == 2
    assert match in one_error_line(err)
    assert out == "" and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["--help"], [], ["cycles"], ["simulate", "--help"]])
def test_help_and_no_arguments_show_help(capsys, argv):
    code, out, err = run_main(argv, capsys)
    assert code == 0 and "Usage: hevmpc" in out and err == ""


def test_version_exits_0(capsys):
    code, out, _ = run_main(["--version"], capsys)
    assert code == 0 and out.startswith("hevmpc ")


def test_cycles_export_creates_missing_folders(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "udds.csv"
    code, _, err = run_main(["cycles", "export", "udds", "--out", str(out)], capsys)
    assert code == 0, err
    assert out.read_text().startswith("time_s,speed_mps,grade_pct\n")
    assert sorted(p.name for p in out.parent.iterdir()) == ["udds.csv"]  # no temporary file left


@pytest.mark.parametrize(
    ("make", "target", "match"),
    [
        (lambda t: (t / "d").mkdir(), "d", "is a folder"),
        (lambda t: (t / "f").write_text("x"), "f/x.csv", "exists and is not a folder"),
        (lambda t: (t / "x.csv").write_text("x"), "x.csv", "exists (use --force"),
    ],
)
def test_cycles_export_bad_target_is_one_line(tmp_path, capsys, make, target, match):
    make(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    code, _, err = run_main(["cycles", "export", "udds", "--out", str(tmp_path / target)], capsys)
    assert code == 2 and match in one_error_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_unknown_cycle_creates_no_folder(tmp_path, capsys):
    code, _, err = run_main(["cycles", "export", "nosuch", "--out", str(tmp_path / "a" / "x.csv")], capsys)
    assert code == 2 and "unknown cycle" in one_error_line(err)
    assert list(tmp_path.iterdir()) == []


def test_simulate_creates_missing_parents_with_the_umask(tmp_path, capsys):
    out = tmp_path / "runs" / "rule-nedc"
    previous = os.umask(0o027)
    try:
        code, _, err = run_main(
            ["simulate", "--cycle", "nedc", "--strategy", "rule", "--out", str(out), "--quiet"], capsys
        )
    finally:
        os.umask(previous)
    assert code == 0, err
    assert (out / "summary.json").exists()
    assert out.stat().st_mode & 0o777 == 0o750  # not tempfile.mkdtemp's 0o700
    assert sorted(p.name for p in out.parent.iterdir()) == ["rule-nedc"]


def test_failed_work_removes_the_parents_it_created(tmp_path):
    out = tmp_path / "a" / "b" / "r"
    with pytest.raises(RuntimeError), atomic_output_dir(out) as tmp:
        (tmp / "half.txt").write_text("x")
        raise RuntimeError("failed")
    assert list(tmp_path.iterdir()) == []


def test_an_output_below_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with (
        pytest.raises(InputError, match="exists and is not a folder"),
        atomic_output_dir(tmp_path / "f" / "r"),
    ):
        pass


def test_leftovers_of_a_killed_run_are_removed(tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    pid = int(dead.stdout)
    host = socket.gethostname()
    stale = tmp_path / f".r.tmp-{host}-{pid}-0123abcd"
    stale.mkdir()
    live = temporary_dir(tmp_path, ".r.tmp-")  # this process's: kept
    foreign = tmp_path / ".r.tmp-otherhost-1-0123abcd"  # another host's: not ours to judge
    foreign.mkdir()
    with atomic_output_dir(tmp_path / "r") as tmp:
        (tmp / "x").write_text("x")
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["r", live.name, foreign.name])


@pytest.mark.parametrize("command", [["collect"], ["dp"], ["simulate"], ["cycles", "list"], []])
def test_help_shows_flags_without_a_value_type(capsys, monkeypatch, command):
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = run_main([*command, "--help"], capsys)
    assert code == 0
    assert "<bool>" not in out
    assert "--help " in out


def test_collect_help_names_the_tables(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    _, out, _ = run_main(["collect", "--help"], capsys)
    line = next(x for x in out.splitlines() if "--config" in x)
    assert "drives" in line and "collect" in line, line


def test_cycles_export_force_is_about_a_file(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    _, out, _ = run_main(["cycles", "export", "--help"], capsys)
    line = next(x for x in out.splitlines() if "--force" in x)
    assert "file" in line and "folder" not in line, line
