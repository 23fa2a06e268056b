"""One test per refusal of a vehicle file: one line naming the file, the key and the value.

Each case edits one figure of the default vehicle into a physically impossible one. The default
vehicle itself loads with every number as written.
"""

import math
import re
import tomllib
from pathlib import Path

import pytest

from hevmpc.cli import main
from hevmpc.errors import InputError
from hevmpc.vehicle.params import load_vehicle

DEFAULT = Path(__file__).parents[2] / "src/hevmpc/vehicle/default_vehicle.toml"
TEXT = DEFAULT.read_text()
FUEL_ROW_0 = "[170, 170, 170, 165, 155, 145, 130, 145, 150, 190, 210, 210],"
EFFICIENCY_ROW_0 = (
    "[54.17, 56.09, 59.74, 62.16, 64.71, 64.88, 66.49, 68.30, 63.07, 63.07, "
    "87.76, 84.71, 79.49, 78.10, 76.56, 75.09, 73.90, 71.33, 63.88, 59.75],"
)
ENGINE_MAX_TORQUE = (
    "max_torque_nm = [112.32, 134.16, 146.64, 158.34, 165.36, 162.24, 159.12, 159.9, 165.36, 164.58, "
    "160.68, 151.32]"
)
MOTOR_TORQUES = (
    "map_torque_nm = [-212.4, -188.8, -165.2, -141.6, -118.0, -94.4, -70.8, -47.2, -23.6, 0.0, "
    "23.6, 47.2, 94.4, 118.0, 141.6, 165.2, 188.8, 212.4, 256.7, 274.4]"
)


