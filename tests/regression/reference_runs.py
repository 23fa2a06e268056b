"""The stored reference runs: which strategies on which cycles, what is kept, how close is equal.

Each strategy of ``STRATEGIES`` drives each cycle of ``CYCLES`` on the default vehicle from
SOC_ref with its default settings (the NMPC's wall-time cap aside: see ``make``); ``COLUMNS`` of
the trajectory are stored in ``references/CYCLE_STRATEGY.npz``. ``test_reference_trajectories``
compares a fresh run with them to ``TOLERANCES``; ``tools/regenerate_references.py`` rewrites
them. Both import this module, so the two cannot disagree on what a reference run is.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tests.conftest import urban_cycle

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies import make_policy
from hevmpc.policies.base import Policy
from hevmpc.policies.nmpc_settings import default_nmpc_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

REFERENCE_DIR = Path(__file__).parent / "references"
COLUMNS = ("u", "soc", "fuel_rate_gps")
UDDS_PIECE_S = 360
"""The first 6 min of UDDS: its first hill and the high-speed part of the second."""


def udds_piece() -> Cycle:
    udds = standard_cycle("udds")
    n = UDDS_PIECE_S + 1
    return Cycle.from_arrays(
        f"udds-0-{UDDS_PIECE_S}", udds.time_s[:n], udds.speed_mps[:n], udds.grade_pct[:n]
    )


def urban() -> Cycle:
    """Four stop-and-go trips of 75 s to 14 m/s (``tests.conftest.urban_cycle``)."""
    return urban_cycle(300, 14.0, "urban-300")


CYCLES: dict[str, Callable[[], Cycle]] = {"udds": udds_piece, "urban": urban}
STRATEGIES = ("rule", "ecms", "aecms", "nmpc", "dp")
NMPC_TIME_CAP_S = 60.0
"""The NMPC's ``max_solve_time_s`` in a reference run: the default (0.5 s) would let a loaded
machine turn a slow solve into a fallback, and the reference would depend on the machine's load."""


@dataclass(frozen=True)
class Tolerance:
    """Largest accepted |fresh - stored|, per column, and on the total fuel relative to it."""

    u: float
    soc: float
    fuel_rate_gps: float
    fuel_total_rel: float

    def of(self, column: str) -> float:
        return float(getattr(self, column))


EXACT = Tolerance(u=1e-12, soc=1e-12, fuel_rate_gps=1e-12, fuel_total_rel=1e-12)
"""Rule and DP: closed-form arithmetic and a grid search; run to run they repeat bit for bit."""
TOLERANCES: dict[str, Tolerance] = {
    "rule": EXACT,
    "dp": EXACT,
    # a grid minimisation of NumPy expressions: equal bits here, 1e-9 for another BLAS or CPU
    "ecms": Tolerance(u=1e-9, soc=1e-9, fuel_rate_gps=1e-9, fuel_total_rel=1e-9),
    "aecms": Tolerance(u=1e-9, soc=1e-9, fuel_rate_gps=1e-9, fuel_total_rel=1e-9),
    # the solvers' tolerance (tol_pr, tol_du, acceptance_tolerance) on u, and what it moves the
    # SOC and the fuel by
    "nmpc": Tolerance(u=1e-6, soc=1e-8, fuel_rate_gps=1e-5, fuel_total_rel=1e-8),
}

Columns = dict[str, NDArray[np.float64]]


def make(strategy: str, vehicle: Vehicle, cycle: Cycle) -> Policy:
    """The strategy as the reference runs it."""
    if strategy == "dp":
        return make_policy("dp", vehicle, cycle=cycle)
    if strategy == "nmpc":
        settings = default_nmpc_settings().model_copy(update={"max_solve_time_s": NMPC_TIME_CAP_S})
        return make_policy("nmpc", vehicle, settings=settings)
    return make_policy(strategy, vehicle)


def run(strategy: str, cycle_name: str, vehicle: Vehicle) -> tuple[Columns, dict[str, object]]:
    """A fresh reference run: ``COLUMNS`` of the trajectory, and what made it (the policy's
    ``describe()``, the vehicle's content hash)."""
    cycle = CYCLES[cycle_name]()
    policy = make(strategy, vehicle, cycle)
    trajectory = simulate(cycle, policy, vehicle=vehicle)
    columns = {name: np.asarray(trajectory[name], dtype=np.float64) for name in COLUMNS}
    about: dict[str, object] = {
        "strategy": strategy,
        "cycle": cycle.name,
        "steps": trajectory.steps,
        "vehicle_sha256": vehicle.content_hash,
        "policy": json.loads(json.dumps(policy.describe(), default=str)),
    }
    return columns, about


def differences(fresh: Columns, stored: Columns) -> dict[str, float]:
    """Largest |fresh - stored| per column (inf if the lengths differ or only one is NaN), and
    ``fuel_total_rel``: the total fuel's change relative to the stored total."""
    out: dict[str, float] = {}
    for name in COLUMNS:
        a, b = fresh[name], stored[name]
        if a.shape != b.shape:
            out[name] = float("inf")
            continue
        diff = np.abs(a - b)
        diff[np.isnan(a) & np.isnan(b)] = 0.0
        out[name] = float(np.max(np.where(np.isnan(diff), np.inf, diff), initial=0.0))
    total_fresh, total_stored = float(np.sum(fresh["fuel_rate_gps"])), float(np.sum(stored["fuel_rate_gps"]))
    out["fuel_total_rel"] = abs(total_fresh - total_stored) / max(abs(total_stored), 1e-300)
    return out


def beyond(tolerance: Tolerance, diffs: dict[str, float]) -> dict[str, float]:
    """The differences larger than ``tolerance`` allows (empty: equal)."""
    return {name: d for name, d in diffs.items() if not d <= tolerance.of(name)}


def path(strategy: str, cycle_name: str) -> Path:
    return REFERENCE_DIR / f"{cycle_name}_{strategy}.npz"


def save(columns: Columns, strategy: str, cycle_name: str, about: dict[str, object]) -> Path:
    """Write a reference (compressed), with ``about`` (how it was made) as JSON beside the columns."""
    target = path(strategy, cycle_name)
    target.parent.mkdir(parents=True, exist_ok=True)
    arrays = {name: columns[name] for name in COLUMNS}
    np.savez_compressed(target, **arrays, about=np.array(json.dumps(about, sort_keys=True)))
    return target


def load(strategy: str, cycle_name: str) -> tuple[Columns, dict[str, object]]:
    with np.load(path(strategy, cycle_name), allow_pickle=False) as data:
        columns = {name: data[name] for name in COLUMNS}
        about = json.loads(str(data["about"]))
    return columns, about
