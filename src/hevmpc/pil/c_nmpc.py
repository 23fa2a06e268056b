"""NMPC (``policies/nmpc.py``) as self-contained C: CasADi's generated SQP solver plus the policy.

The NLP and the solver are the Python policy's own: ``NmpcPolicy`` with ``solver="sqp"``, whose
``NmpcSolver`` transcribes the ``NmpcProblem`` (paper Eq. 4) on the model its settings name
(``model = "polynomial"``, the paper's Eq. 2 fit, or ``"smooth"``, B-splines of the plant's maps,
which CasADi generates as de Boor evaluations on the maps' knots) and hands it to CasADi's
``sqpmethod`` with the ``qrqp`` QP solver (forced here if the settings name ``hpipm``, which does
not generate self-contained C). CasADi's ``CodeGenerator`` writes that very solver, the model
rollout (for the shifted-plan check) and the seed's candidate evaluation into
``pil_nmpc_casadi.c``: plain C, no allocation, libm only. Two lines are patched into it so that
the C end knows what CasADi's ``stats()`` would say in Python: whether the convergence test
passed (``success``; the generated code returns 0 either way) and the iteration count.

Around the solver, ``pil_strategy_nmpc.c`` ports ``NmpcPolicy.step``: the stage data from the
preview, the warm start (the previous solution and, if the settings say so, its multipliers,
shifted by one stage), the seed of the stage entering the horizon (every stage on a cold start:
the cheapest of ``seed_split_points`` candidate splits by the model), the acceptance checks, and
the fallbacks (the rest of the previous plan while the model says it stays feasible, else the
rule).

Two differences by design, the same in the Python reference (``python_nmpc``):

- no rescue solver: the settings' ``sqp.rescue`` (fatrop or IPOPT re-solving a failed SQP step)
  is a C++ library, not generated code; the reference runs with ``sqp.rescue = "none"``, so a
  failed SQP step falls back on both ends;
- no wall-time cap in C: the Python policy also rejects a solve slower than
  ``max_solve_time_s``; the C one does not, so that its decisions do not depend on the speed of
  the machine (the emulator's above all). Its times are measured and reported instead.
"""

from __future__ import annotations

import math
import re
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca

from hevmpc.pil.c_rule import c_double, rule_files
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings
from hevmpc.policies.nmpc_solver import NmpcSolver
from hevmpc.vehicle.vehicle import Vehicle

CASADI_BASENAME = "pil_nmpc_casadi"
NMPC_DATA = "pil_nmpc_data.h"
NMPC_SOURCE = "pil_strategy_nmpc.c"
PORTED_STAGE_PARAMETERS = (
    "drive_torque_nm",
    "engine_speed_radps",
    "motor_speed_radps",
    "regen_torque_nm",
    "driving",
    "moving",
    "braking",
)
"""The rows of ``StageData.parameters`` that ``pil_strategy_nmpc.c`` fills, in this order."""
_CONVERGENCE = re.compile(r"if \(iter_count >= 0 && pr_inf < ([^&]+) && du_inf < ([^)]+)\) break;")
_ITERATION = "iter_count++;"


def pil_settings(settings: NmpcSettings | None = None) -> NmpcSettings:
    """The NMPC settings with a solver that generates self-contained C: sqpmethod + qrqp, and
    no rescue solver (fatrop and IPOPT are C++ libraries, not generated code)."""
    s = settings or default_nmpc_settings()
    sqp = s.sqp.model_copy(update={"qpsol": "qrqp", "rescue": "none"})
    return s.model_copy(update={"jit": False, "sqp": sqp})


def python_nmpc(vehicle: Vehicle, settings: NmpcSettings | None = None) -> NmpcPolicy:
    """The Python NMPC policy the C code is generated from and checked against: ``settings``
    (default: ``default_nmpc.toml``) with ``pil_settings`` applied."""
    return NmpcPolicy(vehicle, settings=pil_settings(settings), solver="sqp")


def _c_real(value: float) -> str:
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return c_double(value)


def _c_reals(name: str, values: Any) -> str:
    items = [_c_real(float(v)) for v in values]
    rows = [", ".join(items[i : i + 4]) for i in range(0, len(items), 4)]
    body = ",\n    ".join(rows)
    return f"static const double {name}[{len(items)}] = {{\n    {body}\n}};\n"


