"""The static C of the PIL, shipped as package data, and the literals of the generated headers.

The harness (``pil_main.c``, ``pil_controller.h``), the instruction counter (``pil_count.c``)
and the ports of the policies (``pil_rule.c``, ``pil_strategy_*.c``) are plain C files in
``hevmpc/pil/c/``, compiled as they are with ``-Wall -Wextra -Werror`` by both toolchains. Only
what depends on a vehicle, a trained network or the NMPC's settings is generated, per build: the
``pil_*_data.h`` headers (through ``c_double`` and ``c_array``, so that every constant reads
back as the very double the Python policy uses), ``pil_protocol.h``, the exported network and
CasADi's solver.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from importlib import resources

C_DIRECTORY = "c"
"""Folder of the static C inside the ``hevmpc.pil`` package."""


def static_source(name: str) -> str:
    """The text of the static C file ``name`` (``pil_main.c``, ...)."""
    return resources.files("hevmpc.pil").joinpath(C_DIRECTORY, name).read_text(encoding="utf-8")


def c_double(value: float, *, infinity: bool = False) -> str:
    """A C double literal that reads back as exactly ``value``; an infinity as ``INFINITY``
    (math.h) if ``infinity``, else an error, as is NaN."""
    value = float(value)
    if infinity and math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    text = format(value, ".17g")
    if text in ("inf", "-inf", "nan"):
        raise ValueError(f"not a finite number: {value}")
    return text if any(c in text for c in ".e") else text + ".0"


def c_array(name: str, values: Iterable[float], *, infinity: bool = False) -> str:
    """``static const double name[n] = {...};``, four values a line."""
    items = [c_double(v, infinity=infinity) for v in values]
    rows = [", ".join(items[i : i + 4]) for i in range(0, len(items), 4)]
    body = ",\n    ".join(rows)
    return f"static const double {name}[{len(items)}] = {{\n    {body}\n}};\n"
