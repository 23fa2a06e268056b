/* pil_nmpc_common.c: the NMPC ports' shared code around CasADi's generated SQP solver
 * (pil_nmpc_casadi.c), a port of hevmpc.policies.nmpc_solver.NmpcSolver.solve (the warm or cold
 * start, the seed, the solver's call, the acceptance checks), NmpcSolver.shift and
 * NmpcPolicy._shifted_plan, on the plan and guess both ports keep (pil_nmpc_common.h). In full
 * operation (PIL_NMPC_FULL_OPERATION) the seed also refuses splits above the SOC's upper bound, as
 * NmpcSolver._seed_stage does there. */
#include "pil_nmpc_common.h"

#include <math.h>
#include <string.h>

#include "pil_controller.h"
#include "pil_nmpc_casadi.h"
#include "pil_nmpc_data.h"

#define N PIL_NMPC_HORIZON
#define P PIL_NMPC_P
#define NP PIL_NMPC_NLP_PARAMETERS
#define NX PIL_NMPC_NX
#define NG PIL_NMPC_NG
#define S PIL_NMPC_STRIDE
#define R PIL_NMPC_ROWS

int pil_sqp_converged;
int pil_sqp_iterations;

pil_nmpc_memory pil_nmpc;

static const casadi_real *work_arg[PIL_NMPC_SZ_ARG];
static casadi_real *work_res[PIL_NMPC_SZ_RES];
static casadi_int work_iw[PIL_NMPC_SZ_IW];
static casadi_real work_w[PIL_NMPC_SZ_W];
static int solver_memory = -1;

void pil_nmpc_reset(void)
{
    if (solver_memory < 0) solver_memory = PIL_NMPC_SOLVE_CHECKOUT();
    if (solver_memory < 0) solver_memory = 0;
    pil_nmpc.has_plan = 0;
    pil_nmpc.plan_age = 0;
    pil_nmpc.has_guess = 0;
}

void pil_nmpc_stage_bounds(pil_nmpc_stage *s, int k, double lower, double upper, int driving)
{
    const double *p = s->p + k * P;
    lower = pil_np_minimum(lower, pil_np_maximum(upper - PIL_NMPC_MIN_SPLIT_INTERVAL, 0.0));
    s->u_lower[k] = lower;
    s->u_upper[k] = upper;
    s->driving[k] = driving;
    if (!(isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]) && isfinite(p[3]) && isfinite(lower)
          && isfinite(upper))) {
        s->finite = 0;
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
    shift_vector(primal, NX, S, pil_nmpc.guess);
    shift_vector(lam_x, NX, S, pil_nmpc.guess_lam_x);
    shift_vector(lam_g, NG, R, pil_nmpc.guess_lam_g);
}

#if PIL_NMPC_SEED_POINTS > 0
/* NmpcSolver._seed_stage: stage k's split in w becomes the cheapest of the candidate splits from
 * SOC w[S k] (none beyond the power limit, in full operation above the SOC's upper bound nor, with
 * hard bounds, below the SOC floor; the first of equal ones, as numpy.argmin), SOC(k+1) where it
 * leads */
static void seed_stage(double *w, int k, const pil_nmpc_stage *s)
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
            if (PIL_NMPC_FULL_OPERATION && soc_next[i] > PIL_NMPC_SOC_UPPER) bad = 1;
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

