"""One DP study of a cycle: the optimum, its replay through the simulator, lambda and the files.

``run_dp`` is what ``hevmpc dp`` and the pipeline call; ``DpRun.save`` writes the folder
(SPEC ``hevmpc dp``): ``summary.json`` (the simulate keys for the replay, strategy ``dp``, plus
``dp_*`` keys), ``trace.csv``, ``lambda.json`` (the default form, ``EquivalenceFactor``),
``lambda_fits.json`` (both forms with residuals, and the averaged profile), ``costtogo.npz`` and
the figures ``costtogo.png`` and ``lambda.png``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc import __version__
from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.full import FullDpPolicy, FullDpProblem, full_costate_along
from hevmpc.dp.lambda_fit import (
    LambdaFit,
    LambdaProfile,
    costate_along,
    costate_factor,
    fit_all,
    lambda_profile,
    write_fits_json,
)
from hevmpc.dp.policy import DpPolicy
from hevmpc.dp.settings import DpSettings, default_dp_settings
from hevmpc.dp.solver import DpProblem, DpResult
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.sim.simulator import simulate
from hevmpc.sim.trajectory import Trajectory
from hevmpc.vehicle.vehicle import Vehicle

G_PER_KG = 1000.0
VEHICLE_KEY = "vehicle_sha256"
"""The key of ``EquivalenceFactor.source`` naming the vehicle a lambda was made for."""


@dataclass(frozen=True)
class DpRun:
    """One DP study of a cycle: the optimum, its replay, the lambda profile and fits, the co-state lambda."""

    result: DpResult
    trajectory: Trajectory
    """The DP policy replayed through the simulator on the plant."""
    profile: LambdaProfile
    fits: dict[str, LambdaFit]
    default_form: str
    costate: EquivalenceFactor
    """The charge-sustaining lambda of this cycle (``costate_factor`` of its optimum)."""
    method: str = "costate"

    @property
    def equivalence_factor(self) -> EquivalenceFactor:
        """What ``lambda.json`` holds: the co-state lambda (``lambda_method = "costate"``) or the
        averaged-profile fit in the default form (``average_drive``)."""
        return self.costate if self.method == "costate" else self.fits[self.default_form].factor

    def summary(self) -> dict[str, Any]:
        """The replay's summary keys, the DP's ``dp_*`` keys, replay fuel less DP fuel (kg), the lambda."""
        s = self.trajectory.summary()
        s.update(self.result.summary())
        s["dp_replay_fuel_difference_kg"] = s["fuel_kg"] - self.result.fuel_kg
        f = self.equivalence_factor
        s["lambda"] = {
            "form": f.form,
            "lambda0": f.lambda0,
            "kb": f.kb,
            "ka": f.ka,
            "soc_ref": f.soc_ref,
            "residual_rms": f.residual_rms,
        }
        return s

    def save(self, out_dir: str | Path, *, figures: bool = True) -> None:
        """Write the study's folder (module docstring); ``figures=False`` leaves out the two PNGs."""
        out = Path(out_dir)
        self.trajectory.save(out)
        (out / "summary.json").write_text(json.dumps(self.summary(), indent=2) + "\n")
        self.equivalence_factor.to_json(out / "lambda.json")
        for form, fit in self.fits.items():
            fit.factor.to_json(out / f"lambda_{form}.json")
        write_fits_json(out / "lambda_fits.json", self.fits, self.profile, self.default_form)
        self.result.save_npz(out / "costtogo.npz")
        if figures:
            from hevmpc.dp.figures import plot_cost_to_go, plot_lambda

            plot_cost_to_go(self.result, out / "costtogo.png")
            plot_lambda(self.profile, self.fits, self.default_form, out / "lambda.png")