def write(tmp_path, text, name="v.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def edited(old, new):
    """The default file with the first ``old`` replaced by ``new``."""
    assert old in TEXT, old
    return TEXT.replace(old, new, 1)


def refusal(tmp_path, text):
    """The one-line message of the InputError a vehicle file raises."""
    path = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        load_vehicle(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert "\n" not in message
    return message


def test_default_vehicle_reaches_the_model_unchanged():
    written = tomllib.loads(TEXT)
    assert load_vehicle().model_dump(mode="json") == written
    assert load_vehicle(DEFAULT).model_dump(mode="json") == written


CASES = [
    # chassis
    ("mass_kg = 1500.0", "mass_kg = 0.0", r"chassis\.mass_kg: must be positive, got 0\.0"),
    ("mass_kg = 1500.0", "mass_kg = -1500.0", r"chassis\.mass_kg: must be positive, got -1500\.0"),
    ("mass_kg = 1500.0", "mass_kg = nan", r"chassis\.mass_kg: must be a finite number, got nan"),
    ("mass_kg = 1500.0", "mass_kg = inf", r"chassis\.mass_kg: must be a finite number, got inf"),
    ("mass_kg = 1500.0", 'mass_kg = "1500"', r"chassis\.mass_kg: Input should be a valid number"),
    ("mass_kg = 1500.0", "mass_kg = true", r"chassis\.mass_kg: Input should be a valid number"),
    (
        "rotating_mass_factor = 1.05",
        "rotating_mass_factor = 0.9",
        r"chassis\.rotating_mass_factor: must be at least 1, got 0\.9",
    ),
    (
        "drag_coefficient = 0.24",
        "drag_coefficient = -0.24",
        r"chassis\.drag_coefficient: must be non-negative, got -0\.24",
    ),
    ("frontal_area_m2 = 2.2", "frontal_area_m2 = 0", r"chassis\.frontal_area_m2: must be positive, got 0"),
    (
        "rolling_resistance_coefficient = 0.009",
        "rolling_resistance_coefficient = -0.009",
        r"chassis\.rolling_resistance_coefficient: must be non-negative, got -0\.009",
    ),
    ("wheel_radius_m = 0.3175", "wheel_radius_m = -0.3", r"chassis\.wheel_radius_m: must be positive"),
    ("air_density_kgpm3 = 1.2", "air_density_kgpm3 = 0.0", r"chassis\.air_density_kgpm3: must be positive"),
    ("gravity_mps2 = 9.81", "gravity_mps2 = -9.81", r"chassis\.gravity_mps2: must be positive, got -9\.81"),
    # time
    ("sample_time_s = 1.0", "sample_time_s = 0.0", r"sample_time_s: must be at least 0\.01 s, got 0\.0"),
    ("sample_time_s = 1.0", "sample_time_s = 1e-6", r"sample_time_s: must be at least 0\.01 s, got 1e-06"),
    # driveline
    (
        "overall_gear_ratios = [13.45, 7.57, 5.01, 3.77, 2.837]",
        "overall_gear_ratios = [13.45, 7.57, 5.01, 3.77, -2.837]",
        r"driveline\.overall_gear_ratios\.4: must be positive, got -2\.837",
    ),
    (
        "overall_gear_ratios = [13.45, 7.57, 5.01, 3.77, 2.837]",
        "overall_gear_ratios = [13.45, 5.01, 7.57, 3.77, 2.837]",
        r"driveline\.overall_gear_ratios: must be strictly decreasing: 7\.57 follows 5\.01 at index 2",
    ),
    (
        "upshift_speeds_kph = [0.0, 15.0, 30.0, 50.0, 70.0]",
        "upshift_speeds_kph = [0.0, 30.0, 15.0, 50.0, 70.0]",
        r"driveline\.upshift_speeds_kph: must be strictly increasing: 15\.0 follows 30\.0 at index 2",
    ),
    (
        "upshift_speeds_kph = [0.0, 15.0, 30.0, 50.0, 70.0]",
        "upshift_speeds_kph = [0.0, 15.0, 30.0, 50.0]",
        r"driveline\.upshift_speeds_kph: has 4 entries, expected 5 \(one per entry of overall_gear_ratios\)",
    ),
    ("efficiency = 0.97", "efficiency = 1.2", r"driveline\.efficiency: must be in \(0, 1\], got 1\.2"),
    ("efficiency = 0.97", "efficiency = 0.0", r"driveline\.efficiency: must be in \(0, 1\], got 0\.0"),
    # engine
    ("idle_speed_rpm = 800.0", "idle_speed_rpm = 0.0", r"engine\.idle_speed_rpm: must be positive, got 0\.0"),
    (
        "idle_speed_rpm = 800.0",
        "idle_speed_rpm = 6500.0",
        r"engine: idle_speed_rpm = 6500\.0 must be below the map's top speed \(map_speed_rpm ends at 6000",
    ),
    (
        "map_speed_rpm = [500, 1000,",
        "map_speed_rpm = [1000, 500,",
        r"engine\.map_speed_rpm: must be strictly increasing: 500\.0 follows 1000\.0 at index 1",
    ),
    (
        "map_torque_nm = [15.6, 31.2,",
        "map_torque_nm = [0.0, 31.2,",
        r"engine\.map_torque_nm\.0: must be positive, got 0\.0",
    ),
    (
        FUEL_ROW_0,
        FUEL_ROW_0.replace("[170,", "[-170,"),
        r"engine\.fuel_map_ugpj\.0\.0: must be positive, got -170",
    ),
    (
        FUEL_ROW_0,
        FUEL_ROW_0.replace("[170,", "[nan,"),
        r"engine\.fuel_map_ugpj\.0\.0: must be a finite number",
    ),
    (
        FUEL_ROW_0,
        FUEL_ROW_0.replace("[170, 170, 170,", "[170, 170,"),
        r"engine\.fuel_map_ugpj: row index 0 has 11 entries, expected 12 \(one per entry of map_speed_rpm\)",
    ),
    (
        FUEL_ROW_0,
        "",
        r"engine\.fuel_map_ugpj: has 10 rows, expected 11 \(one per entry of map_torque_nm\)",
    ),
    (
        FUEL_ROW_0,
        FUEL_ROW_0.replace("[170,", "[20,"),
        r"engine: fuel_map_ugpj\[0\]\[0\] = 20\.0 ug/J is below 23\.47 ug/J, a brake efficiency above 100 %",
    ),
    (
        "max_torque_nm = [112.32,",
        "max_torque_nm = [-112.32,",
        r"engine\.max_torque_nm\.0: must be non-negative, got -112\.32",
    ),
    (
        "max_torque_nm = [112.32, ",
        "max_torque_nm = [",
        r"engine\.max_torque_nm: has 11 entries, expected 12 \(one per entry of map_speed_rpm\)",
    ),
    (
        "max_torque_nm = [112.32, 134.16, 146.64, 158.34, 165.36,",
        "max_torque_nm = [112.32, 134.16, 146.64, 158.34, 180.0,",
        r"engine: max_torque_nm\[4\] = 180\.0 is beyond the fuel map's top row \(171\.6\): "
        r"the map must cover the torque limits",
    ),
    (
        ENGINE_MAX_TORQUE,
        "max_torque_nm = [10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 20.0]",
        r"engine: fuel_map_ugpj points within max_torque_nm: 1, the control-oriented fit \(paper Eq\. 2\) "
        r"needs at least 6",
    ),
    ("fuel_density_kgpl = 0.749", "fuel_density_kgpl = 0", r"engine\.fuel_density_kgpl: must be positive"),
    (
        "lower_heating_value_jpkg = 42.6e6",
        "lower_heating_value_jpkg = -42.6e6",
        r"engine\.lower_heating_value_jpkg: must be positive, got -42600000\.0",
    ),
    # motor
    (
        "map_speed_rpm = [0, 500,",
        "map_speed_rpm = [-500, 500,",
        r"motor\.map_speed_rpm\.0: must be non-negative, got -500\.0",
    ),
    (
        MOTOR_TORQUES,
        MOTOR_TORQUES.replace(" 0.0,", " 1.0,"),
        r"motor\.map_torque_nm: must contain 0, got -212\.4 \.\.\. 274\.4 without it",
    ),
    (
        MOTOR_TORQUES,
        MOTOR_TORQUES.replace("-", ""),
        r"motor\.map_torque_nm: must be strictly increasing: 188\.8 follows 212\.4 at index 1",
    ),
    (
        EFFICIENCY_ROW_0,
        EFFICIENCY_ROW_0.replace("[54.17,", "[0.0,"),
        r"motor\.efficiency_map_pct\.0\.0: must be in \(0, 100\] %, got 0\.0",
    ),
    (
        EFFICIENCY_ROW_0,
        EFFICIENCY_ROW_0.replace("[54.17,", "[101.0,"),
        r"motor\.efficiency_map_pct\.0\.0: must be in \(0, 100\] %, got 101\.0",
    ),
    (
        EFFICIENCY_ROW_0,
        EFFICIENCY_ROW_0.replace("[54.17,", "[nan,"),
        r"motor\.efficiency_map_pct\.0\.0: must be a finite number, got nan",
    ),
    (
        EFFICIENCY_ROW_0,
        EFFICIENCY_ROW_0.replace("[54.17, ", "["),
        r"motor\.efficiency_map_pct: row index 0 has 19 entries, expected 20 "
        r"\(one per entry of map_torque_nm\)",
    ),
    (
        "max_motor_torque_nm = [274.4,",
        "max_motor_torque_nm = [-274.4,",
        r"motor\.max_motor_torque_nm\.0: must be non-negative, got -274\.4",
    ),
    (
        "max_generator_torque_nm = [170.0, ",
        "max_generator_torque_nm = [",
        r"motor\.max_generator_torque_nm: has 17 entries, expected 18 \(one per entry of map_speed_rpm\)",
    ),
    (
        "max_motor_torque_nm = [274.4,",
        "max_motor_torque_nm = [300.0,",
        r"motor: max_motor_torque_nm\[0\] = 300\.0 is beyond the map's top torque \(274\.4\)",
    ),
    (
        "max_generator_torque_nm = [170.0, 170.0, 170.0,",
        "max_generator_torque_nm = [170.0, 170.0, 250.0,",
        r"motor: max_generator_torque_nm\[2\] = 250\.0 is beyond the map's lowest torque \(-212\.4\)",
    ),
    # battery
    (
        "soc_table = [0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0]",
        "soc_table = [0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.2]",
        r"battery\.soc_table\.6: must be in \[0, 1\], got 1\.2",
    ),
    (
        "soc_table = [0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0]",
        "soc_table = [0.0, 0.1, 0.2, 0.6, 0.4, 0.8, 1.0]",
        r"battery\.soc_table: must be strictly increasing: 0\.4 follows 0\.6 at index 4",
    ),
    (
        "soc_table = [0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0]",
        "soc_table = [0.5, 0.55, 0.6, 0.65, 0.7, 0.8, 1.0]",
        r"battery: soc_table \[0\.5, 1\.0\] must cover soc_lower\.\.soc_upper \[0\.4, 0\.8\]",
    ),
    (
        "open_circuit_voltage_v = [206.2,",
        "open_circuit_voltage_v = [-206.2,",
        r"battery\.open_circuit_voltage_v\.0: must be positive, got -206\.2",
    ),
    (
        "resistance_discharge_ohm = [4.752,",
        "resistance_discharge_ohm = [0.0,",
        r"battery\.resistance_discharge_ohm\.0: must be positive, got 0\.0",
    ),
    (
        "resistance_charge_ohm = [0.818, ",
        "resistance_charge_ohm = [",
        r"battery\.resistance_charge_ohm: has 6 entries, expected 7 \(one per entry of soc_table\)",
    ),
    (
        "capacity_as = 25326.0",
        "capacity_as = -25326.0",
        r"battery\.capacity_as: must be positive, got -25326\.0",
    ),
    ("power_limit_w = 35000.0", "power_limit_w = 0.0", r"battery\.power_limit_w: must be positive, got 0\.0"),
    (
        "power_limit_w = 35000.0",
        "power_limit_w = 50000.0",
        r"battery: power_limit_w = 50000\.0 W must be below the pack's peak power Vc\^2/\(4 R_discharge\), "
        r"43785\.2 W at most on soc_table",
    ),
    ("soc_lower = 0.4", "soc_lower = -0.1", r"battery\.soc_lower: must be in \[0, 1\], got -0\.1"),
    ("soc_upper = 0.8", "soc_upper = 1.5", r"battery\.soc_upper: must be in \[0, 1\], got 1\.5"),
    (
        "soc_lower = 0.4",
        "soc_lower = 0.7",
        r"battery: needs soc_lower < soc_reference < soc_upper, got 0\.7, 0\.6, 0\.8",
    ),
    # control model
    (
        "open_circuit_voltage_poly_degree = 3",
        "open_circuit_voltage_poly_degree = -1",
        r"control_model\.open_circuit_voltage_poly_degree: must be 0 to 5, got -1",
    ),
    (
        "resistance_poly_degree = 3",
        "resistance_poly_degree = 12",
        r"control_model\.resistance_poly_degree: must be 0 to 5, got 12",
    ),
    (
        "resistance_poly_degree = 3",
        "resistance_poly_degree = 3.0",
        r"control_model\.resistance_poly_degree: Input should be a valid integer",
    ),
    (
        "fit_soc_range = [0.2, 1.0]",
        "fit_soc_range = [1.0, 0.2]",
        r"control_model\.fit_soc_range: must be \[low, high\] with low < high, got \[1\.0, 0\.2\]",
    ),
    (
        "fit_soc_range = [0.2, 1.0]",
        "fit_soc_range = [0.2, 1.5]",
        r"control_model\.fit_soc_range\.1: must be in \[0, 1\], got 1\.5",
    ),
    (
        "fit_soc_range = [0.2, 1.0]",
        "fit_soc_range = [0.5, 1.0]",
        r"control_model: fit_soc_range \[0\.5, 1\.0\] must cover "
        r"battery\.soc_lower\.\.soc_upper \[0\.4, 0\.8\]",
    ),
    # economics
    (
        "fuel_price_usd_per_kg = 3.954",
        "fuel_price_usd_per_kg = -3.954",
        r"economics\.fuel_price_usd_per_kg: must be non-negative, got -3\.954",
    ),
    (
        "electricity_price_usd_per_kwh = 0.169",
        "electricity_price_usd_per_kwh = nan",
        r"economics\.electricity_price_usd_per_kwh: must be a finite number, got nan",
    ),
    (
        "soc_correction_efficiency = 0.40",
        "soc_correction_efficiency = 1.40",
        r"economics\.soc_correction_efficiency: must be in \(0, 1\], got 1\.4",
    ),
    # identity
    ('name = "default-p2-compact-hybrid"', 'name = "  "', r": name: must not be empty"),
]


@pytest.mark.parametrize(("old", "new", "match"), CASES)
def test_impossible_value_is_refused_naming_key_and_value(tmp_path, old, new, match):
    message = refusal(tmp_path, edited(old, new))
    assert re.search(match, message), message


def _toml(data, prefix=""):
    """A TOML text of ``data`` (tables of scalars, strings and nested lists of numbers)."""

    def value(v):
        if isinstance(v, str):
            return '"' + v + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) and math.isfinite(v) else str(v).lower()

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{prefix}{k}]", _toml(v, f"{prefix}{k}.")]
    return "\n".join(lines)


