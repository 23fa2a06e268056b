"""Drive cycles: the validated cycle type, built-in standard cycles and route drives."""

from hevmpc.cycles.cycle import Cycle

__all__ = ["Cycle"]