def lambda_source(result: DpResult, cycle: Cycle, vehicle: Vehicle | None = None) -> dict[str, Any]:
    """Where a fit comes from: cycle, vehicle, model, grid, final condition, code version."""
    s = result.settings
    return {
        **({"vehicle": vehicle.params.name, VEHICLE_KEY: vehicle.content_hash} if vehicle else {}),
        "cycle": cycle.name,
        "cycle_source": cycle.source,
        "duration_s": cycle.duration_s,
        "distance_km": round(cycle.distance_km, 4),
        "model": s.model,
        "soc_points": s.soc_points,
        "split_points": s.split_points,
        "final_soc_method": s.final_soc_method,
        "penalty_factor": s.penalty_factor,
        "soc0": result.soc0,
        "dp_fuel_kg": result.fuel_kg,
        "hevmpc_version": __version__,
    }


def equivalence_from_result(
    result: DpResult, cycle: Cycle, settings: DpSettings | None = None, vehicle: Vehicle | None = None
) -> tuple[LambdaProfile, dict[str, LambdaFit]]:
    """Eq. 6 profile of a DP result and both fits (SOC_ref = the DP's initial SOC, as the paper)."""
    s = settings or result.settings
    profile = lambda_profile(result, s.lambda_min_valid_fraction)
    fits = fit_all(profile, result.soc_target, s.lambda_fit_soc_range, lambda_source(result, cycle, vehicle))
    return profile, fits


def run_dp(
    vehicle: Vehicle,
    cycle: Cycle,
    *,
    soc0: float | None = None,
    soc_target: float | None = None,
    settings: DpSettings | None = None,
) -> DpRun:
    """Solve the DP of ``cycle`` (final SOC at ``soc_target``, default ``soc0``), replay it
    through the simulator and fit lambda."""
    settings = settings or default_dp_settings()
    problem = DpProblem(vehicle, cycle, settings)
    result = problem.solve(soc0, soc_target=soc_target)
    policy = DpPolicy(vehicle, problem=problem, result=result)
    trajectory = simulate(cycle, policy, soc0=result.soc0, vehicle=vehicle)
    profile, fits = equivalence_from_result(result, cycle, settings, vehicle)
    costate = costate_along(result)
    costate_lam = costate_factor(
        {cycle.name: float(np.nanmedian(costate))},
        settings.lambda_restoring_slope_g,
        result.soc_target,
        lambda_source(result, cycle, vehicle),
    )
    return DpRun(result, trajectory, profile, fits, settings.lambda_form, costate_lam, settings.lambda_method)


def dp_study(
    cycle: Cycle,
    out_dir: str | Path,
    *,
    vehicle: Vehicle | None = None,
    soc0: float | None = None,
    soc_points: int | None = None,
    split_points: int | None = None,
    form: str | None = None,
    settings: DpSettings | None = None,
) -> dict[str, Any]:
    """``run_dp`` and ``DpRun.save`` into ``out_dir`` (the pipeline's DP stage); returns the summary.
    Grid sizes and the lambda form override ``settings`` (default: ``default_dp.toml``)."""
    from hevmpc.dp.settings import with_overrides

    s = with_overrides(
        settings or default_dp_settings(), soc_points=soc_points, split_points=split_points, lambda_form=form
    )
    vehicle = vehicle or Vehicle.default()
    if vehicle.params.operation.mode == "full":
        return full_dp_study(cycle, out_dir, vehicle, soc0=soc0, settings=s)
    run = run_dp(vehicle, cycle, soc0=soc0, settings=s)
    run.save(out_dir)
    return run.summary()


