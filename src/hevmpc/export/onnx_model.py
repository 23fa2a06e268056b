"""ONNX model of a trained policy's network (SPEC: `hevmpc export --format onnx`).

``policy.onnx`` takes ``features`` (double, one row per sample, raw and unnormalised, in
policy.json's order) and gives ``u`` (double, u(k) .. u(k+N-1) per row), the same computation
as ``Network.forward``: Sub/Mul normalisation, Gemm + Tanh per hidden layer, Gemm, Mul/Add
de-normalisation. Built with ``onnx.helper`` from the NumPy weights, so no torch is needed.

Why double: in float32 the rounding of raw inputs whose range is narrow against their value
(SOC spans a few hundredths around 0.6) is amplified by the normalisation gain; a trained
policy measured 1.0e-5 worst-case against the float64 network on 1,000 inputs, at the SPEC's
tolerance. In double the difference is ~1e-15. onnxruntime's CPU kernels for these operators
take double.

A full-operation policy folder gives two models with the same input: ``policy.onnx``, the split
network (output ``engine_torque_nm``, or ``u`` for a split trained on u), and ``mode.onnx``,
the mode network (output ``engine_on_score``, or ``engine_on_logit`` where its ``policy.json``'s
``mode_output`` is ``logit``) (``OnnxNames``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hevmpc.policies.network import Network

ONNX_FILE = "policy.onnx"
OPSET = 17
IR_VERSION = 8
"""Readable by onnxruntime 1.10 and later."""
INPUT_NAME = "features"
OUTPUT_NAME = "u"


@dataclass(frozen=True)
class OnnxNames:
    """The file, graph and output names of one exported network, and what its doc string calls it."""

    file: str
    graph: str
    output: str
    title: str


PAPER = OnnxNames(ONNX_FILE, "hevmpc_policy", OUTPUT_NAME, "DNN-MPC network")
"""The paper operation's network (SPEC: ``policy.onnx``, ``features`` in, ``u`` out)."""
FULL_SPLIT = OnnxNames(ONNX_FILE, "hevmpc_policy", "engine_torque_nm", "full-operation DNN-MPC split network")
"""A full-operation policy's split network on the engine torque (Nm, the engine on)."""
FULL_SPLIT_U = OnnxNames(ONNX_FILE, "hevmpc_policy", OUTPUT_NAME, "full-operation DNN-MPC split network")
"""A full-operation split network trained on u itself."""
FULL_MODE = OnnxNames("mode.onnx", "hevmpc_mode", "engine_on_score", "full-operation DNN-MPC mode network")
"""A full-operation policy's mode network: the engine-state score (1 on, 0 off) per step."""
FULL_MODE_LOGIT = OnnxNames(
    "mode.onnx", "hevmpc_mode", "engine_on_logit", "full-operation DNN-MPC mode network"
)
"""A mode network trained on the logistic loss: the logit of the engine-on probability per step."""


def build_model(network: Network, doc: str = "", names: OnnxNames = PAPER) -> object:
    """The network as a checked ONNX model in double (module docstring); ``doc`` is its doc string."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    def const(name: str, value: np.ndarray) -> onnx.TensorProto:
        return numpy_helper.from_array(np.asarray(value, dtype=np.float64), name)

    initializers = [
        const("x_center", network.x_center),
        const("x_gain", network.x_gain),
        const("y_inv_gain", 1.0 / network.y_gain),
        const("y_center", network.y_center),
    ]
    nodes = [
        helper.make_node("Sub", [INPUT_NAME, "x_center"], ["x_shifted"]),
        helper.make_node("Mul", ["x_shifted", "x_gain"], ["h0"]),
    ]
    n_layers = len(network.weights)
    current = "h0"
    for i, (w, b) in enumerate(zip(network.weights, network.biases, strict=True)):
        initializers += [const(f"W{i}", w), const(f"b{i}", b)]
        z = f"z{i + 1}"
        nodes.append(helper.make_node("Gemm", [current, f"W{i}", f"b{i}"], [z], transB=1))
        if i < n_layers - 1:
            nodes.append(helper.make_node("Tanh", [z], [f"h{i + 1}"]))
            current = f"h{i + 1}"
        else:
            current = z
    nodes += [
        helper.make_node("Mul", [current, "y_inv_gain"], ["u_scaled"]),
        helper.make_node("Add", ["u_scaled", "y_center"], [names.output]),
    ]
    graph = helper.make_graph(
        nodes,
        names.graph,
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.DOUBLE, ["batch", network.n_inputs])],
        [helper.make_tensor_value_info(names.output, TensorProto.DOUBLE, ["batch", network.horizon])],
        initializers,
        doc_string="inputs: " + ", ".join(network.features),
    )
    model = helper.make_model(
        graph,
        producer_name="hevmpc",
        opset_imports=[helper.make_opsetid("", OPSET)],
        doc_string=doc,
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model


def write_onnx(network: Network, directory: Path, origin: str, names: OnnxNames = PAPER) -> Path:
    """Write the network's ONNX model to ``names.file`` (``policy.onnx``) in ``directory``; its path."""
    import onnx

    path = directory / names.file
    model = build_model(network, f"{names.title} of {origin}, generated by hevmpc export", names)
    onnx.save_model(model, str(path))  # type: ignore[arg-type]
    return path
