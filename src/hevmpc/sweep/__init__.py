"""Design studies: a vehicle's variants x cycles x strategies, locally or on a Dask cluster.

``load_sweep`` reads and validates a sweep file (SPEC "Sweeps"), building every variant before
any work; ``run_sweep`` runs its jobs, resumably, into a results folder; ``write_report`` draws
the figures and writes the report beside the results. ``hevmpc sweep`` is the command. The names
load lazily, so that the command line's start does not import pandas and matplotlib for them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hevmpc.sweep.config import Sweep, Variant, load_sweep
    from hevmpc.sweep.figures import write_report
    from hevmpc.sweep.run import run_sweep, timing_columns

_EXPORTS = {
    "Sweep": "hevmpc.sweep.config",
    "Variant": "hevmpc.sweep.config",
    "load_sweep": "hevmpc.sweep.config",
    "write_report": "hevmpc.sweep.figures",
    "run_sweep": "hevmpc.sweep.run",
    "timing_columns": "hevmpc.sweep.run",
}


def __getattr__(name: str) -> Any:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'hevmpc.sweep' has no attribute {name!r}") from None
    return getattr(importlib.import_module(module), name)


__all__ = ["Sweep", "Variant", "load_sweep", "run_sweep", "timing_columns", "write_report"]