def _generated_casadi(solver: NmpcSolver) -> dict[str, str]:
    """CasADi's C of the solver and the rollout, patched to report convergence."""
    with tempfile.TemporaryDirectory(prefix="hevmpc-pil-casadi-") as tmp:
        generator = ca.CodeGenerator(f"{CASADI_BASENAME}.c", {"with_header": True})
        generator.add(solver._nlpsol)
        generator.add(solver.rollout)
        if solver._seed is not None:
            generator.add(solver._seed)
        generator.generate(tmp + "/")
        source = (Path(tmp) / f"{CASADI_BASENAME}.c").read_text()
        header = (Path(tmp) / f"{CASADI_BASENAME}.h").read_text()
    if len(_CONVERGENCE.findall(source)) != 1 or source.count(_ITERATION) != 1:
        raise RuntimeError(
            "CasADi's generated sqpmethod has changed: cannot find its convergence test "
            f"({_CONVERGENCE.pattern}) and iteration counter exactly once"
        )
    source = _CONVERGENCE.sub(
        r"if (iter_count >= 0 && pr_inf < \1 && du_inf < \2) { pil_sqp_converged = 1; break; }", source
    )
    source = source.replace(_ITERATION, "iter_count++; pil_sqp_iterations = (int)iter_count;")
    first_code = source.index("\n", source.rindex("#include")) + 1
    source = (
        source[:first_code]
        + "\n/* hevmpc.pil: what CasADi's stats() would report (set by the patched lines below) */\n"
        + "extern int pil_sqp_converged;\nextern int pil_sqp_iterations;\n"
        + source[first_code:]
    )
    notice = "/* Generated by CasADi's CodeGenerator for hevmpc.pil (two lines patched); do not edit. */\n"
    return {f"{CASADI_BASENAME}.c": notice + source, f"{CASADI_BASENAME}.h": notice + header}


def nmpc_data_text(policy: NmpcPolicy) -> str:
    solver = policy.solver
    problem = policy.problem
    settings = policy.settings
    nlpsol, rollout = solver._nlpsol, solver.rollout
    functions = [nlpsol, rollout] + ([solver._seed] if solver._seed is not None else [])
    n = problem.horizon
    nx = int(nlpsol.sparsity_in("x0").numel())
    ng = int(nlpsol.sparsity_in("lbg").numel())
    stride = (nx - 1) // n
    rows = ng // n
    sizes = {
        "SZ_ARG": max(f.sz_arg() for f in functions),
        "SZ_RES": max(f.sz_res() for f in functions),
        "SZ_IW": max(1, *(f.sz_iw() for f in functions)),
        "SZ_W": max(1, *(f.sz_w() for f in functions)),
    }
    grid = solver._seed_grid
    seed = ""
    if solver._seed is not None:
        seed = f"#define PIL_NMPC_SEED {solver._seed.name()}\n" + _c_reals("pil_nmpc_seed_grid", grid)
    size_lines = "\n".join(f"#define PIL_NMPC_{k} {v}" for k, v in sizes.items())
    return f"""/* pil_nmpc_data.h: the NMPC's dimensions, bounds and tolerances (the Python policy's).
 * Generated by hevmpc.pil; do not edit. Decision vector: stage by stage SOC(k), u(k), ...;
 * then SOC(N). Parameters: one column of {len(STAGE_PARAMETERS)} per step (StageData). */
#ifndef PIL_NMPC_DATA_H
#define PIL_NMPC_DATA_H

#include <math.h>

#define PIL_NMPC_HORIZON {n}
#define PIL_NMPC_P {len(STAGE_PARAMETERS)}
#define PIL_NMPC_NX {nx}
#define PIL_NMPC_NG {ng}
#define PIL_NMPC_STRIDE {stride}
#define PIL_NMPC_ROWS {rows}
#define PIL_NMPC_WARM_MULTIPLIERS {int(bool(solver._warm_multipliers))}
#define PIL_NMPC_SOLVE {nlpsol.name()}
#define PIL_NMPC_SOLVE_CHECKOUT {nlpsol.name()}_checkout
#define PIL_NMPC_ROLLOUT {rollout.name()}
{size_lines}

#define PIL_NMPC_TOLERANCE {c_double(settings.acceptance_tolerance)}
#define PIL_NMPC_MIN_SPLIT_INTERVAL {c_double(settings.min_split_interval)}
#define PIL_NMPC_SOC_LOWER {c_double(problem.soc_lower)}
#define PIL_NMPC_SOC_UPPER {c_double(problem.soc_upper)}
#define PIL_NMPC_POWER_LIMIT_W {c_double(problem.power_limit_w)}
#define PIL_NMPC_SOFT {int(problem.soft)}
#define PIL_NMPC_SOC_FLOOR {c_double(problem.soc_lower + problem.soc_bounds.lower_backoff)}

/* seed of the stage entering the horizon (NmpcSolver._seed_stage), on {len(grid)} splits */
#define PIL_NMPC_SEED_POINTS {len(grid)}
{seed}
{_c_reals("pil_nmpc_lbx", solver._lbx)}
{_c_reals("pil_nmpc_ubx", solver._ubx)}
{_c_reals("pil_nmpc_lbg", solver._lbg)}
{_c_reals("pil_nmpc_ubg", solver._ubg)}
#endif /* PIL_NMPC_DATA_H */
"""


