"""Stages cached by content: a change recomputes that stage and those after it, and no other."""

import json
from pathlib import Path

import pytest

from hevmpc.errors import InputError
from hevmpc.experiments.config import load_study
from hevmpc.experiments.pipeline import Stage, run_stages


def make_stages(calls):
    def runner(name):
        def run(ctx):
            calls.append(name)
            for dep, folder in ctx.inputs.items():
                assert (folder / "out.txt").exists(), dep
            (ctx.out_dir / "out.txt").write_text(name)
            return {"name": name}

        return run

    return [
        Stage("drives", (), lambda c: c.drives.model_dump(), runner("drives")),
        Stage("dp", ("drives",), lambda c: c.dp.model_dump(), runner("dp")),
        Stage("evaluate", ("dp",), lambda c: c.evaluate.model_dump(), runner("evaluate")),
    ]


def test_rerun_recomputes_only_what_changed(tmp_path):
    config = load_study()
    calls = []
    run_stages(make_stages(calls), config, tmp_path, quiet=True)
    assert calls == ["drives", "dp", "evaluate"]
    calls.clear()
    run_stages(make_stages(calls), config, tmp_path, quiet=True)
    assert calls == []
    changed = config.model_copy(update={"dp": config.dp.model_copy(update={"soc_points": 201})})
    run_stages(make_stages(calls), changed, tmp_path, quiet=True)
    assert calls == ["dp", "evaluate"]
    calls.clear()
    changed2 = changed.model_copy(update={"evaluate": changed.evaluate.model_copy(update={"soc0": 0.55})})
    run_stages(make_stages(calls), changed2, tmp_path, quiet=True)
    assert calls == ["evaluate"]