def full_dp_study(
    cycle: Cycle,
    out_dir: str | Path,
    vehicle: Vehicle,
    *,
    soc0: float | None = None,
    settings: DpSettings | None = None,
) -> dict[str, Any]:
    """``dp_study`` in full operation: the full DP (SOC x engine state) of ``cycle`` replayed
    through the simulator, its trace and ``summary.json`` in ``out_dir``. The paper's averaged-
    profile lambda fits have no counterpart here (a full study's lambda is the co-state,
    ``costate_lambda``)."""
    policy = FullDpPolicy(vehicle, cycle, soc0, settings)
    trajectory = simulate(cycle, policy, soc0=policy.result.soc0, vehicle=vehicle)
    out = Path(out_dir)
    trajectory.save(out)
    summary = {**trajectory.summary(), **policy.result.summary()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def costate_lambda(
    vehicle: Vehicle,
    cycles: list[Cycle],
    *,
    settings: DpSettings | None = None,
    soc_ref: float | None = None,
) -> tuple[EquivalenceFactor, dict[str, Any]]:
    """The charge-sustaining lambda of a set of drives (``costate_factor``): each drive's DP from
    SOC_ref back to SOC_ref (the settings' final condition: with ``penalty`` J is finite on the
    whole grid, so the co-state exists on every step; ``hard`` gives the same within 0.1 g), the
    median co-state along its optimum. Returns the factor and a per-drive table (fuel, co-state
    median and 10-90 % range)."""
    from hevmpc.dp.settings import with_overrides

    s = with_overrides(settings or default_dp_settings(), model="plant")
    ref = vehicle.params.battery.soc_reference if soc_ref is None else float(soc_ref)
    medians: dict[str, float] = {}
    table: dict[str, Any] = {}
    full = vehicle.params.operation.mode == "full"
    for cycle in cycles:
        if full:  # the full operation's DP: SOC x engine state
            problem = FullDpProblem(vehicle, cycle, s)
            result: Any = problem.solve(ref)
            costate = full_costate_along(problem, result)
        else:
            result = DpProblem(vehicle, cycle, s).solve(ref)
            costate = costate_along(result)
        costate = costate[np.isfinite(costate)]
        if costate.size == 0:
            raise ValueError(f"cycle {cycle.name!r}: no step with a finite co-state along the DP optimum")
        medians[cycle.name] = float(np.median(costate))
        table[cycle.name] = {
            "dp_fuel_kg": result.fuel_kg,
            "costate_median_g": medians[cycle.name],
            "costate_p10_g": float(np.percentile(costate, 10)),
            "costate_p90_g": float(np.percentile(costate, 90)),
        }
    source = {
        "vehicle": vehicle.params.name,
        VEHICLE_KEY: vehicle.content_hash,
        "drives": len(cycles),
        "operation": vehicle.params.operation.mode,
        "soc_points": s.soc_points,
        "split_points": s.split_points,
        "final_soc_method": s.final_soc_method,
        "soc0": ref,
        "hevmpc_version": __version__,
    }
    return costate_factor(medians, s.lambda_restoring_slope_g, ref, source), table


LAMBDA_CACHE_SUBDIR = "lambda"


def vehicle_lambda(vehicle: Vehicle) -> EquivalenceFactor:
    """This vehicle's co-state lambda on the default route's built-in trained drives (what the
    default study's lambda is for the default vehicle), cached by the vehicle's content hash
    (``$HEVMPC_CACHE_DIR/lambda``): about ten seconds the first time."""
    from hevmpc.cycles.route.builtin import builtin_trained_drives
    from hevmpc.dp.reference import cache_dir

    path = cache_dir().parent / LAMBDA_CACHE_SUBDIR / f"{vehicle.content_hash[:32]}.json"
    if path.is_file():
        return EquivalenceFactor.from_json(path)
    factor, _ = costate_lambda(vehicle, builtin_trained_drives())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        factor.to_json(tmp)
        tmp.replace(path)
    except OSError:
        pass  # a cache that cannot be written only costs time
    return factor


DERIVED_LAMBDA_ORIGIN = "derived for this vehicle (DP co-state, default route's trained drives)"


def nmpc_lambda(vehicle: Vehicle, lambda_file: str | Path | None) -> tuple[EquivalenceFactor, str]:
    """The NMPC's lambda for ``vehicle`` and where it came from: ``lambda_file`` (made for this
    vehicle), else the packaged one for the default vehicle, else one derived for this vehicle
    (``vehicle_lambda``, ``DERIVED_LAMBDA_ORIGIN``)."""
    from hevmpc.policies.nmpc import load_equivalence_factor

    if lambda_file is None and vehicle.content_hash != Vehicle.default().content_hash:
        return vehicle_lambda(vehicle), DERIVED_LAMBDA_ORIGIN
    return load_equivalence_factor(vehicle, lambda_file)
