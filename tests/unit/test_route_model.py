"""The route file format: the shipped route, and one test per validation rule (no SUMO needed)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from hevmpc.cycles.route import DEFAULT_ROUTE, Route, load_route
from hevmpc.cycles.route.model import MAX_ROUTE_M
from hevmpc.errors import InputError

SHORT_ROUTE = """
name = "test-route"

[[segments]]
length_m = 400.0
speed_limit_kph = 50.0
lanes = 2
signal = { cycle_s = 90.0, green_split = 0.5, offset_s = 10.0 }

[[segments]]
length_m = 600.0
speed_limit_kph = 60.0
lanes = 2
grade_pct = 1.0

[[segments]]
length_m = 500.0
speed_limit_kph = 50.0
lanes = 1
"""


def _data() -> dict:
    return tomllib.loads(SHORT_ROUTE)


def _write(tmp_path: Path, data: dict, suffix: str = ".json") -> Path:
    path = tmp_path / f"route{suffix}"
    path.write_text(json.dumps(data))
    return path


def _error(tmp_path: Path, data: dict) -> str:
    with pytest.raises(InputError) as info:
        load_route(_write(tmp_path, data))
    return str(info.value)


def test_default_route_is_the_papers_stand_in() -> None:
    route = load_route(DEFAULT_ROUTE)
    assert route.length_m == pytest.approx(9600.0, rel=0.01)
    assert 15 <= route.n_signals <= 25
    limits = {s.speed_limit_kph for s in route.segments}
    assert {50.0, 60.0} <= limits
    assert max(limits) > 60.0  # the faster stretch
    assert all(abs(s.grade_pct) <= 3.0 for s in route.segments)


def test_toml_and_json_give_the_same_route(tmp_path: Path) -> None:
    toml_path = tmp_path / "route.toml"
    toml_path.write_text(SHORT_ROUTE)
    from_toml = load_route(toml_path)
    from_json = load_route(_write(tmp_path, _data()))
    assert from_toml == from_json
    assert from_toml.length_m == 1500.0
    assert from_toml.signal_positions_m == [400.0]


def test_to_toml_round_trips(tmp_path: Path) -> None:
    route = load_route(DEFAULT_ROUTE)
    path = tmp_path / "copy.toml"
    path.write_text(route.to_toml())
    assert load_route(path) == route


def test_route_is_frozen() -> None:
    route = load_route(DEFAULT_ROUTE)
    with pytest.raises(ValueError):
        route.name = "other"  # type: ignore[misc]
    assert isinstance(route, Route)


def test_grade_and_limit_by_distance() -> None:
    route = Route.model_validate(_data())
    assert list(route.grade_at([0.0, 399.0, 400.0, 999.0, 1499.0, 2000.0])) == [0, 0, 1, 1, 0, 0]
    assert list(route.speed_limit_at([0.0, 500.0, 1200.0])) == [50, 60, 50]


def test_unknown_key_is_named(tmp_path: Path) -> None:
    data = _data()
    data["segments"][1]["speed_kph"] = 50
    assert "segments[1].speed_kph: unknown key" in _error(tmp_path, data)


def test_unknown_top_level_key(tmp_path: Path) -> None:
    data = _data() | {"lenght_m": 3}
    assert "lenght_m: unknown key" in _error(tmp_path, data)


def test_missing_key_is_named(tmp_path: Path) -> None:
    data = _data()
    del data["segments"][2]["lanes"]
    assert "segments[2].lanes: missing key" in _error(tmp_path, data)


def test_segment_too_short(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["length_m"] = 5.0
    assert "segments[0].length_m" in _error(tmp_path, data)


def test_speed_limit_out_of_range(tmp_path: Path) -> None:
    data = _data()
    data["segments"][1]["speed_limit_kph"] = 200.0
    assert "segments[1].speed_limit_kph" in _error(tmp_path, data)


def test_lanes_must_be_a_positive_integer(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["lanes"] = 0
    assert "segments[0].lanes" in _error(tmp_path, data)
    data["segments"][0]["lanes"] = 1.5
    assert "segments[0].lanes" in _error(tmp_path, data)


def test_grade_out_of_range(tmp_path: Path) -> None:
    data = _data()
    data["segments"][1]["grade_pct"] = -30.0
    assert "segments[1].grade_pct" in _error(tmp_path, data)


def test_cycle_time_out_of_range(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["signal"]["cycle_s"] = 600.0
    assert "segments[0].signal.cycle_s" in _error(tmp_path, data)


def test_green_split_within_zero_and_one(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["signal"]["green_split"] = 1.0
    assert "segments[0].signal.green_split" in _error(tmp_path, data)


def test_offset_below_cycle_time(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["signal"]["offset_s"] = 90.0
    message = _error(tmp_path, data)
    assert "segments[0].signal" in message and "offset_s" in message


def test_route_green_too_short(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["signal"]["green_split"] = 0.05
    message = _error(tmp_path, data)
    assert "segments[0].signal" in message and "green for the route" in message


def test_cross_green_too_short(tmp_path: Path) -> None:
    data = _data()
    data["segments"][0]["signal"]["green_split"] = 0.95
    message = _error(tmp_path, data)
    assert "segments[0].signal" in message and "cross street" in message


def test_no_signal_at_the_end_of_the_route(tmp_path: Path) -> None:
    data = _data()
    data["segments"][2]["signal"] = {"cycle_s": 90.0, "green_split": 0.5}
    assert "segments[2].signal" in _error(tmp_path, data)


def test_route_needs_a_segment(tmp_path: Path) -> None:
    data = _data() | {"segments": []}
    assert "segments" in _error(tmp_path, data)


def test_route_too_long(tmp_path: Path) -> None:
    data = _data()
    data["segments"] = [{"length_m": 9000.0, "speed_limit_kph": 50.0, "lanes": 1}] * 6
    assert f"longer than {MAX_ROUTE_M / 1000:g} km" in _error(tmp_path, data)


def test_traffic_share_within_zero_and_one(tmp_path: Path) -> None:
    data = _data() | {"traffic": {"through_share": 1.5}}
    assert "traffic.through_share" in _error(tmp_path, data)


def test_name_must_not_be_empty(tmp_path: Path) -> None:
    data = _data() | {"name": ""}
    assert "name" in _error(tmp_path, data)


def test_bad_toml_syntax(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("name = \n")
    with pytest.raises(InputError, match=r"bad\.toml: not valid TOML"):
        load_route(path)


def test_bad_json_syntax(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{"name": "x",\n "segments": [}')
    with pytest.raises(InputError, match=r"bad.json: not valid JSON \(line 2"):
        load_route(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such route file"):
        load_route(tmp_path / "absent.toml")


def test_unsupported_suffix(tmp_path: Path) -> None:
    path = tmp_path / "route.yaml"
    path.write_text("name: x\n")
    with pytest.raises(InputError, match=r"expected the name 'default' or a \.toml or \.json"):
        load_route(path)