def test_failed_stage_leaves_earlier_results(tmp_path):
    config = load_study()
    calls = []
    run_stages(make_stages(calls), config, tmp_path, quiet=True)
    before = json.loads((tmp_path / "stages" / "dp" / "stage.json").read_text())

    def boom(ctx):
        (ctx.out_dir / "partial.txt").write_text("x")
        raise RuntimeError("stage failed")

    stages = make_stages(calls)
    stages[1] = Stage("dp", ("drives",), lambda c: {"other": 1}, boom)
    with pytest.raises(RuntimeError, match="stage failed"):
        run_stages(stages, config, tmp_path, quiet=True)
    assert json.loads((tmp_path / "stages" / "dp" / "stage.json").read_text()) == before
    assert (tmp_path / "stages" / "drives" / "out.txt").exists()
    leftovers = [p.name for p in (tmp_path / "stages").iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_foreign_folder_is_refused(tmp_path):
    (tmp_path / "mine.txt").write_text("keep")
    with pytest.raises(InputError, match="not a hevmpc run folder"):
        run_stages(make_stages([]), load_study(), tmp_path, quiet=True)


def test_study_file_rejects_unknown_keys(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[drives]\nroute = 'default'\nn_drive = 3\n")
    with pytest.raises(InputError, match="drives"):
        load_study(path)


def test_choosing_a_seed_without_dagger_rounds_is_refused(tmp_path):
    from hevmpc import experiments

    shipped = Path(experiments.__file__).parent / "full_hybrid.toml"
    path = tmp_path / "s.toml"
    path.write_text(shipped.read_text().replace("dagger_rounds = 3", "dagger_rounds = 0"))
    with pytest.raises(InputError, match="choose_seed"):
        load_study(path)


def _keys(config):
    from hevmpc.experiments.pipeline import stage_key
    from hevmpc.experiments.stages import study_stages

    keys: dict[str, str] = {}
    for stage in study_stages(config):
        keys[stage.name] = stage_key(stage, config, keys)
    return keys


def test_a_study_of_another_vehicle_is_one_key_away(tmp_path):
    """``vehicle = FILE`` in a study file: the stages that use the vehicle get new keys (by the
    vehicle's content, not its file name); the route drives do not depend on it."""
    import re
    from importlib import resources

    text = resources.files("hevmpc.vehicle").joinpath("default_vehicle.toml").read_text()
    same = tmp_path / "same.toml"
    same.write_text(text)
    heavier = tmp_path / "heavier.toml"
    heavier.write_text(re.sub(r"(?m)^mass_kg = ([0-9.]+)", lambda m: f"mass_kg = {1.1 * float(m[1])}", text))
    default = _keys(load_study())
    assert _keys(load_study().model_copy(update={"vehicle": str(same)})) == default
    other = _keys(load_study().model_copy(update={"vehicle": str(heavier)}))
    assert other["drives"] == default["drives"]
    assert all(other[name] != default[name] for name in default if name != "drives")


def test_a_stage_resumes_from_its_scratch_after_an_interrupt(tmp_path):
    """What a stage keeps in ``work_dir`` survives an interrupted run with the same key (the
    collection resumes there) and is removed once the stage is done."""
    seen = []

    def run(ctx):
        ctx.work_dir.mkdir(parents=True, exist_ok=True)
        parts = sorted(p.name for p in ctx.work_dir.iterdir())
        seen.append(parts)
        if not parts:
            (ctx.work_dir / "part-0").write_text("done")
            raise KeyboardInterrupt
        (ctx.out_dir / "out.txt").write_text(",".join(parts))
        return {}

    stages = [Stage("collect", (), lambda c: c.collect.model_dump(), run)]
    config = load_study()
    with pytest.raises(KeyboardInterrupt):
        run_stages(stages, config, tmp_path, quiet=True)
    assert not (tmp_path / "stages" / "collect").exists()
    run_stages(stages, config, tmp_path, quiet=True)
    assert seen == [[], ["part-0"]]
    assert (tmp_path / "stages" / "collect" / "out.txt").read_text() == "part-0"
    assert not list((tmp_path / "stages").glob(".collect.work-*"))


def test_the_full_hybrid_study_ships_and_refuses_the_paper_lambda(tmp_path):
    """``--config full_hybrid`` is the default study on the full vehicle; the averaged-drive lambda
    is the paper operation's DP and is refused there, naming the key."""
    full = load_study("full_hybrid")
    assert full.vehicle == "full" and full.dp.lambda_method == "costate" and full.pil.enabled
    assert full.drives == load_study().drives and full.collect == load_study().collect
    from importlib import resources

    text = resources.files("hevmpc.experiments").joinpath("full_hybrid.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace('lambda_method = "costate"', 'lambda_method = "average_drive"'))
    with pytest.raises(InputError, match="lambda_method"):
        load_study(path)


def _fake_trained(figures):
    """A stand-in for the study's ``_trained``: writes a policy folder whose DAgger record is
    ``figures[seed]`` (charge-sustaining rollouts, points to the NMPC), and its settings file."""

    def trained(ctx, data, out, scratch, seed=None, structure=""):
        seed = ctx.config.train.seed if seed is None else seed
        cs, gap = figures[seed]
        meta = {
            "hyperparameters": {"chosen_neurons": [10], "seed": seed},
            "dagger": {
                "per_round": [{"charge_sustaining": cs, "vs_dp_eq_gap_points": gap, "fuel_gap_pct": gap}],
                "kept_round": 0,
            },
        }
        out.mkdir(parents=True)
        (out / "policy.json").write_text(json.dumps(meta))
        (out.parent / f"{out.name}_settings.toml").write_text(f"# seed {seed}\n")
        return meta

    return trained


@pytest.mark.parametrize(("loss", "gain"), [(None, None), ("logistic", None), ("logistic", 1.5), (None, 0.5)])
def test_the_study_hands_the_mode_network_s_settings_to_the_training(tmp_path, monkeypatch, loss, gain):
    """``[train] mode_loss`` and ``mode_soc_gain`` reach ``[training]`` of the settings the stage
    trains with; unset, default_train.toml's stand."""
    from hevmpc.experiments import stages
    from hevmpc.experiments.pipeline import StageContext
    from hevmpc.learn import train
    from hevmpc.learn.config import load_train_config

    config = load_study("full_hybrid")
    config = config.model_copy(
        update={"train": config.train.model_copy(update={"mode_loss": loss, "mode_soc_gain": gain})}
    )
    seen = {}
    monkeypatch.setattr(train, "train_policy", lambda data, out, config, **_: seen.update(path=config) or {})
    ctx = StageContext(config, tmp_path, {"drives": tmp_path / "drives"}, quiet=True)
    stages._trained(ctx, tmp_path / "data", tmp_path / "policy", tmp_path / "scratch")
    training = load_train_config(seen["path"]).training
    assert training.mode_loss == (loss or "squared")
    assert training.mode_soc_gain == (gain or 0.0)


def test_a_negative_mode_soc_gain_is_refused_at_load(tmp_path):
    from hevmpc import experiments

    shipped = Path(experiments.__file__).parent / "full_hybrid.toml"
    path = tmp_path / "s.toml"
    path.write_text(shipped.read_text().replace("[train]\n", "[train]\nmode_soc_gain = -1.0\n"))
    with pytest.raises(InputError, match="mode_soc_gain"):
        load_study(path)


@pytest.mark.parametrize("choose", [False, True])
def test_choose_seed_makes_the_best_seed_s_network_the_study_s_policy(tmp_path, monkeypatch, choose):
    from hevmpc.experiments import stages
    from hevmpc.experiments.pipeline import StageContext

    config = load_study("full_hybrid")
    config = config.model_copy(
        update={
            "train": config.train.model_copy(update={"seed": 11, "choose_seed": choose}),
            "ablation": config.ablation.model_copy(update={"dnn_seeds": [12, 13]}),
        }
    )
    monkeypatch.setattr(stages, "_trained", _fake_trained({11: (11, 0.99), 12: (12, 0.95), 13: (12, 1.95)}))
    ctx = StageContext(config, tmp_path, {"collect": tmp_path / "collect"}, quiet=True)
    summary = stages._train(ctx)

    def seed_of(name):
        return json.loads((tmp_path / name / "policy.json").read_text())["hyperparameters"]["seed"]

    if not choose:
        assert "seed_choice" not in summary and seed_of("policy") == 11
        assert summary["dagger_fuel_gap_pct"] == [0.99]
        assert stages.policy_seeds(config, tmp_path) == [12, 13]
        return
    choice = summary["seed_choice"]
    assert choice["seed"] == 12 and set(choice["figures"]) == {"11", "12", "13"}
    assert summary["dagger_fuel_gap_pct"] == [0.95]  # the chosen policy's, the others' errors beside it
    assert {"validation_error_seed11", "validation_error_seed13"} <= set(summary)
    assert seed_of("policy") == 12 and seed_of("policy_seed11") == 11 and seed_of("policy_seed13") == 13
    assert (tmp_path / "policy_settings.toml").read_text() == "# seed 12\n"
    assert not (tmp_path / "policy_seed12").exists()
    assert stages.policy_seeds(config, tmp_path) == [11, 13]
