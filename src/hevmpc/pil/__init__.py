"""Processor-in-the-loop: the controllers as plain C, run as their own process in the Python loop.

The rule, DNN-MPC and NMPC are C99: static ports shipped as package data (``c/``, read by
``c_files``) around generated constants and code (``c_rule``, ``c_dnn``, ``c_nmpc``, which read
the policies' public calibration and ``NmpcSolver.codegen()``), built for the host and for an
ARM Cortex-A9 (``toolchain``; run under ``qemu-arm -cpu cortex-a9``), and driven by the one
simulator through ``PilPolicy``, one observation and one decision per step over a pipe
(``protocol``, ``process``). Per step the target reports its own wall time; on the emulated
Cortex-A9 the executed instructions are counted exactly (``counting``). ``run_pil`` (``run``)
does it all and returns a ``PilReport`` (``report``: ``pil.json`` and the traces); ``hevmpc pil``
is ``cli.pil_command``. On a full-operation vehicle the rule and the DNN-MPC are their
full-operation ports, on the plant's rules of that operation (``c_full``). See docs/pil.md.
"""

from hevmpc.pil.report import PilReport, StrategyResult
from hevmpc.pil.run import run_pil

__all__ = ["PilReport", "StrategyResult", "run_pil"]
