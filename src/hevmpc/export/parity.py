"""Parity of an exported policy with the Python network: C through gcc and ctypes, ONNX through
onnxruntime, on random inputs drawn uniformly within the policy's input_ranges."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.policies.network import Network
from hevmpc.policies.network_c import PAPER, SOURCE, CNetwork

FloatArray = NDArray[np.float64]

C_TOLERANCE = 1e-9
ONNX_TOLERANCE = 1e-5
PARITY_SAMPLES = 1000
GCC_FLAGS = ("-std=c99", "-O2", "-shared", "-fPIC", "-Wall", "-Wextra", "-pedantic", "-Werror")


def random_inputs(network: Network, n: int, rng: np.random.Generator) -> FloatArray:
    """``n`` raw feature rows drawn uniformly within the network's ``input_ranges``."""
    lo, hi = network.input_ranges[:, 0], network.input_ranges[:, 1]
    return lo + (hi - lo) * rng.random((n, network.n_inputs))


def compiler() -> str | None:
    """Path of gcc on ``PATH``, or None."""
    return shutil.which("gcc")


def compile_c(
    source_dir: Path, build_dir: Path, name: str = "libhevmpc_policy.so", source: str = SOURCE
) -> Path:
    """Build the exported C (``source``, default ``hevmpc_policy.c``) into a shared library with
    gcc (C99, libm only)."""
    gcc = compiler()
    if gcc is None:
        raise RuntimeError("gcc not found")
    library = build_dir / name
    command = [gcc, *GCC_FLAGS, "-o", str(library), str(source_dir / source), "-lm"]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"gcc failed ({' '.join(command)}):\n{done.stderr}")
    return library


class CPolicy:
    """``hevmpc_policy_eval`` (or ``function``) of a compiled library, called through ctypes."""

    def __init__(self, library: Path, n_in: int, n_out: int, function: str = PAPER.function) -> None:
        self._lib = ctypes.CDLL(str(library))
        self.eval = getattr(self._lib, function)
        self.eval.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
        self.eval.restype = None
        self.n_in, self.n_out = n_in, n_out
        self.in_buffer = (ctypes.c_double * n_in)()
        self.out_buffer = (ctypes.c_double * n_out)()

    def __call__(self, x: FloatArray) -> FloatArray:
        """The library's outputs for each row of ``x`` (one call a row), shape (rows, ``n_out``)."""
        rows = np.atleast_2d(np.asarray(x, dtype=np.float64))
        out = np.empty((rows.shape[0], self.n_out))
        for k, row in enumerate(rows):
            self.in_buffer[:] = row.tolist()
            self.eval(self.in_buffer, self.out_buffer)
            out[k] = self.out_buffer[:]
        return out


def onnx_runner(path: Path) -> Callable[[FloatArray], FloatArray]:
    """A function evaluating the ONNX file with onnxruntime on the CPU, all rows of ``x`` at once."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name

    def run(x: FloatArray) -> FloatArray:
        rows = np.atleast_2d(np.asarray(x, dtype=np.float64))
        return np.asarray(session.run(None, {name: rows})[0], dtype=np.float64)

    return run


def _report(reference: FloatArray, other: FloatArray, tolerance: float, how: str) -> dict[str, Any]:
    error = float(np.max(np.abs(reference - other)))
    return {
        "samples": int(reference.shape[0]),
        "max_abs_error": error,
        "tolerance": tolerance,
        "passed": bool(error <= tolerance),
        "checked_with": how,
    }


def check_c(
    network: Network,
    source_dir: Path,
    build_dir: Path,
    n: int = PARITY_SAMPLES,
    seed: int = 0,
    names: CNetwork = PAPER,
) -> dict[str, Any]:
    """Compile the exported C (of ``names``) and compare it with ``Network.forward`` on ``n``
    random inputs; the report: largest absolute error, tolerance, passed."""
    library = compile_c(source_dir, build_dir, f"lib{names.prefix}.so", names.source)
    x = random_inputs(network, n, np.random.default_rng(seed))
    c_out = CPolicy(library, network.n_inputs, network.horizon, names.function)(x)
    return _report(network.forward(x), c_out, C_TOLERANCE, "gcc " + " ".join(GCC_FLAGS) + " -lm, ctypes")


def check_onnx(network: Network, path: Path, n: int = PARITY_SAMPLES, seed: int = 0) -> dict[str, Any]:
    """Compare the ONNX model (onnxruntime) with ``Network.forward`` on ``n`` random inputs; the
    report: largest absolute error, tolerance, passed."""
    import onnxruntime as ort

    x = random_inputs(network, n, np.random.default_rng(seed))
    return _report(network.forward(x), onnx_runner(path)(x), ONNX_TOLERANCE, f"onnxruntime {ort.__version__}")


def combined(checks: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One verdict over the checks of several networks (a full-operation policy's split and mode):
    the largest error, every sample counted, passed if each passed; skipped if any was."""
    skipped = [c["skipped"] for c in checks.values() if "skipped" in c]
    if skipped:
        return {"skipped": skipped[0]}
    return {
        "samples": sum(int(c["samples"]) for c in checks.values()),
        "max_abs_error": max(float(c["max_abs_error"]) for c in checks.values()),
        "tolerance": min(float(c["tolerance"]) for c in checks.values()),
        "passed": all(bool(c["passed"]) for c in checks.values()),
        "checked_with": next(iter(checks.values()))["checked_with"],
    }
