"""Design studies: a vehicle's variants x cycles x strategies, locally or on a Dask cluster.

``load_sweep`` reads and validates a sweep file (SPEC "Sweeps"), building every variant before
any work; ``run_sweep`` runs its jobs, resumably, into a results folder; ``write_report`` draws
the figures and writes the report beside the results. ``hevmpc sweep`` is the command.
"""

from hevmpc.sweep.config import Sweep, Variant, load_sweep
from hevmpc.sweep.figures import write_report
from hevmpc.sweep.run import run_sweep, timing_columns

__all__ = ["Sweep", "Variant", "load_sweep", "run_sweep", "timing_columns", "write_report"]
