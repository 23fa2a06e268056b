"""Build a solver for an ``NmpcProblem`` once; solve it every step with new parameters.

Transcription: multiple shooting, the structure fatrop needs and the others accept. Decision
variables, stage by stage: SOC(k), u(k); then SOC(N). Constraints of stage k: the gap
SOC(k+1) - f(SOC(k), u(k)) = 0 and the battery power Pb(k) / P_max <= 1 (scaled to order one:
fatrop does not rescale). The stage cost is fuel + lambda(SOC(k)) (f - SOC(k)), written with f
(not SOC(k+1)) so that it depends on stage k's variables only, as fatrop requires; soft SOC
bounds add a quadratic penalty on SOC(k+1) below the floor (no slack variable, so soft and hard
bounds have the same structure). Every solver gets the same NLP, so they agree to their
tolerance.

Solvers: ``ipopt`` (the reference: interior point, sparse), ``fatrop`` (interior point on the
stage structure, Riccati recursion), ``sqp`` (CasADi's sqpmethod, exact Hessian, a QP per
iteration; with the shifted plan and its multipliers as warm start it needs 1-2 iterations) and
``sqp-c``: that very sqpmethod (and the seed) as the C CasADi generates for it, the PIL's, built
once per problem by the system compiler and called in-process (``hevmpc.policies.nmpc_compiled``);
where that cannot be had (no compiler, a failed build), CasADi's ``sqp``, and ``solver_requested``
and ``compiled`` say so.

Seed (``seed_split_points`` > 0): before each solve the stage that has just entered the horizon
(on a cold start, every stage, the SOC rolled forward) is evaluated by the model on that many
splits across its bounds, and the cheapest (fuel + lambda dSOC, plus the soft SOC penalty; no
candidate beyond the power limit or below a hard SOC floor) becomes its initial guess. The
shifted plan would repeat the previous last split there, and on the smooth model, which is
nonconvex in u like the maps, a Newton-type solver started in the wrong basin may stall.

A solve is accepted only if the solver reports success, the answer is finite, within its bounds
(to ``acceptance_tolerance``) and arrived within ``max_solve_time_s``; ``NmpcSolution.status``
says why not otherwise. ``solve`` never raises on a failed solve; an interrupt (Ctrl-C,
SIGTERM) during a solve is raised, not taken for a failed solve.
"""

from __future__ import annotations

import math
import tempfile
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from time import perf_counter
from typing import Any

import casadi as ca
import numpy as np

from hevmpc.interrupts import reraise_if_interrupted, signals_deferred
from hevmpc.policies.nmpc_compiled import CompiledSqp, load_compiled_sqp
from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS, FloatArray, NmpcProblem, StageData
from hevmpc.policies.nmpc_settings import SOLVER_NAMES, NmpcSettings, SolverName

ACCEPTED = "ok"
TIME_CAP = "time-cap"
_PLUGINS: dict[str, str] = {"ipopt": "ipopt", "fatrop": "fatrop", "sqp": "sqpmethod", "sqp-c": "sqpmethod"}
SQP_SOLVERS = ("sqp", "sqp-c")
"""The solvers that run CasADi's sqpmethod (by CasADi, or as compiled C)."""
STRIDE = 2
"""Decision variables per stage: SOC(k), u(k)."""
ROWS = 2
"""Constraints per stage: the gap and the battery power."""
Guess = tuple[FloatArray, FloatArray, FloatArray]
"""Primal vector, bound multipliers and constraint multipliers of a warm start."""


@dataclass(frozen=True)
class NmpcSolution:
    """The answer of one solve: the plan and how it was obtained."""

    u: FloatArray
    """u(0..N-1), clipped to its bounds when accepted."""
    soc: FloatArray
    """Predicted SOC(0..N)."""
    status: str
    """``ok`` when accepted, else the reason: the solver's return status, ``non-finite``,
    ``out-of-bounds`` or ``time-cap``."""
    solver_status: str
    iterations: int
    solve_time_s: float
    objective_g: float
    primal: FloatArray
    """The solver's decision vector, for the next warm start."""
    lam_x: FloatArray
    lam_g: FloatArray
    rescued_from: str = ""
    """When the rescue solver gave this answer: why the main solver's was not used."""

    @property
    def accepted(self) -> bool:
        """Whether the answer was accepted (status ``ok``)."""
        return self.status == ACCEPTED


