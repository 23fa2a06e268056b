"""Processor-in-the-loop: the controllers as plain C, run as their own process in the Python loop.

The rule, DNN-MPC and NMPC are generated as C99 (``c_rule``, ``c_dnn``, ``c_nmpc``), built for
the host and for an ARM Cortex-A9 (``toolchain``; run under ``qemu-arm -cpu cortex-a9``), and
driven by the one simulator through ``PilPolicy``, one observation and one decision per step over
a pipe (``protocol``, ``process``). Per step the target reports its own wall time; on the
emulated Cortex-A9 the executed instructions are counted exactly (``counting``). ``run_pil``
does it all and returns a ``PilReport`` (``pil.json``); ``hevmpc pil`` is ``cli.pil_command``.
See docs/pil.md.
"""

from hevmpc.pil.run import PilReport, StrategyResult, run_pil

__all__ = ["PilReport", "StrategyResult", "run_pil"]
