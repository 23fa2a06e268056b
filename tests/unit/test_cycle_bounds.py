"""The drive-cycle limits beyond SPEC's list: time gap, duration, grade and sample time.

One test per refusal, each naming the file (or the array's name), the row and the column, as the
rejections of ``test_cycle_csv.py`` do; the limits themselves are accepted.
"""

import re

import numpy as np
import pytest

from hevmpc.cli import main
from hevmpc.cycles.cycle import (
    MAX_DURATION_S,
    MAX_TIME_GAP_S,
    MIN_SAMPLE_TIME_S,
    Cycle,
)
from hevmpc.errors import InputError


def load(tmp_path, text, name="c.csv"):
    path = tmp_path / name
    path.write_text(text)
    return Cycle.from_csv(path)


def refused(tmp_path, text, match):
    with pytest.raises(InputError, match=match) as info:
        load(tmp_path, text)
    message = str(info.value)
    assert message.startswith(str(tmp_path / "c.csv"))
    assert "\n" not in message
    return message


def test_two_million_second_gap_is_refused_before_resampling(tmp_path):
    # the file: 4 rows that would have become 2 million samples (3.6 GB)
    refused(
        tmp_path,
        "time_s,speed_mps\n0,0\n1,0\n2000001,0\n2000002,0\n",
        r"row 4, column 'time_s': 2e\+06 s after the previous row, more than 120 s",
    )


def test_gap_just_above_the_limit_is_refused(tmp_path):
    refused(tmp_path, "time_s,speed_mps\n0,0\n120.5,0\n", r"row 3, column 'time_s': 120\.5 s after")


def test_gap_at_the_limit_is_accepted(tmp_path):
    c = load(tmp_path, "time_s,speed_mps\n0,0\n120,0\n121,1\n")
    assert c.n_points == 122


def test_nedc_written_as_its_corner_points_is_accepted(tmp_path):
    from hevmpc.cycles.standard import nedc_breakpoints

    t, v = nedc_breakpoints()
    lines = ["time_s,speed_kph", *(f"{a:g},{b:g}" for a, b in zip(t, v, strict=True))]
    c = load(tmp_path, "\n".join(lines) + "\n")
    assert c.duration_s == 1180


def test_trace_longer_than_a_day_is_refused(tmp_path):
    step = 100
    times = np.arange(0, MAX_DURATION_S + 2 * step, step)
    text = "time_s,speed_mps\n" + "".join(f"{t:g},0\n" for t in times)
    first_beyond = int(np.flatnonzero(times > MAX_DURATION_S)[0]) + 2  # header is row 1
    refused(
        tmp_path,
        text,
        rf"row {first_beyond}, column 'time_s': 86500 s after the first row, longer than 86400 s",
    )


def test_trace_of_a_day_is_accepted(tmp_path):
    times = np.arange(0, MAX_DURATION_S + 1, MAX_TIME_GAP_S)
    c = load(tmp_path, "time_s,speed_mps\n" + "".join(f"{t:g},0\n" for t in times))
    assert c.duration_s == MAX_DURATION_S


def test_duration_counts_from_the_first_row(tmp_path):
    # a trace may start late: only its length is bounded
    start = 10 * MAX_DURATION_S
    c = load(tmp_path, f"time_s,speed_mps\n{start:g},0\n{start + 1:g},1\n")
    assert c.duration_s == 1


def test_4500_percent_grade_is_refused(tmp_path):
    refused(
        tmp_path,
        "time_s,speed_mps,grade_pct\n0,0,0\n1,1,4500\n2,0,0\n",
        r"row 3, column 'grade_pct': grade 4500 % beyond \+-40 %",
    )


def test_steep_downhill_grade_is_refused(tmp_path):
    refused(
        tmp_path, "time_s,speed_mps,grade_pct\n0,0,-41\n1,1,0\n", r"row 2, column 'grade_pct': grade -41 %"
    )


def test_steepest_public_street_is_accepted(tmp_path):
    # Baldwin Street, Dunedin: 34.8 %; the limit itself too
    c = load(tmp_path, "time_s,speed_mps,grade_pct\n0,0,34.8\n1,1,40\n2,0,-40\n")
    assert np.allclose(c.grade_pct, [34.8, 40, -40])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"time_s": [0, 1, 1000], "speed_mps": [0, 0, 0]}, r"arr: row 4, column 'time_s': 999 s after"),
        (
            {"time_s": [0, 100, 200], "speed_mps": [0, 0, 0], "grade_pct": [0, 0, 50]},
            r"arr: row 4, column 'grade_pct': grade 50 %",
        ),
        (
            {"time_s": np.arange(0, MAX_DURATION_S + 101, 100), "speed_mps": np.zeros(866)},
            r"arr: row 867, column 'time_s': 86500 s after the first row",
        ),
    ],
)
def test_from_arrays_applies_the_same_limits(kwargs, match):
    with pytest.raises(InputError, match=match):
        Cycle.from_arrays("arr", **kwargs)


@pytest.mark.parametrize("sample_time_s", [0.0, -1.0, 0.001, float("nan")])
def test_sample_time_below_the_minimum_is_refused(sample_time_s):
    with pytest.raises(InputError, match=r"arr: sample time must be at least 0\.01 s"):
        Cycle.from_arrays("arr", [0, 1, 2], [0, 1, 0], sample_time_s=sample_time_s)


def test_sample_time_at_the_minimum_is_accepted():
    c = Cycle.from_arrays("arr", [0, 1], [0, 1], sample_time_s=MIN_SAMPLE_TIME_S)
    assert c.n_points == 101


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("time_s,speed_mps\n0,0\n1,0\n2000001,0\n2000002,0\n", r"c\.csv: row 4, column 'time_s': 2e\+06 s"),
        ("time_s,speed_mps,grade_pct\n0,0,0\n1,1,4500\n2,0,0\n", r"c\.csv: row 3, column 'grade_pct'"),
    ],
)
def test_cli_refuses_with_one_error_line_and_writes_nothing(tmp_path, capsys, text, match):
    (tmp_path / "c.csv").write_text(text)
    out = tmp_path / "r"
    argv = ["simulate", "--cycle", str(tmp_path / "c.csv"), "--strategy", "rule", "--out", str(out)]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert re.search(match, lines[0]), lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.csv"]


def test_a_file_shorter_than_one_sample_time_is_named(tmp_path):
    """Found by the random-input property test: the message named the cycle, not its file."""
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.errors import InputError

    path = tmp_path / "short.csv"
    path.write_text("time_s,speed_mps\n0,0\n1,0\n2,0\n")
    with pytest.raises(InputError, match=r"short\.csv: shorter than one sample time \(10\.0 s\)") as err:
        Cycle.from_csv(path, sample_time_s=10.0)
    assert str(err.value).startswith(str(path))
