"""The static C of the PIL, shipped as package data, and the literals of the generated headers.

The harness (``pil_main.c``, ``pil_controller.h``), the instruction counter (``pil_count.c``)
and the ports of the policies (``pil_rule.c``, ``pil_strategy_*.c``, the NMPC ports' shared
``pil_nmpc_common.c``) are plain C files in ``hevmpc/pil/c/``, compiled as they are with
``-Wall -Wextra -Werror`` by both toolchains. Only what depends on a vehicle, a trained network
or the NMPC's settings is generated, per build: the ``pil_*_data.h`` headers (through
``c_double`` and ``c_array``, so that every constant reads back as the very double the Python
policy uses), ``pil_protocol.h``, the exported network and CasADi's solver.
"""

from __future__ import annotations

from importlib import resources

# the literals are shared with the policies' in-process C (``hevmpc.policies.c_sources``)
from hevmpc.policies.c_sources import c_array, c_double

__all__ = ["C_DIRECTORY", "c_array", "c_double", "static_source"]

C_DIRECTORY = "c"
"""Folder of the static C inside the ``hevmpc.pil`` package."""


def static_source(name: str) -> str:
    """The text of the static C file ``name`` (``pil_main.c``, ...)."""
    return resources.files("hevmpc.pil").joinpath(C_DIRECTORY, name).read_text(encoding="utf-8")
