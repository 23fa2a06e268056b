"""Strategy settings from the command line (``simulate --strategies-config FILE``, ``--ecms-factor
S``), the rule's SOC thresholds against the vehicle's SOC window, and settings files that are not
text: each refused with one ``error:`` line, nothing written."""

from __future__ import annotations

import json
import re
from importlib import resources

import pytest
from tests.conftest import urban_cycle

from hevmpc.cli import main
from hevmpc.errors import InputError
from hevmpc.policies import make_policy
from hevmpc.policies.rule import RulePolicy
from hevmpc.policies.settings import default_settings, load_settings
from hevmpc.settings_io import read_settings_text


def run_main(argv, capsys):
    with pytest.raises(SystemExit) as done:
        main(argv)
    captured = capsys.readouterr()
    return done.value.code, captured.out, captured.err


def one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture
def cycle_file(tmp_path):
    path = tmp_path / "short.csv"
    urban_cycle(150, 12.0, "short").to_csv(path)
    return path


def simulate(tmp_path, capsys, cycle_file, strategy, *extra):
    out = tmp_path / "r"
    argv = ["simulate", "--cycle", str(cycle_file), "--strategy", strategy, "--quiet", "--out", str(out)]
    code, _, err = run_main([*argv, *extra], capsys)
    summary = json.loads((out / "summary.json").read_text()) if code == 0 else None
    return code, err, summary


# -- item 1: the CLI sets the strategies' calibration -------------------------------------------


@pytest.mark.parametrize("strategy", ["ecms", "aecms"])
def test_ecms_factor_sets_s0(tmp_path, capsys, cycle_file, strategy):
    code, err, summary = simulate(tmp_path, capsys, cycle_file, strategy, "--ecms-factor", "3.25")
    assert code == 0, err
    assert summary["policy"]["equivalence_factor"] == 3.25
    default = getattr(default_settings(), strategy)
    assert summary["policy"]["soc_feedback_gain"] == default.soc_feedback_gain  # the rest as shipped


@pytest.mark.parametrize("strategy", ["ecms", "aecms"])
def test_ecms_factor_of_a_full_vehicle_sets_its_full_table(tmp_path, capsys, cycle_file, strategy):
    """In full operation the strategy reads [STRATEGY.full]: the factor goes there."""
    code, err, summary = simulate(
        tmp_path, capsys, cycle_file, strategy, "--vehicle", "full", "--ecms-factor", "3.25"
    )
    assert code == 0, err
    assert summary["policy"]["full"]["equivalence_factor"] == 3.25
    assert summary["policy"]["equivalence_factor"] == getattr(default_settings(), strategy).equivalence_factor


def test_ecms_factor_changes_the_run(tmp_path, capsys, cycle_file):
    fuel = []
    for s0 in ("1.0", "6.0"):
        code, err, summary = simulate(tmp_path, capsys, cycle_file, "ecms", "--ecms-factor", s0, "--force")
        assert code == 0, err
        fuel.append(summary["fuel_kg"])
    assert fuel[0] < fuel[1]  # cheap electricity: the battery does more, the engine less


def test_strategies_config_is_merged_over_the_defaults(tmp_path, capsys, cycle_file):
    config = tmp_path / "strategies.toml"
    config.write_text("[ecms]\nequivalence_factor = 2.5\n\n[rule]\nsoc_gain = 4.0\n")
    code, err, summary = simulate(tmp_path, capsys, cycle_file, "ecms", "--strategies-config", str(config))
    assert code == 0, err
    assert summary["policy"]["equivalence_factor"] == 2.5
    assert summary["policy"]["split_grid_points"] == default_settings().ecms.split_grid_points

    code, err, summary = simulate(
        tmp_path, capsys, cycle_file, "rule", "--strategies-config", str(config), "--force"
    )
    assert code == 0, err
    assert summary["policy"]["soc_gain"] == 4.0
    assert summary["policy"]["ev_soc_min"] == default_settings().rule.ev_soc_min