@dataclass(frozen=True)
class NmpcCodegen:
    """What generating C of a solver needs: its CasADi functions and the numbers of its NLP.

    The decision vector is stage by stage SOC(k), u(k), then SOC(N) (``stride`` per stage); the
    constraints ``rows`` per stage; the parameters one column of ``STAGE_PARAMETERS`` per stage.
    ``lbx``/``ubx`` are the bound templates ``solve`` starts from (it sets SOC(0) and the u
    bounds of each step); ``lbg``/``ubg`` the constraint bounds, fixed."""

    solver: ca.Function
    """The NLP solver, (x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0) -> (x, f, g, lam_x, lam_g, lam_p)."""
    rollout: ca.Function
    """``NmpcSolver.rollout``: (SOC0, u, parameters) -> (SOC(1..N), fuel g, battery power W)."""
    seed: ca.Function | None
    """The seed's candidate evaluation (``NmpcSolver`` module docstring), None without a seed."""
    seed_grid: FloatArray
    """The candidates' positions in [0, 1] between a stage's u bounds."""
    lbx: FloatArray
    ubx: FloatArray
    lbg: FloatArray
    ubg: FloatArray
    warm_multipliers: bool
    """Whether a warm start passes the shifted multipliers to the solver."""
    stride: int = STRIDE
    rows: int = ROWS

    @property
    def functions(self) -> tuple[ca.Function, ...]:
        """The CasADi functions to generate: the solver, the rollout and the seed if any."""
        return (self.solver, self.rollout) + ((self.seed,) if self.seed is not None else ())

    @property
    def nx(self) -> int:
        """Length of the decision vector."""
        return int(self.solver.sparsity_in("x0").numel())

    @property
    def ng(self) -> int:
        """Number of constraints."""
        return int(self.solver.sparsity_in("lbg").numel())

    def generate(self, basename: str) -> dict[str, str]:
        """CasADi's C of ``functions`` (``CodeGenerator``, with its header): ``{basename}.c`` and
        ``{basename}.h`` -> text."""
        with tempfile.TemporaryDirectory(prefix="hevmpc-nmpc-codegen-") as tmp:
            generator = ca.CodeGenerator(f"{basename}.c", {"with_header": True})
            for function in self.functions:
                generator.add(function)
            generator.generate(tmp + "/")
            return {name: (Path(tmp) / name).read_text() for name in (f"{basename}.c", f"{basename}.h")}


