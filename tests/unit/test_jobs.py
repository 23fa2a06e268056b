"""hevmpc.jobs, the runner of the sweep and of the study's evaluation: the same rows in job order
on one worker and on several, the parent alone writes, a parts folder resumes."""

import json
import os
import sys

import pytest

from hevmpc.cli import main
from hevmpc.errors import InputError
from hevmpc.jobs import part_path, run_jobs


def square(job):
    return {"job": job, "square": job * job, "pid": os.getpid()}


def keep_in_parent(index, result):
    assert os.getpid() == PARENT  # only the parent writes
    return {"index": index, "job": result["job"], "square": result["square"]}


PARENT = os.getpid()
JOBS = [3, 1, 4, 1, 5, 9, 2, 6]


def test_one_worker_and_two_give_the_same_rows_in_job_order():
    serial = run_jobs(square, JOBS, keep=keep_in_parent)
    assert serial == [{"index": i, "job": j, "square": j * j} for i, j in enumerate(JOBS)]
    parallel = run_jobs(square, JOBS, keep=keep_in_parent, workers=2, order=lambda job: -job)
    assert parallel == serial


def test_a_parts_folder_resumes_without_lost_or_doubled_rows(tmp_path):
    parts = tmp_path / "parts"

    class Stop(Exception):
        pass

    def stop_after_three(index, rows):
        if len(rows) == 3:
            raise Stop

    with pytest.raises(Stop):
        run_jobs(square, JOBS, keep=keep_in_parent, parts=parts, on_part=stop_after_three)
    kept = sorted(p.name for p in parts.iterdir())
    assert kept == [part_path(parts, i).name for i in range(3)]
    (parts / ".job-00003.json.tmp-1").write_text("{")  # what a kill -9 may leave half-written
    ran = []

    def keep_and_count(index, result):
        ran.append(index)
        return keep_in_parent(index, result)

    rows = run_jobs(square, JOBS, keep=keep_and_count, parts=parts, workers=2)
    assert sorted(ran) == list(range(3, len(JOBS)))  # only the missing jobs ran
    assert rows == run_jobs(square, JOBS, keep=keep_in_parent)
    assert sorted(p.name for p in parts.iterdir()) == [part_path(parts, i).name for i in range(len(JOBS))]
    assert json.loads(part_path(parts, 5).read_text()) == rows[5]
    # all done: nothing runs again
    assert run_jobs(square, JOBS, keep=keep_and_count, parts=parts) == rows
    assert len(ran) == len(JOBS) - 3


def test_workers_below_one_are_refused():
    with pytest.raises(InputError, match="at least 1"):
        run_jobs(square, JOBS, keep=keep_in_parent, workers=0)


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--workers", "0"], "--workers 0: must be at least 1"),
        (["--scheduler", "tcp://127.0.0.1:1"], "hevmpc[cluster]"),
    ],
)
def test_run_refuses_bad_workers_and_a_missing_dask_before_any_work(
    tmp_path, capsys, monkeypatch, option, message
):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as without the extra
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--quick", *option, "--out", str(out)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not out.exists()
