"""Nonlinear MPC of the torque split (``--strategy nmpc``): the paper's Eq. 4 with CasADi.

Each step the policy solves, over the next N previewed steps,

    min  sum_k  fuel_g(u(k)) + lambda(SOC(k)) (SOC(k+1) - SOC(k))
    s.t. SOC(k+1) = f(SOC(k), u(k)) (Eq. 3 on the polynomials of Eq. 2),
         soc_lower <= SOC(k+1) <= soc_upper, 0 <= u(k) <= 1, torque and power limits,

applies u(0) and keeps the plan: shifted by one step, it is the next solve's warm start and the
fallback if that solve fails. The problem is plain data (``NmpcProblem``); the solver is built
from it once (``NmpcSolver``). Formulation, defaults and measurements: docs/nmpc.md.

lambda(SOC): by default the equivalence factor of the default study, ``hevmpc/dp/
default_lambda.json`` (the DP co-state along the default route's trained drives, with a restoring
slope); until that file exists, a constant lambda derived from the ECMS factor,
lambda = -s0 C Vc(SOC_ref) / LHV, marked as such in ``describe()``. ``lambda_file`` takes another
lambda.json. A lambda records the vehicle it was made for (``source["vehicle_sha256"]``): one
made for another vehicle is refused (``allow_other_vehicle`` overrides); ``hevmpc simulate``
derives one for a vehicle that has none (``hevmpc.dp.study.vehicle_lambda``, cached) and says so.
The NMPC never fits lambda on the cycle it drives.

In full-hybrid operation (``operation.mode = "full"``) the engine state over the horizon is
chosen among a few schedules (``hevmpc.policies.nmpc_full``): each of the cheapest ones is the NLP
above with that engine state, and the cheapest with its starts' and idling fuel wins; the policy
asks for its first engine state and split (``Decision.engine_on``), and at standstill the engine is
off without a solve.

Faults never stop the loop: a solve counts only if the solver reports success and the answer is
finite, within bounds and in time. Otherwise the step falls back (``Decision.fallback``) to the
shifted previous plan if it is still feasible, else to the rule-based split.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from hevmpc.errors import InputError
from hevmpc.interrupts import signals_deferred
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc_full import Schedule, ScheduleSearch
from hevmpc.policies.nmpc_problem import FloatArray, NmpcProblem, StageData
from hevmpc.policies.nmpc_settings import NmpcSettings, SolverName, default_nmpc_settings
from hevmpc.policies.nmpc_solver import Guess, NmpcSolution, NmpcSolver
from hevmpc.policies.rule import RulePolicy
from hevmpc.policies.settings import default_settings
from hevmpc.vehicle.vehicle import Vehicle

DEFAULT_LAMBDA_PACKAGE = "hevmpc.dp"
DEFAULT_LAMBDA_FILE = "default_lambda.json"
G_PER_KG = 1000.0
ENGINE_ONLY = 1.0
"""Last-resort split when even the rule gives no finite answer (non-finite observation)."""


def ecms_equivalence_factor(vehicle: Vehicle) -> EquivalenceFactor:
    """Constant lambda = -s0 C Vc(SOC_ref) / LHV from the ECMS factor s0 (the stand-in until the
    default study's DP lambda exists)."""
    s0 = default_settings().ecms.equivalence_factor
    battery = vehicle.params.battery
    soc_ref = battery.soc_reference
    voc = float(vehicle.control_model.voc_v(soc_ref))
    lhv_jpg = vehicle.params.engine.lower_heating_value_jpkg / G_PER_KG
    return EquivalenceFactor(
        form="quadratic",
        lambda0=-s0 * battery.capacity_as * voc / lhv_jpg,
        ka=0.0,
        soc_ref=soc_ref,
        source={
            "derived_from": "ecms.equivalence_factor",
            "equivalence_factor": s0,
            "formula": "lambda0 = -s0 * C * Vc(SOC_ref) / LHV_g",
            "note": f"stand-in until {DEFAULT_LAMBDA_PACKAGE}/{DEFAULT_LAMBDA_FILE} exists",
        },
    )


VEHICLE_KEY = "vehicle_sha256"


def check_vehicle(factor: EquivalenceFactor, vehicle: Vehicle, where: str) -> None:
    """Refuse a lambda made for another vehicle (one without a record is accepted)."""
    made_for = factor.source.get(VEHICLE_KEY)
    if made_for is not None and made_for != vehicle.content_hash:
        raise InputError(
            f"{where}: lambda made for another vehicle ({factor.source.get('vehicle', '?')}, "
            f"{str(made_for)[:12]}) than {vehicle.params.name!r} ({vehicle.content_hash[:12]}); "
            "give this vehicle its own (hevmpc dp, or hevmpc.dp.study.vehicle_lambda), or force it"
        )


def load_equivalence_factor(
    vehicle: Vehicle, lambda_file: str | Path | None = None, *, allow_other_vehicle: bool = False
) -> tuple[EquivalenceFactor, str]:
    """lambda(SOC) and where it came from: ``lambda_file``, else the packaged default study's
    ``default_lambda.json`` (for the vehicle it was made for; another vehicle needs its own:
    ``hevmpc.dp.study.vehicle_lambda``), else the ECMS-derived stand-in."""
    if lambda_file is not None:
        factor = EquivalenceFactor.from_json(lambda_file)
        if not allow_other_vehicle:
            check_vehicle(factor, vehicle, str(lambda_file))
        return factor, f"file:{lambda_file}"
    packaged = resources.files(DEFAULT_LAMBDA_PACKAGE).joinpath(DEFAULT_LAMBDA_FILE)
    if packaged.is_file():
        with resources.as_file(packaged) as path:
            factor = EquivalenceFactor.from_json(path)
        if not allow_other_vehicle:
            check_vehicle(factor, vehicle, f"{DEFAULT_LAMBDA_FILE} (the default vehicle's)")
        return factor, DEFAULT_LAMBDA_FILE
    return ecms_equivalence_factor(vehicle), "ecms-derived"


@dataclass(frozen=True)
class NmpcStep:
    """What the policy did at one step: the applied split, and the plan behind it."""

    u: float
    fallback: bool
    reason: str
    """``ok``, or why the solve was not used (solver status, ``non-finite-input``, ...)."""
    source: str
    """``nmpc``, ``shifted-plan`` or ``rule``."""
    solution: NmpcSolution | None
    """The solve's answer (None when the input was not finite and no solve was made)."""
    engine_on: bool | None = None
    """Full operation: the engine state asked for (None in the paper's)."""
    schedules: int = 0
    """Full operation: engine-state schedules whose NLP was solved this step."""
    schedule: np.ndarray | None = None
    """Full operation: the engine state of the plan over the horizon (None without a plan)."""


class NmpcPolicy(Policy):
    """Nonlinear MPC of the split (``--strategy nmpc``, paper Eq. 4): solve over the preview,
    apply the first split, keep the plan as warm start and fallback."""

    name = "nmpc"

    def __init__(
        self,
        vehicle: Vehicle,
        horizon: int | None = None,
        lambda_file: str | Path | None = None,
        *,
        settings: NmpcSettings | None = None,
        solver: SolverName | None = None,
        equivalence_factor: EquivalenceFactor | None = None,
        allow_other_vehicle: bool = False,
    ) -> None:
        super().__init__(vehicle)
        self.settings = settings or default_nmpc_settings()
        n = self.settings.horizon if horizon is None else int(horizon)
        if equivalence_factor is not None:
            lam, self.lambda_origin = equivalence_factor, "given"
        else:
            lam, self.lambda_origin = load_equivalence_factor(
                vehicle, lambda_file, allow_other_vehicle=allow_other_vehicle
            )
        self.problem = NmpcProblem.for_vehicle(
            vehicle,
            horizon=n,
            equivalence_factor=lam,
            soc_bounds=self.settings.soc_bounds,
            idle_split_weight_g=self.settings.idle_split_weight_g,
            model=self.settings.model,
            smooth=self.settings.smooth_model,
        )
        if solver is None and self.problem.full:
            solver = self.settings.full.solver
        self.solver = NmpcSolver(self.problem, self.settings, solver)
        self._search = self._schedule_search(vehicle) if self.problem.full else None
        self._rule = RulePolicy(vehicle)
        self._tol = self.settings.acceptance_tolerance
        self.reset()

    def _schedule_search(self, vehicle: Vehicle) -> ScheduleSearch:
        """Full operation: the engine-state search of ``[full] search``."""
        f = self.settings.full
        if f.search != "screened":
            from hevmpc.policies.nmpc_minlp import MinlpScheduleSearch

            return MinlpScheduleSearch(
                vehicle,
                self.problem,
                f.engine_torque_points,
                self.settings.min_split_interval,
                f.bonmin_resolves,
                f.search,
            )
        lam = self.problem.equivalence_factor
        return ScheduleSearch(vehicle, self.problem.model, lam, f.engine_torque_points, f.switches)

    @property
    def horizon(self) -> int:
        """The prediction horizon N (steps)."""
        return self.problem.horizon

    @property
    def preview_steps(self) -> int:
        """The NMPC previews its whole horizon."""
        return self.problem.horizon

    def reset(self) -> None:
        """Drop the kept plan and warm start, and zero the fallback and rescue counts, for a new drive."""
        self._plan: NmpcSolution | None = None
        self._plan_age = 0
        self._guess: Guess | None = None
        self._schedule: np.ndarray | None = None
        """Full operation: the engine state of the kept plan (shifted with it)."""
        self._soc_integral_s = 0.0
        """Full operation: the integral of SOC - SOC_ref over the drive so far, SOC x s."""
        self.fallback_reasons: Counter[str] = Counter()
        """Fallback steps of the current drive, by reason."""
        self.solver.rescues.clear()
        if self._search is not None:
            self._search.reset()
        self.last_step: NmpcStep | None = None

    def decide(self, obs: Observation) -> Decision:
        """The split of ``step``: the NMPC's u(0), or a fallback's (the shifted plan, else the rule)."""
        step = self.step(obs)
        return Decision(step.u, step.fallback, step.engine_on)

    def step(self, obs: Observation) -> NmpcStep:
        """Solve at ``obs``, apply u(0) or fall back; keep the plan."""
        if self._search is not None:
            self.last_step = self._step_full(obs, self._search)
            self._integrate_soc(obs.soc)
            return self.last_step
        stage = StageData.from_preview(obs.preview, self.problem.horizon, self.settings.min_split_interval)
        soc = obs.soc
        if not (math.isfinite(soc) and stage.finite):
            result = self._fall_back(obs, stage, "non-finite-input", None)
        else:
            solution = self.solver.solve(soc, stage, self._guess)
            if solution.accepted:
                self._plan, self._plan_age = solution, 0
                self._guess = self.solver.warm_start(solution)
                result = NmpcStep(float(solution.u[0]), False, "ok", "nmpc", solution)
            else:
                result = self._fall_back(obs, stage, solution.status, solution)
        self.last_step = result
        return result

    # -- full operation --------------------------------------------------------------------------

    @property
    def lambda_offset_g(self) -> float:
        """Full operation: the integral feedback's term added to lambda(SOC) in this step, g per
        unit SOC (``FullOperationSettings.lambda_integral_gain``), within its bound."""
        f = self.settings.full
        offset = f.lambda_integral_gain * self._soc_integral_s
        return min(max(offset, -f.lambda_offset_limit_g), f.lambda_offset_limit_g)

    def _integrate_soc(self, soc: float) -> None:
        """Add this step's SOC error to the integral, unless the term sits at its bound and the
        error pushes it further (anti-windup)."""
        f = self.settings.full
        if f.lambda_integral_gain == 0.0 or not math.isfinite(soc):
            return
        error = soc - self.problem.equivalence_factor.soc_ref
        term = f.lambda_integral_gain * self._soc_integral_s
        limit = f.lambda_offset_limit_g
        if (term >= limit and error > 0) or (term <= -limit and error < 0):
            return
        self._soc_integral_s += error * self.problem.sample_time_s

    def _step_full(self, obs: Observation, search: ScheduleSearch) -> NmpcStep:
        """``step`` in full operation: the cheapest engine-state schedule and its plan."""
        n = self.problem.horizon
        if not obs.moving:  # the engine stops with the car: nothing to decide
            self._age_plan()
            return NmpcStep(0.0, False, "ok", "standstill", None, False)
        soc = obs.soc
        if not (math.isfinite(soc) and np.isfinite(obs.preview.demand_torque_nm).all()):
            return self._fall_back_full(obs, search, "non-finite-input", None)
        offset = self.lambda_offset_g
        schedules = search.schedules(obs, offset)
        if not schedules:
            return self._fall_back_full(obs, search, "no-admissible-schedule", None)
        m = self.settings.full.candidates
        best: tuple[float, Schedule, NmpcSolution] | None = None
        failed: NmpcSolution | None = None
        tried = 0
        for schedule in schedules[:m] if m else schedules:
            stage = StageData.for_schedule(
                obs.preview, n, self.settings.min_split_interval, schedule.engine_on, offset
            )
            if not stage.finite:
                continue
            guess, reseed = self._guess_for(schedule.engine_on)
            solution = self.solver.solve(soc, stage, guess, reseed)
            tried += 1
            if not solution.accepted:
                failed = solution
                continue
            total = solution.objective_g + search.outside_cost_g(schedule)
            if best is None or total < best[0]:
                best = (total, schedule, solution)
        if best is None:
            reason = failed.status if failed is not None else "non-finite-input"
            return self._fall_back_full(obs, search, reason, failed)
        _, schedule, solution = best
        self._plan, self._plan_age, self._schedule = solution, 0, schedule.engine_on
        self._guess = self.solver.warm_start(solution)
        return NmpcStep(
            float(solution.u[0]),
            False,
            "ok",
            "nmpc",
            solution,
            bool(schedule.engine_on[0]),
            tried,
            schedule.engine_on,
        )

    def _guess_for(self, engine_on: np.ndarray) -> tuple[Guess | None, tuple[int, ...]]:
        """The warm start for a schedule: the kept plan shifted; where the engine state differs
        from the plan's, no multipliers and a fresh seed of those stages."""
        if self._guess is None or self._schedule is None:
            return None, ()
        guessed = np.concatenate([self._schedule[1:], self._schedule[-1:]])  # the guess is one step on
        differs = np.flatnonzero(engine_on != guessed)
        if differs.size == 0:
            return self._guess, ()
        primal = self._guess[0]
        return (primal, self.solver._zero_lam_x, self.solver._zero_lam_g), tuple(int(k) for k in differs)

    def _age_plan(self) -> None:
        """A step passes without a solve: the kept plan and its warm start move on by one."""
        if self._plan is not None:
            self._plan_age += 1
        if self._guess is not None:
            self._guess = self.solver.shift(*self._guess)
        if self._schedule is not None:
            self._schedule = np.concatenate([self._schedule[1:], self._schedule[-1:]])

    def _fall_back_full(
        self, obs: Observation, search: ScheduleSearch, reason: str, solution: NmpcSolution | None
    ) -> NmpcStep:
        """The shifted plan with its engine state if the plant would accept it, else the rule."""
        self.fallback_reasons[reason] += 1
        n = self.problem.horizon
        if self._plan is not None and self._schedule is not None and math.isfinite(obs.soc):
            shifted = np.concatenate([self._schedule[1:], np.zeros(1, dtype=bool)])
            eff = shifted & obs.preview.moving.astype(bool)
            if search.rules(obs).starts(eff) is not None:
                stage = StageData.for_schedule(obs.preview, n, self.settings.min_split_interval, eff)
                plan_u = self._shifted_plan(obs.soc, stage) if stage.finite else None
                if plan_u is not None:
                    self._age_plan()
                    return NmpcStep(
                        float(plan_u[0]), True, reason, "shifted-plan", solution, bool(eff[0]), 0, eff
                    )
        self._plan, self._guess, self._schedule = None, None, None
        d = self._rule.decide(obs)
        u = d.u if math.isfinite(d.u) else ENGINE_ONLY
        return NmpcStep(u, True, reason, "rule", solution, d.engine_on)

    def _fall_back(
        self, obs: Observation, stage: StageData, reason: str, solution: NmpcSolution | None
    ) -> NmpcStep:
        self.fallback_reasons[reason] += 1
        plan_u = self._shifted_plan(obs.soc, stage)
        if plan_u is not None:
            self._plan_age += 1
            if self._guess is not None:
                self._guess = self.solver.shift(*self._guess)
            return NmpcStep(float(plan_u[0]), True, reason, "shifted-plan", solution)
        self._plan, self._guess = None, None
        u = self._rule.decide(obs).u
        if not math.isfinite(u):
            u = ENGINE_ONLY
        return NmpcStep(min(max(u, 0.0), 1.0), True, reason, "rule", solution)

    def _shifted_plan(self, soc: float, stage: StageData) -> FloatArray | None:
        """The rest of the kept plan from this step on, if it is still feasible from ``soc``:
        within this step's u bounds and, by the model, within the SOC and power bounds."""
        if self._plan is None:
            return None
        start = self._plan_age + 1
        n = self.problem.horizon
        remaining = n - start
        if remaining <= 0 or not math.isfinite(soc):
            return None
        u = self._plan.u[start:]
        if not np.isfinite(stage.parameters[:, :remaining]).all():
            return None
        tol = self._tol
        if (u < stage.u_lower[:remaining] - tol).any() or (u > stage.u_upper[:remaining] + tol).any():
            return None
        # the model over the planned steps (the rollout spans the horizon: pad with u = 0)
        u_full = np.concatenate([u, np.zeros(start)])
        # a CasADi call, as a solve is: a signal inside it would be swallowed (hevmpc.interrupts)
        with signals_deferred():
            soc_dm, _, power_dm = self.solver.rollout(soc, u_full[None, :], stage.parameters)
            soc_path = soc_dm.full().ravel()[:remaining]
            power = power_dm.full().ravel()[:remaining]
        pr = self.problem
        if (
            not np.isfinite(soc_path).all()
            or (soc_path < pr.soc_lower - tol).any()
            or (soc_path > pr.soc_upper + tol).any()
            or (power > pr.power_limit_w * (1 + tol)).any()
        ):
            return None
        return np.clip(u, stage.u_lower[:remaining], stage.u_upper[:remaining])

    def describe(self) -> dict[str, object]:
        """Solver, lambda origin, the problem, the settings, and this drive's fallbacks and rescues."""
        return {
            "name": self.name,
            **self.solver.describe(),  # solver, solver_requested, rescue_solver, compiled
            "lambda_origin": self.lambda_origin,
            **self.problem.describe(),
            "settings": self.settings.model_dump(),
            "fallback_reasons": dict(self.fallback_reasons),
            "rescues": dict(self.solver.rescues),
        }
