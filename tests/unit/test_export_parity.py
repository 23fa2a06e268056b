"""Export: the C and ONNX networks give the Python network's outputs on 1,000 random inputs."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from hevmpc.errors import InputError
from hevmpc.export import parity
from hevmpc.export.cli import export_command
from hevmpc.policies.features import paper_features
from hevmpc.policies.network import Network, random_network
from hevmpc.policies.neural import NeuralPolicy

HORIZON = 10


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    # narrow SOC range against its value, as in trained policies: the hard case for rounding
    ranges = np.array([(0.55, 0.65)] + [(-3.0, 2.5)] * HORIZON)
    network = random_network(paper_features(HORIZON), HORIZON, (15, 15, 9), ranges, np.random.default_rng(11))
    path = tmp_path_factory.mktemp("policy") / "p"
    path.mkdir()
    network.save(path)
    return path


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_export_matches_the_python_network(policy_dir, tmp_path, vehicle) -> None:
    out = tmp_path / "c"
    export_command(policy=policy_dir, fmt="c", out=out, force=False, quiet=True)
    assert {p.name for p in out.iterdir()} == {"hevmpc_policy.h", "hevmpc_policy.c", "export.json"}
    header = (out / "hevmpc_policy.h").read_text()
    assert re.search(r"#define HEVMPC_POLICY_N_IN\s+11\b", header)
    assert re.search(r"#define HEVMPC_POLICY_N_OUT\s+10\b", header)
    assert (
        "void hevmpc_policy_eval(const double in[HEVMPC_POLICY_N_IN], double out[HEVMPC_POLICY_N_OUT]);"
        in header
    )
    source = (out / "hevmpc_policy.c").read_text()
    assert re.findall(r"#include <(\w+\.h)>", source) == ["math.h"]
    assert not re.search(r"\b(malloc|calloc|realloc|free|static double)\b", source)

    build = tmp_path / "build"
    build.mkdir()
    library = parity.compile_c(out, build)
    c_policy = parity.CPolicy(library, 11, HORIZON)
    network = Network.load(policy_dir)
    x = parity.random_inputs(network, 1000, np.random.default_rng(5))
    python = NeuralPolicy(vehicle, policy_dir=policy_dir).network_output(x)
    np.testing.assert_allclose(c_policy(x), python, rtol=0, atol=1e-9)
    report = json.loads((out / "export.json").read_text())
    assert report["parity"]["passed"] and report["parity"]["samples"] == 1000
    assert report["weights_sha256"] == json.loads((policy_dir / "policy.json").read_text())["weights_sha256"]


def test_onnx_export_matches_the_python_network(policy_dir, tmp_path, vehicle) -> None:
    pytest.importorskip("onnxruntime")
    out = tmp_path / "onnx"
    export_command(policy=policy_dir, fmt="onnx", out=out, force=False, quiet=True)
    assert {p.name for p in out.iterdir()} == {"policy.onnx", "export.json"}
    run = parity.onnx_runner(out / "policy.onnx")
    network = Network.load(policy_dir)
    x = parity.random_inputs(network, 1000, np.random.default_rng(6))
    python = NeuralPolicy(vehicle, policy_dir=policy_dir).network_output(x)
    np.testing.assert_allclose(run(x), python, rtol=0, atol=1e-5)
    assert run(x[:1]).shape == (1, HORIZON)


def test_export_bad_inputs_write_nothing(policy_dir, tmp_path) -> None:
    with pytest.raises(InputError, match="--format 'rust'"):
        export_command(policy=policy_dir, fmt="rust", out=tmp_path / "x", force=False, quiet=True)
    with pytest.raises(InputError, match="does not exist"):
        export_command(policy=tmp_path / "absent", fmt="c", out=tmp_path / "y", force=False, quiet=True)
    broken = tmp_path / "broken"
    shutil.copytree(policy_dir, broken)
    (broken / "weights.npz").unlink()
    with pytest.raises(InputError, match=r"weights\.npz: missing"):
        export_command(policy=broken, fmt="onnx", out=tmp_path / "z", force=False, quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]
    (tmp_path / "taken").mkdir()
    with pytest.raises(InputError, match="exists"):
        export_command(policy=policy_dir, fmt="c", out=tmp_path / "taken", force=False, quiet=True)


# -- full operation: a mode network beside the split network (issue 16) --------------------------


def full_policy_folder(
    folder, vehicle, seed: int = 7, hidden=(9, 6), mode_center: float = 0.8, torque_nm=(-150.0, 250.0)
):
    """A full-operation policy folder: random split (engine torque) and mode networks over input
    ranges like a trained policy's (the default full-operation features), for ``vehicle``;
    ``torque_nm`` is the demand torques' training range."""
    from hevmpc.data.collect import default_features
    from hevmpc.policies.neural_full import MODE_DIR, SPLIT_TARGET

    names = default_features(HORIZON, full=True)
    span = {"soc": (0.4, 0.8), "speed_mps": (0.0, 30.0), "engine_on_time_s": (0.0, 60.0)}
    prefix = {"accel": (-2.0, 2.0), "demand_torque": torque_nm, "speed": (0.0, 30.0)}
    ranges = np.array([span.get(n) or prefix[n.rsplit("_", 1)[0]] for n in names])
    rng = np.random.default_rng(seed)
    made_for = {"vehicle": {"name": vehicle.params.name, "content_sha256": vehicle.content_hash}}
    split = random_network(names, HORIZON, hidden, ranges, rng, {**made_for, "split_target": SPLIT_TARGET})
    split = type(split)(
        **{**split.__dict__, "y_center": np.full(HORIZON, 60.0), "y_gain": np.full(HORIZON, 0.02)}
    )
    mode = random_network(names, HORIZON, hidden, ranges, rng, made_for)
    mode = type(mode)(**{**mode.__dict__, "y_center": np.full(HORIZON, mode_center)})
    folder.mkdir(parents=True, exist_ok=True)
    split.save(folder)
    (folder / MODE_DIR).mkdir()
    mode.save(folder / MODE_DIR)
    return folder