def _numeric_leaves(data, where=()):
    """(path, index or None) of every number of the vehicle file, list entries one by one."""
    for key, v in data.items():
        if isinstance(v, dict):
            yield from _numeric_leaves(v, (*where, key))
        elif isinstance(v, list):
            yield (*where, key), 0
        elif not isinstance(v, str):
            yield (*where, key), None


LEAVES = list(_numeric_leaves(tomllib.loads(TEXT)))


def test_every_number_of_the_file_is_checked_for_nan(tmp_path):
    assert len(LEAVES) == 42  # every numeric key of default_vehicle.toml
    for path, index in LEAVES:
        data = tomllib.loads(TEXT)
        table = data
        for key in path[:-1]:
            table = table[key]
        leaf = path[-1]
        if index is None:
            table[leaf] = math.nan
        elif isinstance(table[leaf][0], list):
            table[leaf][0][0] = math.nan
        else:
            table[leaf][0] = math.nan
        message = refusal(tmp_path, _toml(data))
        assert ".".join(path) in message, message
        assert "got nan" in message or "valid integer" in message, message  # degrees are integers


def test_motor_limits_enclosing_too_few_map_points_are_refused(tmp_path):
    data = tomllib.loads(TEXT)
    data["motor"] = {
        "map_speed_rpm": [0, 1000],
        "map_torque_nm": [-10.0, 0.0, 10.0],
        "efficiency_map_pct": [[80.0, 80.0, 80.0], [90.0, 90.0, 90.0]],
        "max_motor_torque_nm": [5.0, 5.0],
        "max_generator_torque_nm": [5.0, 5.0],
    }
    message = refusal(tmp_path, _toml(data))
    assert (
        "motor: efficiency_map_pct points within max_motor_torque_nm and max_generator_torque_nm: 2"
        in message
    )


