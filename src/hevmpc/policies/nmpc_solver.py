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
stage structure, Riccati recursion) and ``sqp`` (CasADi's sqpmethod, exact Hessian, a QP per
iteration; with the shifted plan and its multipliers as warm start it needs 1-2 iterations).

A solve is accepted only if the solver reports success, the answer is finite, within its bounds
(to ``acceptance_tolerance``) and arrived within ``max_solve_time_s``; ``NmpcSolution.status``
says why not otherwise. ``solve`` never raises on a failed solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from time import perf_counter
from typing import Any

import casadi as ca
import numpy as np

from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS, FloatArray, NmpcProblem, StageData
from hevmpc.policies.nmpc_settings import SOLVER_NAMES, NmpcSettings, SolverName

ACCEPTED = "ok"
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

    @property
    def accepted(self) -> bool:
        return self.status == ACCEPTED


class NmpcSolver:
    """The NLP of ``problem``, transcribed and handed to ``solver`` once."""

    def __init__(
        self, problem: NmpcProblem, settings: NmpcSettings, solver: SolverName | None = None
    ) -> None:
        self.problem = problem
        self.settings = settings
        self.solver_name: SolverName = solver or settings.solver
        if self.solver_name not in SOLVER_NAMES:
            raise ValueError(f"unknown NMPC solver {self.solver_name!r} (known: {', '.join(SOLVER_NAMES)})")
        n = problem.horizon
        self._n = n
        self.stage = problem.stage_function()
        self.rollout = self.stage.mapaccum("nmpc_rollout", n, [0], [0])
        """(SOC0, u(1xN), parameters(P x N)) -> (SOC(1..N), fuel g, battery power W), 1 x N each."""
        nlp = self._transcribe()
        self._nlpsol = ca.nlpsol("nmpc_" + self.solver_name, self._plugin(), nlp, self._options())
        self._lbx, self._ubx, self._lbg, self._ubg = self._bound_templates()
        self._lbg_dm, self._ubg_dm = ca.DM(self._lbg), ca.DM(self._ubg)
        self._zero_lam_x = np.zeros_like(self._lbx)
        self._zero_lam_g = np.zeros_like(self._lbg)
        self._warm_multipliers = (self.solver_name == "ipopt" and settings.ipopt.warm_start_multipliers) or (
            self.solver_name == "sqp" and settings.sqp.warm_start_multipliers
        )
        self.record_iterations = False
        """Read the iteration count of every solve (costs a stats() call; off in the loop)."""
        self._warm_up()

    # -- transcription ---------------------------------------------------------------------------

    def _transcribe(self) -> dict[str, Any]:
        p = self.problem
        n = self._n
        lam = p.equivalence_factor
        params = ca.SX.sym("p", len(STAGE_PARAMETERS), n)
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
            cost += fuel_g + lam(soc[k]) * (soc_next - soc[k]) + p.idle_split_weight_g * idle * u[k] * u[k]
            if p.soft:
                # quadratic penalty below the floor: C1, no slack variable, no extra row
                shortfall = ca.fmax(soc_floor - soc[k + 1], 0)
                cost += p.soc_bounds.penalty_g * shortfall * shortfall
            w += [soc[k], u[k]]
            # battery power relative to its limit: a row of order one (fatrop does not rescale)
            g += [soc[k + 1] - soc_next, power / p.power_limit_w]
        w.append(soc[n])
        return {"x": ca.vertcat(*w), "p": ca.vec(params), "f": cost, "g": ca.vertcat(*g)}

    def _bound_templates(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        p = self.problem
        n = self._n
        sb = p.soc_bounds
        lbx = np.empty(STRIDE * n + 1)
        ubx = np.empty(STRIDE * n + 1)
        soc_floor = p.soc_lower + sb.lower_backoff
        lbx[0::STRIDE] = soc_floor - (sb.max_violation if p.soft else 0.0)
        # SOC rises only by regeneration, which the model caps at soc_upper as the plant does: the
        # upper bound holds by construction, and the margin keeps a capped state off its bound
        ubx[0::STRIDE] = p.soc_upper + sb.max_violation
        lbg = np.tile([0.0, -np.inf], n)
        ubg = np.tile([0.0, 1.0], n)
        return lbx, ubx, lbg, ubg

    def _plugin(self) -> str:
        return {"ipopt": "ipopt", "fatrop": "fatrop", "sqp": "sqpmethod"}[self.solver_name]

    def _options(self) -> dict[str, Any]:
        s = self.settings
        # a failed solve raises: on success the (costly) stats need not be read
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": True, "show_eval_warnings": False}
        if s.jit:
            opts |= {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}}
        if self.solver_name == "ipopt":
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
        elif self.solver_name == "fatrop":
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
                qp_opts |= {"print_iter": False, "print_header": False, "print_info": False}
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
        self.solve(0.5 * (p.soc_lower + p.soc_upper), stage)

    # -- solving ---------------------------------------------------------------------------------

    def initial_guess(self, soc0: float, stage: StageData) -> FloatArray:
        """Cold start: SOC held, u in the middle of its bounds."""
        w = np.empty_like(self._lbx)
        w[0::STRIDE] = soc0
        w[1::STRIDE] = 0.5 * (stage.u_lower + stage.u_upper)
        return w

    def warm_start(self, solution: NmpcSolution) -> Guess:
        """The next step's initial guess from this step's solution."""
        return self.shift(solution.primal, solution.lam_x, solution.lam_g)

    def shift(self, primal: FloatArray, lam_x: FloatArray, lam_g: FloatArray) -> Guess:
        """A guess one step on: stage k+1 becomes stage k, the last stage repeats."""
        s, r = STRIDE, ROWS
        return (
            np.concatenate([primal[s:], primal[-s:]]),
            np.concatenate([lam_x[s:], lam_x[-s:]]),
            np.concatenate([lam_g[r:], lam_g[-r:]]),
        )

    def solve(self, soc0: float, stage: StageData, guess: Guess | None = None) -> NmpcSolution:
        s = STRIDE
        lbx = self._lbx.copy()
        ubx = self._ubx.copy()
        lbx[0] = ubx[0] = soc0
        lbx[1::s] = stage.u_lower
        ubx[1::s] = stage.u_upper
        if guess is None:
            w0 = self.initial_guess(soc0, stage)
            lam_x0, lam_g0 = self._zero_lam_x, self._zero_lam_g
        else:
            w0, lam_x0, lam_g0 = guess
        w0 = np.clip(w0, lbx, ubx)
        args: dict[str, Any] = {
            "x0": w0,
            "p": stage.parameters.ravel(order="F"),
            "lbx": lbx,
            "ubx": ubx,
            "lbg": self._lbg_dm,
            "ubg": self._ubg_dm,
        }
        if self._warm_multipliers:
            args["lam_x0"] = lam_x0
            args["lam_g0"] = lam_g0
        t0 = perf_counter()
        try:
            out = self._nlpsol.call(args)
        except RuntimeError:
            elapsed = perf_counter() - t0
            stats = self._nlpsol.stats()
            status = str(stats.get("return_status", "failed"))
            return self._failed(w0, status, int(stats.get("iter_count", -1)), elapsed)
        elapsed = perf_counter() - t0
        iterations = int(self._nlpsol.stats().get("iter_count", -1)) if self.record_iterations else -1
        primal = out["x"].full().ravel()
        status = self._check(primal, lbx, ubx, out["g"].full().ravel(), elapsed)
        u = primal[1::s]
        if status == ACCEPTED:
            u = np.where(stage.driving, np.clip(u, stage.u_lower, stage.u_upper), 0.0)
        if self._warm_multipliers:
            lam_x, lam_g = out["lam_x"].full().ravel(), out["lam_g"].full().ravel()
        else:
            lam_x, lam_g = self._zero_lam_x, self._zero_lam_g
        return NmpcSolution(
            u=u,
            soc=primal[0::s].copy(),
            status=status,
            solver_status="success",
            iterations=iterations,
            solve_time_s=elapsed,
            objective_g=float(out["f"]),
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
            return "time-cap"
        return ACCEPTED
