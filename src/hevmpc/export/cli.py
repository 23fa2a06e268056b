"""`hevmpc export`: a trained policy's network as C99 or ONNX, checked against the Python one.

The folder written holds the code (``hevmpc_policy.h`` / ``hevmpc_policy.c``, or
``policy.onnx``) and ``export.json``: the policy it came from and the parity check on 1,000
random inputs within input_ranges. An export that fails its own parity check is a fault (exit
1) and writes nothing; when gcc or onnxruntime is absent the check is recorded as skipped.
"""

from __future__ import annotations

import importlib.util
import json
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

FORMATS = ("onnx", "c")


def export_policy(policy_dir: Path, fmt: str, directory: Path) -> dict[str, Any]:
    """Write the export of ``policy_dir`` into the existing ``directory``; return export.json."""
    from hevmpc.errors import InputError
    from hevmpc.export import parity
    from hevmpc.export.c_code import write_c
    from hevmpc.export.onnx_model import write_onnx
    from hevmpc.policies.network import Network

    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    network = Network.load(policy_dir)
    data = network.info.get("training_data", {})
    data_hash = data.get("hash") if isinstance(data, dict) else None
    origin = f"{policy_dir.resolve().name} (training data {data_hash})".replace("*/", "* /")
    check: dict[str, Any]
    if fmt == "c":
        files = write_c(network, directory, origin)
        if parity.compiler() is None:
            check = {"skipped": "gcc not found"}
        else:
            with tempfile.TemporaryDirectory(prefix="hevmpc-export-") as build:
                check = parity.check_c(network, directory, Path(build))
    else:
        files = [write_onnx(network, directory, origin)]
        if importlib.util.find_spec("onnxruntime") is None:
            check = {"skipped": "onnxruntime not installed"}
        else:
            check = parity.check_onnx(network, files[0])
    if check.get("passed") is False:
        raise RuntimeError(f"exported {fmt} differs from the Python network: {check}")
    report = {
        "format": fmt,
        "files": [f.name for f in files],
        "policy": str(policy_dir),
        "weights_sha256": network.info.get("weights_sha256"),
        "features": list(network.features),
        "horizon": network.horizon,
        "parity": check,
    }
    (directory / "export.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def export_command(
    policy: Annotated[Path, typer.Option("--policy", help="Trained policy folder (hevmpc train).")],
    fmt: Annotated[str, typer.Option("--format", help="onnx or c.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (written whole or not at all).")],
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="Print nothing on success.")] = False,
) -> None:
    """Export a trained policy's network as C99 (hevmpc_policy.h/.c) or ONNX (policy.onnx)."""
    from hevmpc.errors import InputError
    from hevmpc.outputs import atomic_output_dir, check_output_dir
    from hevmpc.policies.network import Network

    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    check_output_dir(out, force=force)
    Network.load(policy)  # bad input fails before anything is written
    with atomic_output_dir(out, force=force) as tmp:
        report = export_policy(policy, fmt, tmp)
    if not quiet:
        check = report["parity"]
        verdict = (
            f"parity {check['max_abs_error']:.2g} <= {check['tolerance']:g} on {check['samples']} inputs"
            if "max_abs_error" in check
            else f"parity not checked: {check['skipped']}"
        )
        typer.echo(f"{', '.join(report['files'])}: {verdict} -> {out}")