def test_ecms_factor_overrides_the_file(tmp_path, capsys, cycle_file):
    config = tmp_path / "strategies.toml"
    config.write_text("[aecms]\nequivalence_factor = 2.5\nsoc_feedback_gain = 4.0\n")
    code, err, summary = simulate(
        tmp_path, capsys, cycle_file, "aecms", "--strategies-config", str(config), "--ecms-factor", "2.0"
    )
    assert code == 0, err
    assert summary["policy"]["equivalence_factor"] == 2.0
    assert summary["policy"]["soc_feedback_gain"] == 4.0


@pytest.mark.parametrize(
    ("strategy", "flag", "value", "takers"),
    [
        ("rule", "--ecms-factor", "2.0", "aecms, ecms"),
        ("nmpc", "--ecms-factor", "2.0", "aecms, ecms"),
        ("dp", "--ecms-factor", "2.0", "aecms, ecms"),
        ("nmpc", "--strategies-config", "s.toml", "aecms, ecms, rule"),
        ("dnn", "--strategies-config", "s.toml", "aecms, ecms, rule"),
    ],
)
def test_settings_flags_are_refused_where_they_do_not_apply(
    tmp_path, capsys, monkeypatch, cycle_file, strategy, flag, value, takers
):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text("[ecms]\nequivalence_factor = 2.5\n")
    code, err, _ = simulate(tmp_path, capsys, cycle_file, strategy, flag, value)
    assert code == 2
    assert one_error_line(err) == f"error: {flag} does not apply to --strategy {strategy} (only to {takers})"
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("content", "extra", "match"),
    [
        ("[ecms]\nequivalence_facter = 2.5\n", (), "ecms.equivalence_facter: unknown key"),
        ("[ecmz]\nequivalence_factor = 2.5\n", (), "ecmz: unknown key"),
        (
            "[ecms]\nequivalence_factor = nan\n",
            (),
            "ecms.equivalence_factor: Input should be a finite number",
        ),
        (
            "[ecms]\nequivalence_factor = -1.0\n",
            (),
            "ecms.equivalence_factor: Input should be greater than 0",
        ),
        (
            "[ecms]\nsplit_grid_points = 1\n",
            (),
            "ecms.split_grid_points: Input should be greater than or equal to 2",
        ),
        ("[ecms\n", (), "not valid TOML"),
        (
            "",
            ("--ecms-factor", "0"),
            "--ecms-factor: ecms.equivalence_factor: Input should be greater than 0",
        ),
        (
            "",
            ("--ecms-factor", "inf"),
            "--ecms-factor: ecms.equivalence_factor: Input should be a finite number",
        ),
    ],
)
def test_bad_settings_are_one_error_line(tmp_path, capsys, cycle_file, content, extra, match):
    config = tmp_path / "strategies.toml"
    config.write_text(content)
    code, err, _ = simulate(tmp_path, capsys, cycle_file, "ecms", "--strategies-config", str(config), *extra)
    assert code == 2
    line = one_error_line(err)
    assert match in line
    assert line.startswith("error: --ecms-factor" if extra else f"error: {config}: ")
    assert not (tmp_path / "r").exists()


def test_aecms_factor_outside_its_clamp_is_refused(tmp_path, capsys, cycle_file):
    code, err, _ = simulate(tmp_path, capsys, cycle_file, "aecms", "--ecms-factor", "12")
    assert code == 2
    assert "equivalence_factor 12.0 must lie within equivalence_factor_min" in one_error_line(err)