@pytest.fixture(scope="module")
def full_vehicle():
    from hevmpc.vehicle.registry import resolve_vehicle

    return resolve_vehicle("full")


@pytest.fixture(scope="module")
def full_dir(tmp_path_factory, full_vehicle):
    return full_policy_folder(tmp_path_factory.mktemp("full") / "p", full_vehicle)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_export_of_a_full_policy_gives_both_networks(full_dir, full_vehicle, tmp_path) -> None:
    """Split and mode network, each its own pair with the same API, equal to the Python policy's
    networks to 1e-9; the split's files keep the paper's names."""
    from hevmpc.policies.neural_full import MODE_DIR, FullNeuralPolicy

    out = tmp_path / "c"
    export_command(policy=full_dir, fmt="c", out=out, force=False, quiet=True)
    assert {p.name for p in out.iterdir()} == {
        "hevmpc_policy.h",
        "hevmpc_policy.c",
        "hevmpc_mode.h",
        "hevmpc_mode.c",
        "export.json",
    }
    mode_header = (out / "hevmpc_mode.h").read_text()
    assert re.search(r"#define HEVMPC_MODE_N_IN\s+33\b", mode_header)
    assert (
        "void hevmpc_mode_eval(const double in[HEVMPC_MODE_N_IN], double out[HEVMPC_MODE_N_OUT]);"
        in mode_header
    )
    assert "engine torque in Nm" in (out / "hevmpc_policy.h").read_text()
    for name in ("hevmpc_policy.c", "hevmpc_mode.c"):
        source = (out / name).read_text()
        assert re.findall(r"#include <(\w+\.h)>", source) == ["math.h"]
        assert not re.search(r"\b(malloc|calloc|realloc|free|static double)\b", source)

    policy = FullNeuralPolicy(full_vehicle, full_dir)
    build = tmp_path / "build"
    build.mkdir()
    split_c = parity.CPolicy(parity.compile_c(out, build), 33, HORIZON)
    mode_c = parity.CPolicy(
        parity.compile_c(out, build, "libmode.so", "hevmpc_mode.c"), 33, HORIZON, "hevmpc_mode_eval"
    )
    x = parity.random_inputs(policy.mode, 1000, np.random.default_rng(8))
    np.testing.assert_allclose(mode_c(x), policy.mode.forward(x), rtol=0, atol=1e-9)
    # the split as the policy evaluates it (its folded first output) and whole
    split_u0 = np.array([policy.split.network_u0(row) for row in x])
    np.testing.assert_allclose(split_c(x)[:, 0], split_u0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(split_c(x), policy.split.network.forward(x), rtol=0, atol=1e-9)
    assert not np.allclose(mode_c(x), split_c(x))  # two networks, not one twice

    report = json.loads((out / "export.json").read_text())
    assert report["operation"] == "full" and report["parity"]["passed"]
    assert report["parity"]["samples"] == 2000
    networks = report["networks"]
    assert networks["split"]["files"] == ["hevmpc_policy.h", "hevmpc_policy.c"]
    assert networks["mode"]["files"] == ["hevmpc_mode.h", "hevmpc_mode.c"]
    assert (
        networks["mode"]["weights_sha256"]
        == json.loads((full_dir / MODE_DIR / "policy.json").read_text())["weights_sha256"]
    )
    assert all(n["parity"]["passed"] and n["parity"]["max_abs_error"] <= 1e-9 for n in networks.values())


def test_onnx_export_of_a_full_policy_gives_both_networks(full_dir, full_vehicle, tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    from hevmpc.policies.neural_full import FullNeuralPolicy

    out = tmp_path / "onnx"
    export_command(policy=full_dir, fmt="onnx", out=out, force=False, quiet=True)
    assert {p.name for p in out.iterdir()} == {"policy.onnx", "mode.onnx", "export.json"}
    policy = FullNeuralPolicy(full_vehicle, full_dir)
    x = parity.random_inputs(policy.mode, 1000, np.random.default_rng(9))
    mode, split = parity.onnx_runner(out / "mode.onnx"), parity.onnx_runner(out / "policy.onnx")
    np.testing.assert_allclose(mode(x), policy.mode.forward(x), rtol=0, atol=1e-5)
    split_u0 = np.array([policy.split.network_u0(row) for row in x])
    np.testing.assert_allclose(split(x)[:, 0], split_u0, rtol=0, atol=1e-5)
    import onnx

    outputs = {f: onnx.load(str(out / f)).graph.output[0].name for f in ("policy.onnx", "mode.onnx")}
    assert outputs == {"policy.onnx": "engine_torque_nm", "mode.onnx": "engine_on_score"}
    report = json.loads((out / "export.json").read_text())
    assert report["operation"] == "full" and report["parity"]["passed"]


def test_a_logit_mode_network_exports_its_output_as_a_logit(full_dir, tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    import shutil

    import onnx

    logit_dir = tmp_path / "logit"
    shutil.copytree(full_dir, logit_dir)
    meta = json.loads((logit_dir / "policy.json").read_text())
    (logit_dir / "policy.json").write_text(json.dumps({**meta, "mode_output": "logit", "mode_soc_gain": 1.5}))
    out = tmp_path / "onnx"
    export_command(policy=logit_dir, fmt="onnx", out=out, force=False, quiet=True)
    assert onnx.load(str(out / "mode.onnx")).graph.output[0].name == "engine_on_logit"
    report = json.loads((out / "export.json").read_text())
    assert report["networks"]["mode"]["mode_output"] == "logit"
    assert report["networks"]["mode"]["mode_soc_gain"] == 1.5  # the deployer's SOC transform
    assert (
        "mode_output" not in report["networks"]["split"]
        and "mode_soc_gain" not in report["networks"]["split"]
    )


def test_a_paper_export_has_no_full_operation_keys(policy_dir, tmp_path) -> None:
    export_command(policy=policy_dir, fmt="onnx", out=tmp_path / "o", force=False, quiet=True)
    report = json.loads((tmp_path / "o" / "export.json").read_text())
    assert "operation" not in report and "networks" not in report


def test_a_full_policy_with_a_broken_mode_network_is_refused_whole(full_dir, tmp_path) -> None:
    from hevmpc.policies.neural_full import MODE_DIR

    broken = tmp_path / "broken"
    shutil.copytree(full_dir, broken)
    (broken / MODE_DIR / "weights.npz").unlink()
    for fmt in ("c", "onnx"):
        with pytest.raises(InputError, match=r"mode/weights\.npz: missing"):
            export_command(policy=broken, fmt=fmt, out=tmp_path / fmt, force=False, quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]
