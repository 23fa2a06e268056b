"""The fair reference of every run: the DP held to the run's own final SOC (SPEC "Fair comparison").

A strategy that ends a drive with more charge than it started with has bought that charge with
fuel; a strategy that ends with less has borrowed it. Instead of pricing the difference at an
assumed rate (``fuel_kg_soc_corrected``), the run is compared with the DP optimum of the same
cycle, vehicle and initial SOC whose final SOC is held (hard) at the run's own final SOC:

    vs_dp_eq_pct = 100 x (fuel_kg / dp_eq_fuel_kg - 1).

No strategy can be below it by more than the DP's grid error (``docs/dp.md``, "Grid error"), so
a negative figure beyond that tolerance is a bug. One ``DpProblem`` per cycle serves every
target; solved references are cached on disk by cycle, vehicle, SOCs and grid
(``$HEVMPC_CACHE_DIR/dp-reference``), so a rerun of a study or a CLI call costs nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from hevmpc import __version__
from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.full import FullDpInfeasibleError, FullDpProblem
from hevmpc.dp.settings import DpSettings, default_dp_settings, with_overrides
from hevmpc.dp.solver import DpInfeasibleError, DpProblem
from hevmpc.vehicle.vehicle import Vehicle

GRID_TOLERANCE_PCT = 0.025
"""How far a strategy may legitimately fall below the reference: the DP's grid error. Measured by
``benchmarks/bench_dp_grid.py``: the 401 x 101 grid's fuel exceeds the 1601 x 201 grid's by at most
0.012 % (UDDS, WLTC3, two route drives, final SOC 0.60-0.66); twice that bounds the rest."""
CACHE_ENV = "HEVMPC_CACHE_DIR"
CACHE_SUBDIR = "dp-reference"
_SOURCE_PACKAGES = ("dp", "vehicle")
"""The code a reference depends on (its key hashes their sources)."""


@dataclass(frozen=True)
class DpReference:
    """The DP optimum of one cycle from ``soc0`` with its final SOC held at ``soc_target``."""

    fuel_kg: float
    soc_target: float
    soc_final: float
    """The DP's own final SOC (at or a grid error above the target)."""
    soc_points: int
    split_points: int
    solve_s: float

    def keys(self, fuel_kg: float) -> dict[str, Any]:
        """The ``summary.json`` keys of a run that burned ``fuel_kg``."""
        return {
            "dp_eq_fuel_kg": self.fuel_kg,
            "vs_dp_eq_pct": 100.0 * (fuel_kg / self.fuel_kg - 1.0),
            "dp_eq_soc_final": self.soc_final,
            "dp_eq_grid": [self.soc_points, self.split_points],
        }


FULL_REFERENCE_PENALTY = 10.0
"""Full operation: the final SOC is held by a steep penalty instead of the hard condition. The
full DP has no boundary line, so a hard target is kept conservatively by one grid cell per step
and overshoots it (UDDS, target 0.599 at 401 points: ends at 0.6053, +1.2 % fuel); x10 ends
within 0.002 of it (docs/dp.md, "Full operation"), and moving the penalty's target by the miss
brings its own final SOC within ``FULL_TARGET_TOLERANCE`` of the run's (``_solve_to``)."""


def reference_settings(settings: DpSettings | None = None, vehicle: Vehicle | None = None) -> DpSettings:
    """The DP settings of a reference: the given (or default) grid on the plant, final SOC hard
    (in full operation a steep penalty, ``FULL_REFERENCE_PENALTY``)."""
    base = settings or default_dp_settings()
    if vehicle is not None and vehicle.params.operation.mode == "full":
        return with_overrides(
            base, model="plant", final_soc_method="penalty", penalty_factor=FULL_REFERENCE_PENALTY
        )
    return with_overrides(base, model="plant", final_soc_method="hard")


def cache_dir() -> Path:
    """Folder of the cached references: ``dp-reference`` in ``$HEVMPC_CACHE_DIR`` or ``~/.cache/hevmpc``."""
    env = os.environ.get(CACHE_ENV)
    base = Path(env) if env else Path.home() / ".cache" / "hevmpc"
    return base / CACHE_SUBDIR


