"""One test per rejection rule of SPEC's drive-cycle files, plus what is accepted."""

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError


def load(tmp_path, text, name="c.csv"):
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8"))
    return Cycle.from_csv(path)


GOOD = "time_s,speed_kph\n0,0\n1,3.6\n2,7.2\n3,0\n"


def test_accepts_kph_and_converts(tmp_path):
    c = load(tmp_path, GOOD)
    assert np.allclose(c.speed_mps, [0, 1, 2, 0])
    assert c.duration_s == 3


def test_accepts_mph_grade_and_bom(tmp_path):
    c = load(tmp_path, "\ufefftime_s,speed_mph,grade_pct\n0,0,1\n1,2.2369362920544,1\n2,0,1\n")
    assert c.speed_mps[1] == pytest.approx(1.0)
    assert np.all(c.grade_pct == 1)


def test_resamples_nonuniform_time(tmp_path):
    c = load(tmp_path, "time_s,speed_mps\n0,0\n0.5,0.5\n2,2\n4,0\n")
    assert c.n_points == 5
    assert c.speed_mps[1] == pytest.approx(1.0)
    assert c.speed_mps[3] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty file"),
        ("time_s,speed_mps\n", "at least two data rows"),
        ("time_s,speed_mps\n0,0\n", "at least two data rows"),
        ("time_s\n0\n1\n", "missing a speed column"),
        ("speed_mps\n0\n1\n", "missing column 'time_s'"),
        ("time_s,speed_mps,temp_c\n0,0,1\n1,1,1\n", r"row 1, column 'temp_c': unknown column"),
        ("time_s,speed_mps,speed_kph\n0,0,0\n1,1,1\n", "more than one speed column"),
        ("time_s,speed_mps\n0,0\n1,fast\n", r"row 3, column 'speed_mps': not a number"),
        ("time_s,speed_mps\n0,0\n1,nan\n", r"row 3, column 'speed_mps': not finite"),
        ("time_s,speed_mps\n0,0\n1,inf\n", r"row 3, column 'speed_mps': not finite"),
        ("time_s,speed_mps\n0,0\n1,-1\n", r"row 3, column 'speed_mps': negative speed"),
        ("time_s,speed_mps\n0,0\n1,1\n1,2\n", r"row 4, column 'time_s': time not strictly increasing"),
        ("time_s,speed_mps\n0,0\n2,1\n1,2\n", r"row 4, column 'time_s': time not strictly increasing"),
        ("time_s,speed_mps\n0,70\n1,71\n", r"row 3, column 'speed_mps': speed 71 m/s above 70"),
        ("time_s,speed_mps\n0,0\n1,6\n", r"row 3, column 'speed_mps': acceleration 6 m/s\^2 beyond 5"),
        ("time_s,speed_mps\n0,10\n1,4\n", r"row 3, column 'speed_mps': acceleration -6 m/s\^2"),
        ("time_s,speed_mps\n0,0\n1,1,3\n", r"row 3: 3 cells, expected 2"),
    ],
)
def test_rejections_name_file_row_column(tmp_path, text, match):
    with pytest.raises(InputError, match=match) as info:
        load(tmp_path, text)
    message = str(info.value)
    assert message.startswith(str(tmp_path / "c.csv"))
    assert "\n" not in message


def test_kph_file_read_as_mps_is_caught(tmp_path):
    with pytest.raises(InputError, match="wrong unit"):
        load(tmp_path, "time_s,speed_mps\n0,0\n20,90\n40,100\n")


def test_roundtrip_csv(tmp_path):
    c = load(tmp_path, GOOD)
    out = tmp_path / "out.csv"
    c.to_csv(out)
    d = Cycle.from_csv(out)
    assert np.array_equal(c.speed_mps, d.speed_mps)
    assert np.array_equal(c.grade_pct, d.grade_pct)


def test_distance_is_trapezoidal():
    c = Cycle.from_arrays("t", [0, 1, 2], [0, 2, 0])
    assert c.distance_km == pytest.approx(0.002)
    assert c.stops == 1
