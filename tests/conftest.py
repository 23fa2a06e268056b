"""Shared fixtures: the default vehicle and small synthetic cycles."""

from __future__ import annotations

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.vehicle.vehicle import Vehicle


@pytest.fixture(scope="session")
def vehicle() -> Vehicle:
    return Vehicle.default()


def urban_cycle(duration_s: int = 300, peak_mps: float = 14.0, name: str = "urban-test") -> Cycle:
    """Stop-and-go trace: trapezoidal trips of 75 s, each ending with a stop; ``duration_s`` a
    multiple of 75 ends at rest."""
    t = np.arange(duration_s + 1, dtype=float)
    period = 75.0
    phase = t % period
    v = np.clip(np.minimum(phase / 10.0, (period - 15.0 - phase) / 6.0), 0.0, 1.0) * peak_mps
    return Cycle.from_arrays(name, t, v)


@pytest.fixture(scope="session")
def urban() -> Cycle:
    return urban_cycle()


@pytest.fixture(autouse=True)
def _sigint_not_left_ignored(request):
    """Every test starts with Ctrl-C handled as Python does, and a test that leaves SIGINT ignored
    (a library's worker code run in this process) fails: later tests, and every process they
    start, would inherit the ignored signal."""
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    left = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    assert left is not signal.SIG_IGN, f"{request.node.nodeid} left SIGINT ignored"