def test_binary_file_is_refused(tmp_path):
    path = tmp_path / "v.toml"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(InputError, match=r"v\.toml: cannot read vehicle file \(not UTF-8 text at byte 128\)"):
        load_vehicle(path)


def test_control_characters_are_not_valid_toml(tmp_path):
    path = tmp_path / "v.toml"
    path.write_bytes(bytes(range(32)) * 4)
    with pytest.raises(InputError, match=r"v\.toml: not valid TOML"):
        load_vehicle(path)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (edited("mass_kg = 1500.0", "mass_kg = nan").encode(), r"chassis\.mass_kg: must be a finite number"),
        (bytes(range(256)), r"cannot read vehicle file \(not UTF-8 text"),
        (
            edited("capacity_as = 25326.0", "capacity_as = -25326.0").encode(),
            r"battery\.capacity_as: must be positive, got -25326\.0",
        ),
    ],
)
def test_cli_refuses_with_one_error_line_and_writes_nothing(tmp_path, capsys, content, match):
    vehicle = tmp_path / "v.toml"
    vehicle.write_bytes(content)
    out = tmp_path / "r"
    argv = ["simulate", "--cycle", "udds", "--strategy", "rule", "--vehicle", str(vehicle), "--out", str(out)]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {vehicle}: "), lines
    assert re.search(match, lines[0]), lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.toml"]
