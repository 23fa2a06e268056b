from pathlib import Path

import pytest

from hevmpc.errors import InputError
from hevmpc.vehicle.params import load_vehicle

DEFAULT = Path(__file__).parents[2] / "src/hevmpc/vehicle/default_vehicle.toml"


def test_default_vehicle_loads_with_paper_figures():
    p = load_vehicle()
    assert p.battery.soc_lower == 0.4 and p.battery.soc_upper == 0.8
    assert p.battery.capacity_as == 25326.0
    assert 1.6 < p.battery.energy_kwh < 1.75  # PARAMS: about 1.68 kWh


def _write(tmp_path, text):
    path = tmp_path / "v.toml"
    path.write_text(text)
    return path


def test_unknown_key_is_named(tmp_path):
    text = DEFAULT.read_text().replace("mass_kg = 1500.0", "mass_kg = 1500.0\nmas_kg = 3.0")
    with pytest.raises(InputError, match=r"chassis\.mas_kg: unknown key"):
        load_vehicle(_write(tmp_path, text))


def test_missing_key_is_named(tmp_path):
    text = DEFAULT.read_text().replace("wheel_radius_m = 0.3175", "")
    with pytest.raises(InputError, match=r"chassis\.wheel_radius_m"):
        load_vehicle(_write(tmp_path, text))


def test_wrong_table_shape_is_named(tmp_path):
    text = DEFAULT.read_text().replace("max_torque_nm = [112.32, ", "max_torque_nm = [")
    with pytest.raises(InputError, match=r"max_torque_nm"):
        load_vehicle(_write(tmp_path, text))


def test_soc_bounds_ordered(tmp_path):
    text = DEFAULT.read_text().replace("soc_lower = 0.4", "soc_lower = 0.7")
    with pytest.raises(InputError, match="soc_lower"):
        load_vehicle(_write(tmp_path, text))


def test_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="not valid TOML"):
        load_vehicle(_write(tmp_path, "mass_kg = = 3"))
    with pytest.raises(InputError, match="cannot read"):
        load_vehicle(tmp_path / "absent.toml")
