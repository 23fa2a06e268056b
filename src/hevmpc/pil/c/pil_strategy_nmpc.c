/* pil_strategy_nmpc.c: NMPC, a port of hevmpc.policies.nmpc.NmpcPolicy.step around CasADi's
 * generated SQP solver (pil_nmpc_casadi.c); its dimensions and bounds are pil_nmpc_data.h. */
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