int pil_nmpc_solve(double soc0, const pil_nmpc_stage *s, int kind, const int *reseed, int n_reseed,
                   pil_nmpc_answer *a, int *reason)
{
    double lbx[NX], ubx[NX], x0[NX], g[NG], lam_p[NP];
    int i, k, ret;
    memcpy(lbx, pil_nmpc_lbx, sizeof lbx);
    memcpy(ubx, pil_nmpc_ubx, sizeof ubx);
    lbx[0] = ubx[0] = soc0;
    for (k = 0; k < N; ++k) {
        lbx[1 + S * k] = s->u_lower[k];
        ubx[1 + S * k] = s->u_upper[k];
    }
    if (kind != PIL_NMPC_GUESS_COLD) {
        memcpy(x0, pil_nmpc.guess, sizeof x0);
    } else { /* cold start: SOC held, u in the middle of its bounds */
        for (i = 0; i < NX; ++i) x0[i] = 0.0;
        for (i = 0; i < NX; i += S) x0[i] = soc0;
        for (k = 0; k < N; ++k) x0[1 + S * k] = 0.5 * (s->u_lower[k] + s->u_upper[k]);
    }
    for (i = 0; i < NX; ++i) x0[i] = pil_np_clip(x0[i], lbx[i], ubx[i]);
#if PIL_NMPC_SEED_POINTS > 0
    /* the seed: the stages to seed afresh, then the stage entering the horizon; every stage on a
     * cold start */
    x0[0] = soc0;
    if (kind == PIL_NMPC_GUESS_COLD) {
        for (k = 0; k < N; ++k) seed_stage(x0, k, s);
    } else {
        for (i = 0; i < n_reseed; ++i) seed_stage(x0, reseed[i], s);
        seed_stage(x0, N - 1, s);
    }
    for (i = 0; i < NX; ++i) x0[i] = pil_np_clip(x0[i], lbx[i], ubx[i]);
#else
    (void)reseed;
    (void)n_reseed;
#endif
    work_arg[0] = x0;
    work_arg[1] = s->p;
    work_arg[2] = lbx;
    work_arg[3] = ubx;
    work_arg[4] = pil_nmpc_lbg;
    work_arg[5] = pil_nmpc_ubg;
    /* the kept multipliers if warm-started with them; else zeros (NULL: the generated code clears them) */
    work_arg[6] = PIL_NMPC_WARM_MULTIPLIERS && kind == PIL_NMPC_GUESS_KEPT ? pil_nmpc.guess_lam_x : 0;
    work_arg[7] = PIL_NMPC_WARM_MULTIPLIERS && kind == PIL_NMPC_GUESS_KEPT ? pil_nmpc.guess_lam_g : 0;
    work_res[0] = a->primal;
    work_res[1] = &a->objective_g;
    work_res[2] = g;
    work_res[3] = a->lam_x;
    work_res[4] = a->lam_g;
    work_res[5] = lam_p;
    pil_sqp_converged = 0;
    pil_sqp_iterations = 0;
    ret = PIL_NMPC_SOLVE(work_arg, work_res, work_iw, work_w, solver_memory);
    if (ret != 0 || !pil_sqp_converged) {
        *reason = PIL_REASON_NOT_CONVERGED;
        return 0;
    }
    for (i = 0; i < NX; ++i) {
        if (!isfinite(a->primal[i])) {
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
        if (!(lbx[i] - PIL_NMPC_TOLERANCE <= a->primal[i] && a->primal[i] <= ubx[i] + PIL_NMPC_TOLERANCE)) {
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
        a->u[k] = s->driving[k] ? pil_np_clip(a->primal[1 + S * k], s->u_lower[k], s->u_upper[k]) : 0.0;
    }
    if (!PIL_NMPC_WARM_MULTIPLIERS) {
        memset(a->lam_x, 0, sizeof a->lam_x);
        memset(a->lam_g, 0, sizeof a->lam_g);
    }
    return 1;
}

void pil_nmpc_keep(const pil_nmpc_answer *a)
{
    memcpy(pil_nmpc.plan_u, a->u, sizeof pil_nmpc.plan_u);
    pil_nmpc.has_plan = 1;
    pil_nmpc.plan_age = 0;
    shift_guess(a->primal, a->lam_x, a->lam_g);
    pil_nmpc.has_guess = 1;
}

int pil_nmpc_shifted_plan(double soc, const pil_nmpc_stage *s, double *u0)
{
    const double *plan_u = pil_nmpc.plan_u;
    double u_full[N], soc_path[N], fuel[N], power[N];
    int start, remaining, i, k;
    if (!pil_nmpc.has_plan) return 0;
    start = pil_nmpc.plan_age + 1;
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
    *u0 = pil_np_clip(plan_u[start], s->u_lower[0], s->u_upper[0]);
    return 1;
}

void pil_nmpc_age_plan(void)
{
    if (pil_nmpc.has_plan) ++pil_nmpc.plan_age;
    if (pil_nmpc.has_guess) shift_guess(pil_nmpc.guess, pil_nmpc.guess_lam_x, pil_nmpc.guess_lam_g);
}

void pil_nmpc_forget(void)
{
    pil_nmpc.has_plan = 0;
    pil_nmpc.has_guess = 0;
}

void pil_nmpc_get_guess(double *state)
{
    memcpy(state, pil_nmpc.guess, sizeof pil_nmpc.guess);
    memcpy(state + NX, pil_nmpc.guess_lam_x, sizeof pil_nmpc.guess_lam_x);
    memcpy(state + 2 * NX, pil_nmpc.guess_lam_g, sizeof pil_nmpc.guess_lam_g);
}

void pil_nmpc_set_guess(const double *state)
{
    memcpy(pil_nmpc.guess, state, sizeof pil_nmpc.guess);
    memcpy(pil_nmpc.guess_lam_x, state + NX, sizeof pil_nmpc.guess_lam_x);
    memcpy(pil_nmpc.guess_lam_g, state + 2 * NX, sizeof pil_nmpc.guess_lam_g);
}