class NmpcSolver:
    """The NLP of ``problem``, transcribed and handed to ``solver`` once."""

    def __init__(
        self, problem: NmpcProblem, settings: NmpcSettings, solver: SolverName | None = None
    ) -> None:
        self.problem = problem
        self.settings = settings
        self.solver_requested: SolverName = solver or settings.solver
        """The solver asked for; ``solver_name`` is the one that runs (``sqp`` for an ``sqp-c``
        that could not be compiled)."""
        if self.solver_requested not in SOLVER_NAMES:
            raise ValueError(
                f"unknown NMPC solver {self.solver_requested!r} (known: {', '.join(SOLVER_NAMES)})"
            )
        self.solver_name: SolverName = self.solver_requested
        n = problem.horizon
        self._n = n
        self.stage = problem.stage_function()
        self.rollout = self.stage.mapaccum("nmpc_rollout", n, [0], [0])
        """(SOC0, u(1xN), parameters(P x N)) -> (SOC(1..N), fuel g, battery power W), 1 x N each."""
        nlp = self._transcribe()
        # sqp-c: CasADi's sqp, named as the PIL's (the C is generated from it, by name)
        name = "sqp" if self.solver_name in SQP_SOLVERS else self.solver_name
        self._nlpsol = ca.nlpsol("nmpc_" + name, _PLUGINS[self.solver_name], nlp, self._options())
        rescue = settings.sqp.rescue if self.solver_name in SQP_SOLVERS else "none"
        self.rescue_name: SolverName | None = None if rescue == "none" else rescue
        """Solver that re-solves from the same guess when the SQP's answer is not accepted."""
        self._rescue = (
            None
            if self.rescue_name is None
            else ca.nlpsol(
                "nmpc_rescue_" + self.rescue_name,
                _PLUGINS[self.rescue_name],
                nlp,
                self._options(self.rescue_name),
            )
        )
        self.rescues: Counter[str] = Counter()
        """Solves the rescue solver answered, by the main solver's failure status."""
        self._lbx, self._ubx, self._lbg, self._ubg = self._bound_templates()
        self._lbg_dm, self._ubg_dm = ca.DM(self._lbg), ca.DM(self._ubg)
        self._zero_lam_x = np.zeros_like(self._lbx)
        self._zero_lam_g = np.zeros_like(self._lbg)
        self._warm_multipliers = (self.solver_name == "ipopt" and settings.ipopt.warm_start_multipliers) or (
            self.solver_name in SQP_SOLVERS and settings.sqp.warm_start_multipliers
        )
        self.record_iterations = False
        """Read the iteration count of every solve (costs a stats() call; off in the loop)."""
        self._seed_grid = np.linspace(0.0, 1.0, settings.seed_split_points)
        self._seed = self._seed_function() if settings.seed_split_points > 0 else None
        self._compiled: CompiledSqp | None = None
        self.compiled = ""
        """``sqp-c``: where its library came from (``built:PATH``, ``cache:PATH``) or why CasADi's
        sqpmethod runs instead; empty for the other solvers."""
        if self.solver_name == "sqp-c":
            self._compiled, self.compiled = self._compile()
            if self._compiled is None:
                self.solver_name = "sqp"
        self._warm_up()

    def _compile(self) -> tuple[CompiledSqp | None, str]:
        if self.settings.sqp.qpsol != "qrqp":
            return None, f"qpsol {self.settings.sqp.qpsol!r} does not generate self-contained C (qrqp does)"
        return load_compiled_sqp(self.codegen(), self.settings.sqp.max_iterations)

    def describe(self) -> dict[str, object]:
        """The solver that runs, the one asked for, and (``sqp-c``) where its library came from."""
        return {
            "solver": self.solver_name,
            "solver_requested": self.solver_requested,
            "rescue_solver": self.rescue_name,
            "compiled": self.compiled,
        }

    # -- transcription ---------------------------------------------------------------------------

    def _transcribe(self) -> dict[str, Any]:
        p = self.problem
        n = self._n
        lam = p.equivalence_factor
        params = ca.SX.sym("p", len(STAGE_PARAMETERS), n)
        # full operation: lambda(SOC) + an offset, the same over the horizon (StageData.nlp_parameters)
        offset = ca.SX.sym("lambda_offset_g") if p.full else ca.SX(0)
        driving = STAGE_PARAMETERS.index("driving")
        soc = [ca.SX.sym(f"soc_{k}") for k in range(n + 1)]
        u = [ca.SX.sym(f"u_{k}") for k in range(n)]
        soc_floor = p.soc_lower + p.soc_bounds.lower_backoff
        w: list[ca.SX] = []
        g: list[ca.SX] = []
        cost = ca.SX(0)
        for k in range(n):
            soc_next, fuel_g, power = self.stage(soc[k], u[k], params[:, k])
            idle = 1 - params[driving, k]
            lam_k = lam(soc[k]) + offset if p.full else lam(soc[k])
            cost += fuel_g + lam_k * (soc_next - soc[k]) + p.idle_split_weight_g * idle * u[k] * u[k]
            if p.soft:
                # quadratic penalty below the floor: C1, no slack variable, no extra row
                shortfall = ca.fmax(soc_floor - soc[k + 1], 0)
                cost += p.soc_bounds.penalty_g * shortfall * shortfall
            w += [soc[k], u[k]]
            # battery power relative to its limit: a row of order one (fatrop does not rescale)
            g += [soc[k + 1] - soc_next, power / p.power_limit_w]
        w.append(soc[n])
        nlp_p = ca.vertcat(ca.vec(params), offset) if p.full else ca.vec(params)
        return {"x": ca.vertcat(*w), "p": nlp_p, "f": cost, "g": ca.vertcat(*g)}

    def _seed_function(self) -> ca.Function:
        """(SOC, u lower, u upper, stage parameters) -> (cost g, SOC next, battery power W) of each
        candidate split lo + (hi - lo) s, s on the seed grid."""
        p = self.problem
        soc = ca.SX.sym("soc")
        lo, hi = ca.SX.sym("lo"), ca.SX.sym("hi")
        params = ca.SX.sym("p", len(STAGE_PARAMETERS))
        soc_floor = p.soc_lower + p.soc_bounds.lower_backoff
        cost, nxt, pw = [], [], []
        for s in self._seed_grid:
            soc_next, fuel_g, power = self.stage(soc, lo + (hi - lo) * float(s), params)
            c = fuel_g + p.equivalence_factor(soc) * (soc_next - soc)
            if p.soft:
                shortfall = ca.fmax(soc_floor - soc_next, 0)
                c += p.soc_bounds.penalty_g * shortfall * shortfall
            cost.append(c)
            nxt.append(soc_next)
            pw.append(power)
        return ca.Function(
            "nmpc_seed",
            [soc, lo, hi, params],
            [ca.horzcat(*cost), ca.horzcat(*nxt), ca.horzcat(*pw)],
            ["soc", "lo", "hi", "p"],
            ["cost_g", "soc_next", "pb_w"],
        )

    def _seed_stage(self, w: FloatArray, k: int, stage: StageData) -> None:
        """Set stage k's split in ``w`` to the seed's best candidate from SOC w[k], and SOC(k+1)
        to where it leads."""
        assert self._seed is not None
        s = STRIDE
        p = self.problem
        lo, hi = float(stage.u_lower[k]), float(stage.u_upper[k])
        if self._compiled is not None:
            cost, soc_next, power = self._compiled.seed(w[s * k], lo, hi, stage.parameters[:, k])
        else:
            cost_dm, soc_dm, power_dm = self._seed(w[s * k], lo, hi, stage.parameters[:, k])
            cost, soc_next, power = cost_dm.full().ravel(), soc_dm.full().ravel(), power_dm.full().ravel()
        if stage.driving[k]:
            bad = power > p.power_limit_w
            if p.full:
                bad |= soc_next > p.soc_upper
            if not p.soft:
                bad |= soc_next < p.soc_lower + p.soc_bounds.lower_backoff
            best = int(np.argmin(np.where(bad | ~np.isfinite(cost), np.inf, cost)))
        else:
            best = 0  # u has no effect: pinned to its lower bound 0
        w[s * k + 1] = lo + (hi - lo) * self._seed_grid[best]
        if np.isfinite(soc_next[best]):
            w[s * (k + 1)] = soc_next[best]

    def _bound_templates(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        p = self.problem
        n = self._n
        sb = p.soc_bounds
        lbx = np.empty(STRIDE * n + 1)
        ubx = np.empty(STRIDE * n + 1)
        soc_floor = p.soc_lower + sb.lower_backoff
        lbx[0::STRIDE] = soc_floor - (sb.max_violation if p.soft else 0.0)
        # SOC rises only by regeneration, which the model caps at soc_upper as the plant does: the
        # upper bound holds by construction, and the margin keeps a capped state off its bound; in full
        # operation the engine can charge past it: there it is a bound of the NLP
        ubx[0::STRIDE] = p.soc_upper + (0.0 if p.full else sb.max_violation)
        lbg = np.tile([0.0, -np.inf], n)
        ubg = np.tile([0.0, 1.0], n)
        return lbx, ubx, lbg, ubg

    def _options(self, name: SolverName | None = None) -> dict[str, Any]:
        name = name or self.solver_name
        s = self.settings
        # a failed solve raises: on success the (costly) stats need not be read
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": True, "show_eval_warnings": False}
        if s.jit:
            opts |= {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}}
        if name == "ipopt":
            o = s.ipopt
            opts["ipopt"] = {
                "print_level": 0,
                "sb": "yes",
                "tol": o.tolerance,
                "max_iter": o.max_iterations,
                "mu_init": o.mu_init,
                "warm_start_init_point": "yes" if o.warm_start_multipliers else "no",
                "linear_solver": o.linear_solver,
                "max_wall_time": s.max_solve_time_s,
            }
        elif name == "fatrop":
            o2 = s.fatrop
            n = self._n
            opts |= {
                "structure_detection": "manual",
                "N": n,
                "nx": [1] * (n + 1),
                "nu": [STRIDE - 1] * n + [0],
                "ng": [ROWS - 1] * n + [0],
                "fatrop": {
                    "print_level": 0,
                    "tolerance": o2.tolerance,
                    "max_iter": o2.max_iterations,
                    "mu_init": o2.mu_init,
                    "bound_push": o2.bound_push,
                },
            }
        else:
            o3 = s.sqp
            qp_opts: dict[str, Any] = {"error_on_fail": False}
            if o3.qpsol == "hpipm":
                n = self._n
                qp_opts |= {
                    "N": n,
                    "nx": [1] * (n + 1),
                    "nu": [STRIDE - 1] * n + [0],
                    "ng": [ROWS - 1] * n + [0],
                }
                qp_opts |= {"hpipm": {"iter_max": o3.max_iterations, "warm_start": 1}}
            else:
                qp_opts |= {
                    "print_iter": False,
                    "print_header": False,
                    "print_info": False,
                    "max_iter": o3.qp_max_iterations,
                }
            opts |= {
                "qpsol": o3.qpsol,
                "qpsol_options": qp_opts,
                "max_iter": o3.max_iterations,
                "tol_pr": o3.tol_pr,
                "tol_du": o3.tol_du,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
            }
        return opts

    def _warm_up(self) -> None:
        """One solve at standstill, so that plug-in loading and allocation happen at build time
        and not in the first step's timing."""
        p = self.problem
        params = np.zeros((len(STAGE_PARAMETERS), self._n))
        no = np.zeros(self._n, dtype=bool)
        stage = StageData(params, np.zeros(self._n), np.ones(self._n), no, True)
        soc = 0.5 * (p.soc_lower + p.soc_upper)
        self.solve(soc, stage)
        if self._rescue is not None:
            lbx, ubx = self._lbx.copy(), self._ubx.copy()
            lbx[0] = ubx[0] = soc
            lbx[1::STRIDE], ubx[1::STRIDE] = 0.0, 1.0
            w0 = np.clip(self.initial_guess(soc, stage), lbx, ubx)
            zx, zg = self._zero_lam_x, self._zero_lam_g
            self._attempt(self._rescue, False, w0, zx, zg, stage, lbx, ubx, perf_counter())

    # -- solving ---------------------------------------------------------------------------------

    def initial_guess(self, soc0: float, stage: StageData) -> FloatArray:
        """Cold start: SOC held, u in the middle of its bounds."""
        w = np.empty_like(self._lbx)
        w[0::STRIDE] = soc0
        w[1::STRIDE] = 0.5 * (stage.u_lower + stage.u_upper)
        return w

    def warm_start(self, solution: NmpcSolution) -> Guess:
        """The next step's initial guess from this step's solution (after a rescue without its
        multipliers: an interior point's do not suit the SQP's active set)."""
        if solution.rescued_from:
            return self.shift(solution.primal, self._zero_lam_x, self._zero_lam_g)
        return self.shift(solution.primal, solution.lam_x, solution.lam_g)

    def shift(self, primal: FloatArray, lam_x: FloatArray, lam_g: FloatArray) -> Guess:
        """A guess one step on: stage k+1 becomes stage k, the last stage repeats."""
        s, r = STRIDE, ROWS
        return (
            np.concatenate([primal[s:], primal[-s:]]),
            np.concatenate([lam_x[s:], lam_x[-s:]]),
            np.concatenate([lam_g[r:], lam_g[-r:]]),
        )

    def solve(
        self,
        soc0: float,
        stage: StageData,
        guess: Guess | None = None,
        reseed: tuple[int, ...] = (),
    ) -> NmpcSolution:
        """The plan from ``soc0`` over ``stage``, from ``guess`` (a cold start if None); with a
        guess, the seed also re-guesses the stages ``reseed`` (besides the last)."""
        # CasADi would swallow a Ctrl-C raised inside it: it waits for the end of the solve
        with signals_deferred():
            return self._solve(soc0, stage, guess, reseed)

    def _solve(
        self, soc0: float, stage: StageData, guess: Guess | None, reseed: tuple[int, ...] = ()
    ) -> NmpcSolution:
        s = STRIDE
        lbx = self._lbx.copy()
        ubx = self._ubx.copy()
        lbx[0] = ubx[0] = soc0
        lbx[1::s] = stage.u_lower
        ubx[1::s] = stage.u_upper
        if guess is None:
            w0 = self.initial_guess(soc0, stage)
            lam_x0, lam_g0 = self._zero_lam_x, self._zero_lam_g
            seeded: range | tuple[int, ...] = range(self._n)
        else:
            w0, lam_x0, lam_g0 = guess
            seeded = (*reseed, self._n - 1)
        w0 = np.clip(w0, lbx, ubx)
        if self._seed is not None and stage.finite:
            w0[0] = soc0
            for k in seeded:
                self._seed_stage(w0, k, stage)
            w0 = np.clip(w0, lbx, ubx)
        t0 = perf_counter()
        solution = self._attempt(
            self._nlpsol, self._warm_multipliers, w0, lam_x0, lam_g0, stage, lbx, ubx, t0
        )
        late = solution.solve_time_s > self.settings.max_solve_time_s
        if solution.accepted or self._rescue is None or late or solution.status == TIME_CAP:
            return solution
        rescued = self._attempt(self._rescue, False, w0, lam_x0, lam_g0, stage, lbx, ubx, t0)
        if not rescued.accepted:
            return solution
        self.rescues[solution.status] += 1
        return replace(rescued, rescued_from=solution.status)

    def _attempt(
        self,
        nlpsol: ca.Function,
        send_multipliers: bool,
        w0: FloatArray,
        lam_x0: FloatArray,
        lam_g0: FloatArray,
        stage: StageData,
        lbx: FloatArray,
        ubx: FloatArray,
        t0: float,
    ) -> NmpcSolution:
        """One solver call from ``w0``; its answer checked, the time counted from ``t0``."""
        if nlpsol is self._nlpsol and self._compiled is not None:
            return self._attempt_compiled(
                self._compiled, send_multipliers, w0, lam_x0, lam_g0, stage, lbx, ubx, t0
            )
        args: dict[str, Any] = {
            "x0": w0,
            "p": stage.nlp_parameters(self.problem.full),
            "lbx": lbx,
            "ubx": ubx,
            "lbg": self._lbg_dm,
            "ubg": self._ubg_dm,
        }
        if send_multipliers:
            args["lam_x0"] = lam_x0
            args["lam_g0"] = lam_g0
        try:
            out = nlpsol.call(args)
        except RuntimeError as exc:
            # a Ctrl-C during the solve may reach here (hevmpc.interrupts): not a failed solve
            reraise_if_interrupted(exc)
            elapsed = perf_counter() - t0
            stats = nlpsol.stats()
            status = str(stats.get("return_status", "failed"))
            return self._failed(w0, status, int(stats.get("iter_count", -1)), elapsed)
        elapsed = perf_counter() - t0
        iterations = int(nlpsol.stats().get("iter_count", -1)) if self.record_iterations else -1
        lam_x, lam_g = (
            (out["lam_x"].full().ravel(), out["lam_g"].full().ravel())
            if self._warm_multipliers
            else (None, None)
        )
        return self._answer(
            out["x"].full().ravel(),
            out["g"].full().ravel(),
            float(out["f"]),
            lam_x,
            lam_g,
            stage,
            lbx,
            ubx,
            elapsed,
            iterations,
        )

    def _attempt_compiled(
        self,
        compiled: CompiledSqp,
        send_multipliers: bool,
        w0: FloatArray,
        lam_x0: FloatArray,
        lam_g0: FloatArray,
        stage: StageData,
        lbx: FloatArray,
        ubx: FloatArray,
        t0: float,
    ) -> NmpcSolution:
        """``_attempt`` on the compiled SQP: the same inputs, the same checks, the status CasADi
        would report."""
        params = stage.nlp_parameters(self.problem.full)
        answer = compiled.solve(
            w0, params, lbx, ubx, *((lam_x0, lam_g0) if send_multipliers else (None, None))
        )
        elapsed = perf_counter() - t0
        if not answer.converged:
            return self._failed(w0, answer.status, answer.iterations, elapsed)
        lam_x, lam_g = (answer.lam_x, answer.lam_g) if self._warm_multipliers else (None, None)
        return self._answer(
            answer.x, answer.g, answer.f, lam_x, lam_g, stage, lbx, ubx, elapsed, answer.iterations
        )

    def _answer(
        self,
        primal: FloatArray,
        g: FloatArray,
        objective_g: float,
        lam_x: FloatArray | None,
        lam_g: FloatArray | None,
        stage: StageData,
        lbx: FloatArray,
        ubx: FloatArray,
        elapsed: float,
        iterations: int,
    ) -> NmpcSolution:
        """A solver's successful answer, checked; multipliers None: not kept (zeros)."""
        s = STRIDE
        status = self._check(primal, lbx, ubx, g, elapsed)
        u = primal[1::s]
        if status == ACCEPTED:
            u = np.where(stage.driving, np.clip(u, stage.u_lower, stage.u_upper), 0.0)
        if lam_x is None or lam_g is None:
            lam_x, lam_g = self._zero_lam_x, self._zero_lam_g
        return NmpcSolution(
            u=u,
            soc=primal[0::s].copy(),
            status=status,
            solver_status="success",
            iterations=iterations,
            solve_time_s=elapsed,
            objective_g=objective_g,
            primal=primal,
            lam_x=lam_x,
            lam_g=lam_g,
        )

    def _failed(self, w0: FloatArray, status: str, iterations: int, elapsed_s: float) -> NmpcSolution:
        nan = np.full(self._n, np.nan)
        return NmpcSolution(
            u=nan,
            soc=np.full(self._n + 1, np.nan),
            status=status,
            solver_status=status,
            iterations=iterations,
            solve_time_s=elapsed_s,
            objective_g=math.nan,
            primal=w0,
            lam_x=self._zero_lam_x,
            lam_g=self._zero_lam_g,
        )

    def _check(
        self, primal: FloatArray, lbx: FloatArray, ubx: FloatArray, g: FloatArray, elapsed_s: float
    ) -> str:
        """Why a successful solve is still not acceptable, or ``ok``."""
        if not np.isfinite(primal.sum() + g.sum()):
            return "non-finite"
        tol = self.settings.acceptance_tolerance
        inside = (lbx - tol <= primal) & (primal <= ubx + tol)
        rows_inside = (self._lbg - tol <= g) & (g <= self._ubg + tol)
        if not (inside.all() and rows_inside.all()):
            return "out-of-bounds"
        if elapsed_s > self.settings.max_solve_time_s:
            return TIME_CAP
        return ACCEPTED

    # -- code generation -------------------------------------------------------------------------

    def codegen(self) -> NmpcCodegen:
        """This solver for code generation: its CasADi functions and bound templates (copies;
        the u entries, which every solve sets from the step's bounds, hold 0 and 1).

        Only ``sqp`` (and ``sqp-c``) with ``qrqp`` generates self-contained C; the rescue solver is
        not part of it."""
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[1::STRIDE], ubx[1::STRIDE] = 0.0, 1.0
        return NmpcCodegen(
            solver=self._nlpsol,
            rollout=self.rollout,
            seed=self._seed,
            seed_grid=self._seed_grid.copy(),
            lbx=lbx,
            ubx=ubx,
            lbg=self._lbg.copy(),
            ubg=self._ubg.copy(),
            warm_multipliers=bool(self._warm_multipliers),
        )
