"""`hevmpc export`: a trained policy's network as C99 or ONNX, checked against the Python one.

The folder written holds the code (``hevmpc_policy.h`` / ``hevmpc_policy.c``, or
``policy.onnx``) and ``export.json``: the policy it came from and the parity check on 1,000
random inputs within input_ranges. An export that fails its own parity check is a fault (exit
1) and writes nothing; when gcc or onnxruntime is absent the check is recorded as skipped.

A full-operation policy folder (a ``mode/`` network beside the split, ``policies.neural_full``)
exports both networks, each in its own files with the same API (``hevmpc_policy.*`` /
``policy.onnx`` the split, ``hevmpc_mode.*`` / ``mode.onnx`` the mode), each checked the same
way; export.json then holds ``operation: "full"``, the two checks under ``networks`` and their
joint verdict as ``parity``. A paper policy's export is unchanged.
"""

from __future__ import annotations

import importlib.util
import json
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from hevmpc.policies.network import Network

FORMATS = ("onnx", "c")


def _origin(network: Network, folder: Path) -> str:
    """The folder's name and its training data's hash, for the files' first comment."""
    data = network.info.get("training_data", {})
    data_hash = data.get("hash") if isinstance(data, dict) else None
    return f"{folder.resolve().name} (training data {data_hash})".replace("*/", "* /")


def _export_network(
    network: Network, fmt: str, directory: Path, origin: str, role: str, mode_output: str = "score"
) -> tuple[list[Path], dict[str, Any]]:
    """Write one network's files (``role``: paper, split or mode, whose ONNX output is named by
    ``mode_output``) and check them; (files, check)."""
    from hevmpc.export import c_code, onnx_model, parity

    check: dict[str, Any]
    if fmt == "c":
        names = {"paper": c_code.PAPER, "split": c_code.split_names(network), "mode": c_code.FULL_MODE}[role]
        files = c_code.write_c(network, directory, origin, names)
        if parity.compiler() is None:
            check = {"skipped": "gcc not found"}
        else:
            with tempfile.TemporaryDirectory(prefix="hevmpc-export-") as build:
                check = parity.check_c(network, directory, Path(build), names=names)
    else:
        split = (
            onnx_model.FULL_SPLIT
            if c_code.split_names(network) is c_code.FULL_SPLIT
            else onnx_model.FULL_SPLIT_U
        )
        mode = onnx_model.FULL_MODE_LOGIT if mode_output == "logit" else onnx_model.FULL_MODE
        onnx_names = {"paper": onnx_model.PAPER, "split": split, "mode": mode}[role]
        files = [onnx_model.write_onnx(network, directory, origin, onnx_names)]
        if importlib.util.find_spec("onnxruntime") is None:
            check = {"skipped": "onnxruntime not installed"}
        else:
            check = parity.check_onnx(network, files[0])
    if check.get("passed") is False:
        raise RuntimeError(f"exported {fmt} of the {role} network differs from the Python network: {check}")
    return files, check


def load_networks(policy_dir: Path) -> dict[str, Network]:
    """The networks of a policy folder by role: ``paper``, or a full-operation folder's ``split``
    and ``mode``; a missing or broken file is an InputError naming it."""
    from hevmpc.policies.network import Network
    from hevmpc.policies.neural_full import MODE_DIR, is_full_policy

    network = Network.load(policy_dir)
    if not is_full_policy(policy_dir):
        return {"paper": network}
    return {"split": network, "mode": Network.load(policy_dir / MODE_DIR)}


def export_policy(policy_dir: Path, fmt: str, directory: Path) -> dict[str, Any]:
    """Write the export of ``policy_dir`` into the existing ``directory``; return export.json."""
    from hevmpc.errors import InputError
    from hevmpc.export import parity
    from hevmpc.policies.neural_full import MODE_DIR, MODE_OUTPUT_KEY, MODE_SOC_GAIN_KEY

    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    networks = load_networks(policy_dir)
    network = networks.get("paper") or networks["split"]
    origin = _origin(network, policy_dir)
    if "paper" in networks:
        files, check = _export_network(network, fmt, directory, origin, "paper")
        full: dict[str, Any] = {}
    else:
        mode = networks["mode"]
        files, split_check = _export_network(network, fmt, directory, origin, "split")
        mode_output = str(network.info.get(MODE_OUTPUT_KEY, "score"))
        mode_files, mode_check = _export_network(
            mode, fmt, directory, _origin(mode, policy_dir), "mode", mode_output
        )
        files += mode_files
        check = parity.combined({"split": split_check, "mode": mode_check})
        full = {
            "operation": "full",
            "networks": {
                role: {
                    "folder": str(folder),
                    "files": [f.name for f in role_files],
                    "weights_sha256": net.info.get("weights_sha256"),
                    "features": list(net.features),
                    "horizon": net.horizon,
                    "hidden_layers": net.hidden_layers,
                    **(
                        {
                            MODE_OUTPUT_KEY: mode_output,
                            # the SOC the mode network reads: soc_ref + (1 + gain)(SOC - soc_ref)
                            MODE_SOC_GAIN_KEY: float(network.info.get(MODE_SOC_GAIN_KEY, 0.0)),
                        }
                        if role == "mode"
                        else {}
                    ),
                    "parity": role_check,
                }
                for role, net, folder, role_files, role_check in (
                    ("split", network, policy_dir, files[: len(files) - len(mode_files)], split_check),
                    ("mode", mode, policy_dir / MODE_DIR, mode_files, mode_check),
                )
            },
        }
    report = {
        "format": fmt,
        "files": [f.name for f in files],
        "policy": str(policy_dir),
        "weights_sha256": network.info.get("weights_sha256"),
        "features": list(network.features),
        "horizon": network.horizon,
        "parity": check,
        **full,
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
    """Export a trained policy's network as C99 (hevmpc_policy.h/.c) or ONNX (policy.onnx); a
    full-operation policy's mode network too (hevmpc_mode.h/.c, mode.onnx)."""
    from hevmpc.errors import InputError
    from hevmpc.outputs import atomic_output_dir, check_output_dir

    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    check_output_dir(out, force=force)
    load_networks(policy)  # bad input fails before anything is written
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