NMPC_SOURCE_TEXT = """/* pil_strategy_nmpc.c: NMPC, a port of hevmpc.policies.nmpc.NmpcPolicy.step around
 * CasADi's generated SQP solver. Generated by hevmpc.pil; do not edit. */
#include <math.h>
#include <string.h>

#include "pil_controller.h"
#include "pil_nmpc_casadi.h"
#include "pil_nmpc_data.h"
#include "pil_rule.h"

#define N PIL_NMPC_HORIZON
#define P PIL_NMPC_P
#define NX PIL_NMPC_NX
#define NG PIL_NMPC_NG
#define S PIL_NMPC_STRIDE
#define R PIL_NMPC_ROWS

#if PIL_NMPC_HORIZON != PIL_HORIZON
#error "the NMPC's horizon differs from the preview's"
#endif

int pil_sqp_converged;
int pil_sqp_iterations;

typedef struct {
    double p[P * N]; /* column k: StageData.parameters[:, k] */
    double u_lower[N];
    double u_upper[N];
    int driving[N];
    int finite;
} stage_data;

/* the state carried from step to step (NmpcPolicy._plan, _plan_age, _guess) */
static int has_plan, plan_age, has_guess;
static double plan_u[N];
static double guess[NX], guess_lam_x[NX], guess_lam_g[NG];

static const casadi_real *work_arg[PIL_NMPC_SZ_ARG];
static casadi_real *work_res[PIL_NMPC_SZ_RES];
static casadi_int work_iw[PIL_NMPC_SZ_IW];
static casadi_real work_w[PIL_NMPC_SZ_W];
static int solver_memory = -1;

/* NumPy's maximum and minimum: NaN in, NaN out */
static double np_maximum(double a, double b) { return (a != a || b != b) ? NAN : (a >= b ? a : b); }
static double np_minimum(double a, double b) { return (a != a || b != b) ? NAN : (a <= b ? a : b); }
static double np_clip(double a, double lo, double hi) { return np_minimum(np_maximum(a, lo), hi); }

/* StageData.from_preview */
static void stage_from_preview(const pil_obs *obs, stage_data *s)
{
    int k;
    s->finite = 1;
    for (k = 0; k < N; ++k) {
        double td = obs->preview_demand_torque_nm[k];
        int moving = obs->preview_moving[k] != 0.0;
        int driving = moving && td > 0;
        int braking = moving != driving;
        double *p = s->p + k * P;
        double inverse_td, upper, lower;
        p[0] = td * (double)driving;
        p[1] = obs->preview_engine_speed_radps[k];
        p[2] = obs->preview_motor_speed_radps[k];
        p[3] = np_maximum(td, -obs->preview_motor_max_generator_torque_nm[k]) * (double)braking;
        p[4] = driving;
        p[5] = moving;
        p[6] = braking;
        inverse_td = 1.0 / (driving ? td : 1.0);
        upper = driving ? np_minimum(1.0, obs->preview_engine_max_torque_nm[k] * inverse_td) : 1.0;
        lower = driving ? np_maximum(0.0, 1.0 - obs->preview_motor_max_torque_nm[k] * inverse_td) : 0.0;
        lower = np_minimum(lower, np_maximum(upper - PIL_NMPC_MIN_SPLIT_INTERVAL, 0.0));
        s->u_lower[k] = lower;
        s->u_upper[k] = upper;
        s->driving[k] = driving;
        if (!(isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]) && isfinite(p[3]) && isfinite(lower)
              && isfinite(upper))) {
            s->finite = 0;
        }
    }
}

/* NmpcSolver.shift of one vector of n, stage k+1 becoming stage k (the last one repeats) */
static void shift_vector(const double *v, int n, int stride, double *out)
{
    double tmp[NX > NG ? NX : NG];
    memcpy(tmp, v + stride, sizeof(double) * (size_t)(n - stride));
    memcpy(tmp + n - stride, v + n - stride, sizeof(double) * (size_t)stride);
    memcpy(out, tmp, sizeof(double) * (size_t)n);
}

static void shift_guess(const double *primal, const double *lam_x, const double *lam_g)
{
    shift_vector(primal, NX, S, guess);
    shift_vector(lam_x, NX, S, guess_lam_x);
    shift_vector(lam_g, NG, R, guess_lam_g);
}

#if PIL_NMPC_SEED_POINTS > 0
/* NmpcSolver._seed_stage: stage k's split in w becomes the cheapest of the candidate splits from
 * SOC w[S k] (none beyond the power limit nor, with hard bounds, below the SOC floor; the first
 * of equal ones, as numpy.argmin), SOC(k+1) where it leads */
static void seed_stage(double *w, int k, const stage_data *s)
{
    double cost[PIL_NMPC_SEED_POINTS], soc_next[PIL_NMPC_SEED_POINTS], power[PIL_NMPC_SEED_POINTS];
    double soc = w[S * k], lo = s->u_lower[k], hi = s->u_upper[k], best_cost = 0.0;
    int i, best = 0;
    work_arg[0] = &soc;
    work_arg[1] = &lo;
    work_arg[2] = &hi;
    work_arg[3] = s->p + k * P;
    work_res[0] = cost;
    work_res[1] = soc_next;
    work_res[2] = power;
    PIL_NMPC_SEED(work_arg, work_res, work_iw, work_w, 0);
    if (s->driving[k]) { /* else u has no effect: pinned to its lower bound 0 */
        for (i = 0; i < PIL_NMPC_SEED_POINTS; ++i) {
            int bad = power[i] > PIL_NMPC_POWER_LIMIT_W;
            double c;
            if (!PIL_NMPC_SOFT && soc_next[i] < PIL_NMPC_SOC_FLOOR) bad = 1;
            c = bad || !isfinite(cost[i]) ? INFINITY : cost[i];
            if (i == 0 || c < best_cost) {
                best = i;
                best_cost = c;
            }
        }
    }
    w[S * k + 1] = lo + (hi - lo) * pil_nmpc_seed_grid[best];
    if (isfinite(soc_next[best])) w[S * (k + 1)] = soc_next[best];
}
#endif

/* NmpcSolver.solve with the acceptance checks of NmpcSolver._check; 1 if accepted. */
static int solve(double soc0, const stage_data *s, double *u, int *reason)
{
    double lbx[NX], ubx[NX], x0[NX], primal[NX], g[NG], lam_x[NX], lam_g[NG], lam_p[P * N], f;
    int i, k, ret;
    memcpy(lbx, pil_nmpc_lbx, sizeof lbx);
    memcpy(ubx, pil_nmpc_ubx, sizeof ubx);
    lbx[0] = ubx[0] = soc0;
    for (k = 0; k < N; ++k) {
        lbx[1 + S * k] = s->u_lower[k];
        ubx[1 + S * k] = s->u_upper[k];
    }
    if (has_guess) {
        memcpy(x0, guess, sizeof x0);
    } else { /* cold start: SOC held, u in the middle of its bounds */
        for (i = 0; i < NX; ++i) x0[i] = 0.0;
        for (i = 0; i < NX; i += S) x0[i] = soc0;
        for (k = 0; k < N; ++k) x0[1 + S * k] = 0.5 * (s->u_lower[k] + s->u_upper[k]);
    }
    for (i = 0; i < NX; ++i) x0[i] = np_clip(x0[i], lbx[i], ubx[i]);
#if PIL_NMPC_SEED_POINTS > 0
    /* the seed: the stage entering the horizon, every stage on a cold start */
    x0[0] = soc0;
    if (has_guess) {
        seed_stage(x0, N - 1, s);
    } else {
        for (k = 0; k < N; ++k) seed_stage(x0, k, s);
    }
    for (i = 0; i < NX; ++i) x0[i] = np_clip(x0[i], lbx[i], ubx[i]);
#endif
    work_arg[0] = x0;
    work_arg[1] = s->p;
    work_arg[2] = lbx;
    work_arg[3] = ubx;
    work_arg[4] = pil_nmpc_lbg;
    work_arg[5] = pil_nmpc_ubg;
    /* zero multipliers unless warm-started (NULL: the generated code clears them) */
    work_arg[6] = PIL_NMPC_WARM_MULTIPLIERS && has_guess ? guess_lam_x : 0;
    work_arg[7] = PIL_NMPC_WARM_MULTIPLIERS && has_guess ? guess_lam_g : 0;
    work_res[0] = primal;
    work_res[1] = &f;
    work_res[2] = g;
    work_res[3] = lam_x;
    work_res[4] = lam_g;
    work_res[5] = lam_p;
    pil_sqp_converged = 0;
    pil_sqp_iterations = 0;
    ret = PIL_NMPC_SOLVE(work_arg, work_res, work_iw, work_w, solver_memory);
    if (ret != 0 || !pil_sqp_converged) {
        *reason = PIL_REASON_NOT_CONVERGED;
        return 0;
    }
    for (i = 0; i < NX; ++i) {
        if (!isfinite(primal[i])) {
            *reason = PIL_REASON_NON_FINITE;
            return 0;
        }
    }
    for (i = 0; i < NG; ++i) {
        if (!isfinite(g[i])) {
            *reason = PIL_REASON_NON_FINITE;
            return 0;
        }
    }
    for (i = 0; i < NX; ++i) {
        if (!(lbx[i] - PIL_NMPC_TOLERANCE <= primal[i] && primal[i] <= ubx[i] + PIL_NMPC_TOLERANCE)) {
            *reason = PIL_REASON_OUT_OF_BOUNDS;
            return 0;
        }
    }
    for (i = 0; i < NG; ++i) {
        if (!(pil_nmpc_lbg[i] - PIL_NMPC_TOLERANCE <= g[i] && g[i] <= pil_nmpc_ubg[i] + PIL_NMPC_TOLERANCE)) {
            *reason = PIL_REASON_OUT_OF_BOUNDS;
            return 0;
        }
    }
    for (k = 0; k < N; ++k) {
        u[k] = s->driving[k] ? np_clip(primal[1 + S * k], s->u_lower[k], s->u_upper[k]) : 0.0;
    }
    if (!PIL_NMPC_WARM_MULTIPLIERS) {
        memset(lam_x, 0, sizeof lam_x);
        memset(lam_g, 0, sizeof lam_g);
    }
    shift_guess(primal, lam_x, lam_g);
    has_guess = 1;
    return 1;
}

/* NmpcPolicy._shifted_plan: the rest of the kept plan, if the model says it stays feasible */
static int shifted_plan(double soc, const stage_data *s, double *u0)
{
    double u_full[N], soc_path[N], fuel[N], power[N];
    int start, remaining, i, k;
    if (!has_plan) return 0;
    start = plan_age + 1;
    remaining = N - start;
    if (remaining <= 0 || !isfinite(soc)) return 0;
    for (k = 0; k < remaining; ++k) {
        for (i = 0; i < P; ++i) {
            if (!isfinite(s->p[k * P + i])) return 0;
        }
        if (plan_u[start + k] < s->u_lower[k] - PIL_NMPC_TOLERANCE
            || plan_u[start + k] > s->u_upper[k] + PIL_NMPC_TOLERANCE) {
            return 0;
        }
    }
    for (k = 0; k < N; ++k) u_full[k] = k < remaining ? plan_u[start + k] : 0.0;
    work_arg[0] = &soc;
    work_arg[1] = u_full;
    work_arg[2] = s->p;
    work_res[0] = soc_path;
    work_res[1] = fuel;
    work_res[2] = power;
    if (PIL_NMPC_ROLLOUT(work_arg, work_res, work_iw, work_w, 0) != 0) return 0;
    for (k = 0; k < remaining; ++k) {
        if (!isfinite(soc_path[k]) || soc_path[k] < PIL_NMPC_SOC_LOWER - PIL_NMPC_TOLERANCE
            || soc_path[k] > PIL_NMPC_SOC_UPPER + PIL_NMPC_TOLERANCE
            || power[k] > PIL_NMPC_POWER_LIMIT_W * (1 + PIL_NMPC_TOLERANCE)) {
            return 0;
        }
    }
    *u0 = np_clip(plan_u[start], s->u_lower[0], s->u_upper[0]);
    return 1;
}

void pil_controller_reset(void)
{
    if (solver_memory < 0) solver_memory = PIL_NMPC_SOLVE_CHECKOUT();
    if (solver_memory < 0) solver_memory = 0;
    has_plan = 0;
    plan_age = 0;
    has_guess = 0;
}

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    static stage_data stage;
    double u[N], u0;
    int reason = PIL_REASON_OK;
    stage_from_preview(obs, &stage);
    if (!(isfinite(obs->soc) && stage.finite)) {
        reason = PIL_REASON_NON_FINITE_INPUT;
    } else if (solve(obs->soc, &stage, u, &reason)) {
        memcpy(plan_u, u, sizeof plan_u);
        has_plan = 1;
        plan_age = 0;
        decision->u = u[0];
        decision->source = PIL_SOURCE_NMPC;
        decision->iterations = pil_sqp_iterations;
        return;
    }
    /* NmpcPolicy._fall_back */
    decision->fallback = 1.0;
    decision->reason = reason;
    decision->iterations = pil_sqp_iterations;
    if (shifted_plan(obs->soc, &stage, &u0)) {
        ++plan_age;
        if (has_guess) shift_guess(guess, guess_lam_x, guess_lam_g);
        decision->u = u0;
        decision->source = PIL_SOURCE_SHIFTED_PLAN;
        return;
    }
    has_plan = 0;
    has_guess = 0;
    u0 = pil_rule_decide(obs);
    if (!isfinite(u0)) u0 = 1.0;
    decision->u = pil_py_min(pil_py_max(u0, 0.0), 1.0);
    decision->source = PIL_SOURCE_RULE;
}

/* state: has_plan, plan_age, has_guess, plan_u[N], guess[NX], guess_lam_x[NX], guess_lam_g[NG] */
void pil_controller_get_state(double *state)
{
    state[0] = has_plan;
    state[1] = plan_age;
    state[2] = has_guess;
    memcpy(state + 3, plan_u, sizeof plan_u);
    memcpy(state + 3 + N, guess, sizeof guess);
    memcpy(state + 3 + N + NX, guess_lam_x, sizeof guess_lam_x);
    memcpy(state + 3 + N + 2 * NX, guess_lam_g, sizeof guess_lam_g);
}

void pil_controller_set_state(const double *state)
{
    has_plan = state[0] != 0.0;
    plan_age = (int)state[1];
    has_guess = state[2] != 0.0;
    memcpy(plan_u, state + 3, sizeof plan_u);
    memcpy(guess, state + 3 + N, sizeof guess);
    memcpy(guess_lam_x, state + 3 + N + NX, sizeof guess_lam_x);
    memcpy(guess_lam_g, state + 3 + N + 2 * NX, sizeof guess_lam_g);
}
"""


