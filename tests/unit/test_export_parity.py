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