def test_load_settings_merges_over_the_defaults(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[aecms]\nsoc_integral_gain_per_s = 0.01\n")
    settings = load_settings(path)
    assert settings.aecms.soc_integral_gain_per_s == 0.01
    assert settings.aecms.tuning_drives == default_settings().aecms.tuning_drives
    assert settings.ecms == default_settings().ecms and settings.rule == default_settings().rule


def test_with_changes_validates(tmp_path):
    changed = default_settings().with_changes({"ecms": {"equivalence_factor": 2.0}}, "test")
    assert changed.ecms.equivalence_factor == 2.0 and changed.aecms == default_settings().aecms
    with pytest.raises(InputError, match=r"^test: ecms\.equivalence_factor: Input should be greater than 0"):
        default_settings().with_changes({"ecms": {"equivalence_factor": 0.0}}, "test")


# -- item 2: the rule's thresholds against the vehicle's SOC window -----------------------------


@pytest.mark.parametrize(
    ("changes", "key", "value", "bound"),
    [
        ({"battery.soc_reference": 0.55}, "ev_soc_min", 0.55, "battery.soc_reference = 0.55"),
        ({"battery.soc_reference": 0.5}, "ev_soc_min", 0.55, "battery.soc_reference = 0.5"),
        ({"battery.soc_lower": 0.5}, "assist_soc_min", 0.45, "battery.soc_lower = 0.5"),
    ],
)
def test_rule_refuses_a_soc_window_that_does_not_fit_its_thresholds(vehicle, changes, key, value, bound):
    other = vehicle.with_params(changes)
    with pytest.raises(InputError) as refused:
        RulePolicy(other)
    message = str(refused.value)
    assert "\n" not in message
    assert f"rule.{key} = {value}" in message and bound in message
    for strategy, options in (("rule", {}), ("nmpc", {"allow_other_vehicle": True})):
        with pytest.raises(InputError, match=rf"rule\.{key} = {value}"):  # the NMPC's fallback
            make_policy(strategy, other, **options)


def test_rule_accepts_a_window_that_holds_its_thresholds(vehicle, urban):
    from hevmpc.sim.simulator import simulate as run

    other = vehicle.with_params({"battery.soc_reference": 0.65, "battery.soc_lower": 0.45})
    trajectory = run(urban, RulePolicy(other))
    assert trajectory.fuel_kg > 0


def test_simulate_with_such_a_vehicle_is_one_error_line(tmp_path, capsys, cycle_file):
    shipped = resources.files("hevmpc.vehicle").joinpath("default_vehicle.toml").read_text()
    changed = re.sub(r"(?m)^soc_reference = 0\.6\b", "soc_reference = 0.55", shipped)
    assert changed != shipped
    (tmp_path / "v.toml").write_text(changed)
    code, err, _ = simulate(tmp_path, capsys, cycle_file, "rule", "--vehicle", str(tmp_path / "v.toml"))
    assert code == 2
    line = one_error_line(err)
    assert "rule.ev_soc_min = 0.55" in line and "battery.soc_reference = 0.55" in line
    assert not (tmp_path / "r").exists()


# -- item 3: a binary settings file is one line naming it, for every settings reader ------------


def _binary(tmp_path):
    path = tmp_path / "binary.toml"
    path.write_bytes(bytes(range(256)))
    return path


def test_read_settings_text_refuses_a_binary_file(tmp_path):
    path = _binary(tmp_path)
    with pytest.raises(
        InputError, match=r"binary\.toml: cannot read study file \(not UTF-8 text at byte 128\)$"
    ):
        read_settings_text(path, "study file")


def _readers():
    from hevmpc.data.cli import _from_file
    from hevmpc.experiments.config import load_study
    from hevmpc.policies.nmpc_settings import load_nmpc_settings
    from hevmpc.vehicle.params import load_vehicle

    return [
        (load_settings, "strategy settings"),
        (load_nmpc_settings, "NMPC settings"),
        (load_study, "study file"),
        (_from_file, "collection file"),
        (load_vehicle, "vehicle file"),
    ]


@pytest.mark.parametrize("index", range(5))
def test_every_settings_reader_refuses_a_binary_file(tmp_path, index):
    read, what = _readers()[index]
    path = _binary(tmp_path)
    with pytest.raises(InputError) as refused:
        read(path)
    assert str(refused.value) == f"{path}: cannot read {what} (not UTF-8 text at byte 128)"


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--config", "binary.toml", "--out", "r"],
        ["collect", "--config", "binary.toml", "--out", "r"],
        [
            "simulate",
            "--cycle",
            "udds",
            "--strategy",
            "ecms",
            "--strategies-config",
            "binary.toml",
            "--out",
            "r",
        ],
    ],
)
def test_a_binary_settings_file_on_the_command_line(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    _binary(tmp_path)
    code, out, err = run_main(argv, capsys)
    assert code == 2 and out == ""
    assert one_error_line(err) == "error: binary.toml: cannot read " + (
        {"run": "study file", "collect": "collection file", "simulate": "strategy settings"}[argv[0]]
        + " (not UTF-8 text at byte 128)"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["binary.toml"]