def nmpc_state_doubles(policy: NmpcPolicy) -> int:
    nx = int(policy.solver._nlpsol.sparsity_in("x0").numel())
    ng = int(policy.solver._nlpsol.sparsity_in("lbg").numel())
    return 3 + policy.problem.horizon + 2 * nx + ng


def nmpc_files(policy: NmpcPolicy) -> dict[str, str]:
    if tuple(STAGE_PARAMETERS) != PORTED_STAGE_PARAMETERS:
        raise RuntimeError(
            f"NMPC stage parameters are now {STAGE_PARAMETERS}; pil_strategy_nmpc.c fills "
            f"{PORTED_STAGE_PARAMETERS}: port StageData.from_preview again"
        )
    solver = policy.solver
    if solver.solver_name != "sqp" or policy.settings.sqp.qpsol != "qrqp":
        raise ValueError("the C NMPC is generated from the sqp solver with qrqp (use python_nmpc)")
    if solver.rescue_name is not None:
        raise ValueError(f"the C NMPC has no {solver.rescue_name} rescue (use python_nmpc: no rescue)")
    return {
        **rule_files(policy.vehicle),
        **_generated_casadi(solver),
        NMPC_DATA: nmpc_data_text(policy),
        NMPC_SOURCE: NMPC_SOURCE_TEXT,
    }