def _source_hash() -> str:
    digest = hashlib.sha256(__version__.encode())
    root = Path(__file__).resolve().parent.parent
    for package in _SOURCE_PACKAGES:
        for path in sorted((root / package).glob("*.py")) + sorted((root / package).glob("*.toml")):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def reference_key(
    vehicle: Vehicle, cycle: Cycle, soc0: float, soc_target: float, settings: DpSettings
) -> str:
    """Cache key of a reference: a hash of the dp and vehicle sources, parameters, cycle, SOCs and grid."""
    digest = hashlib.sha256()
    digest.update(_source_hash().encode())
    digest.update(vehicle.content_hash.encode())
    for values in (cycle.time_s, cycle.speed_mps, cycle.grade_pct):
        digest.update(values.tobytes())
    digest.update(json.dumps([repr(float(soc0)), repr(float(soc_target))]).encode())
    digest.update(json.dumps(settings.model_dump(mode="json"), sort_keys=True).encode())
    return digest.hexdigest()[:32]


def _read_cache(key: str) -> DpReference | None:
    path = cache_dir() / f"{key}.json"
    try:
        return DpReference(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _write_cache(key: str, reference: DpReference) -> None:
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}.", dir=folder)
        with os.fdopen(fd, "w") as f:
            json.dump(asdict(reference), f)
        os.replace(tmp, folder / f"{key}.json")
    except OSError:
        pass  # a cache that cannot be written only costs time


def dp_references(
    vehicle: Vehicle,
    cycle: Cycle,
    soc0: float,
    targets: list[float],
    *,
    settings: DpSettings | None = None,
    use_cache: bool = True,
) -> list[DpReference | None]:
    """The reference for each final SOC in ``targets`` (None where no split sequence reaches it,
    e.g. after a run that left the SOC bounds). The cycle's tables are built once."""
    s = reference_settings(settings, vehicle)
    out: list[DpReference | None] = []
    problem: DpProblem | FullDpProblem | None = None
    for target in targets:
        key = reference_key(vehicle, cycle, soc0, target, s)
        cached = _read_cache(key) if use_cache else None
        if cached is not None:
            out.append(cached)
            continue
        problem = problem or _problem(vehicle, cycle, s)
        try:
            result = _solve_to(problem, soc0, target)
        except (DpInfeasibleError, FullDpInfeasibleError):
            out.append(None)
            continue
        reference = DpReference(
            fuel_kg=result.fuel_kg,
            soc_target=float(target),
            soc_final=result.soc_final,
            soc_points=s.soc_points,
            split_points=s.split_points,
            solve_s=result.solve_time_s,
        )
        if use_cache:
            _write_cache(key, reference)
        out.append(reference)
    return out


FULL_TARGET_TOLERANCE = 2e-4
"""Full operation: how close the reference's own final SOC must come to the run's (the penalty's
target is moved until it does, at most ``FULL_TARGET_ITERATIONS`` times)."""
FULL_TARGET_ITERATIONS = 4


def _solve_to(problem: DpProblem | FullDpProblem, soc0: float, target: float) -> Any:
    """The DP from ``soc0`` ending at ``target``. In full operation the penalty's target is moved
    by the miss until the DP's own final SOC is within ``FULL_TARGET_TOLERANCE`` of ``target``
    (the miss shifts nearly one to one): the result nearest it."""
    result = problem.solve(soc0, soc_target=target)
    if isinstance(problem, DpProblem):
        return result
    b = problem.vehicle.params.battery
    aim = target
    for _ in range(FULL_TARGET_ITERATIONS):
        miss = result.soc_final - target
        if abs(miss) <= FULL_TARGET_TOLERANCE:
            break
        aim = min(max(aim - miss, b.soc_lower), b.soc_upper)
        try:
            again = problem.solve(soc0, soc_target=aim)
        except FullDpInfeasibleError:
            break
        if abs(again.soc_final - target) >= abs(miss):
            break
        result = again
    return result


def _problem(vehicle: Vehicle, cycle: Cycle, settings: DpSettings) -> DpProblem | FullDpProblem:
    """The DP of the vehicle's operation: SOC only (the paper's), or SOC x engine state (full)."""
    if vehicle.params.operation.mode == "full":
        return FullDpProblem(vehicle, cycle, settings)
    return DpProblem(vehicle, cycle, settings)


def dp_reference(
    vehicle: Vehicle,
    cycle: Cycle,
    soc0: float,
    soc_target: float,
    *,
    settings: DpSettings | None = None,
    use_cache: bool = True,
) -> DpReference | None:
    """The DP optimum of ``cycle`` from ``soc0`` with its final SOC held at ``soc_target``."""
    return dp_references(vehicle, cycle, soc0, [soc_target], settings=settings, use_cache=use_cache)[0]


def add_reference(summary: dict[str, Any], reference: DpReference | None) -> dict[str, Any]:
    """``summary`` with the reference's keys (None values where there is no reference)."""
    if reference is None:
        return {**summary, "dp_eq_fuel_kg": None, "vs_dp_eq_pct": None, "dp_eq_soc_final": None}
    return {**summary, **reference.keys(summary["fuel_kg"])}
