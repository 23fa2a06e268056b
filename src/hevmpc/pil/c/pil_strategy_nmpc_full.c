/* pil_strategy_nmpc_full.c: NMPC of full-hybrid operation, a port of
 * hevmpc.policies.nmpc.NmpcPolicy._step_full with hevmpc.policies.nmpc_full.ScheduleSearch around
 * CasADi's generated SQP solver (pil_nmpc_casadi.c: the full NLP, the engine state of a schedule in
 * its stage parameters, the lambda offset its last parameter). Dimensions and bounds are
 * pil_nmpc_data.h, the schedule search's and the integral feedback's constants
 * pil_nmpc_full_data.h, the plant's rules pil_full.c, the last fallback the full rule
 * (pil_rule_full.c). Every step:
 *   standstill: engine off, no solve (the kept plan ages by one step);
 *   else the admissible engine-state schedules (at most PIL_NMPC_FULL_SWITCHES switches), priced
 *   on the component maps and sorted (the screening), the NLP of the PIL_NMPC_FULL_CANDIDATES
 *   cheapest (0: all) from the kept plan's warm start, the cheapest accepted with its starts' and
 *   idling fuel applied; if none is accepted, the kept plan shifted with its engine state if the
 *   plant accepts it and the model says it stays feasible, else the full rule;
 *   then the integral of SOC - SOC_ref, the lambda offset of the next step.
 * The solver's call, the seed, the guess's shift and the shifted plan's check follow
 * pil_strategy_nmpc.c's (copied, with the full operation's differences: the schedule's warm
 * start, the seed's upper SOC bound, the lambda offset), so that the paper port's code stays
 * untouched. */
#include <math.h>
#include <string.h>

#include "pil_controller.h"
#include "pil_full.h"
#include "pil_nmpc_casadi.h"
#include "pil_nmpc_data.h"
#include "pil_nmpc_full_data.h"
#include "pil_rule_full.h"

#define N PIL_NMPC_HORIZON
#define P PIL_NMPC_P
#define NP PIL_NMPC_NLP_PARAMETERS
#define NX PIL_NMPC_NX
#define NG PIL_NMPC_NG
#define S PIL_NMPC_STRIDE
#define R PIL_NMPC_ROWS
/* schedules with at most two switches: a run of the other state over [i, j), 0 <= i <= j <= N */
#define MAX_SCHEDULES ((N + 1) * (N + 2) / 2)

#if PIL_NMPC_HORIZON != PIL_HORIZON
#error "the NMPC's horizon differs from the preview's"
#endif
#if NP != P * N + 1
#error "the full NLP's parameters are the stage columns and the lambda offset"
#endif
#if N > 128
#error "np_sum ports numpy's pairwise sum of up to 128 terms"
#endif

int pil_sqp_converged;
int pil_sqp_iterations;

typedef struct {
    double p[NP]; /* column k: StageData.parameters[:, k]; then the lambda offset */
    double u_lower[N];
    double u_upper[N];
    int driving[N]; /* u matters: moving, positive demand, the engine on */
    int finite;
} stage_data;

typedef struct {
    unsigned char engine_on[N];
    int starts;
    int idle_steps;
    double screen_g;
} schedule;

typedef struct {
    double primal[NX], lam_x[NX], lam_g[NG], u[N], objective_g;
} nlp_answer;

/* the state carried from step to step (NmpcPolicy._plan, _plan_age, _guess, _schedule,
 * _soc_integral_s) */
static int has_plan, plan_age, has_guess, has_schedule;
static double plan_u[N];
static unsigned char plan_engine_on[N];
static double guess[NX], guess_lam_x[NX], guess_lam_g[NG];
static double soc_integral_s;

static const casadi_real *work_arg[PIL_NMPC_SZ_ARG];
static casadi_real *work_res[PIL_NMPC_SZ_RES];
static casadi_int work_iw[PIL_NMPC_SZ_IW];
static casadi_real work_w[PIL_NMPC_SZ_W];
static int solver_memory = -1;

/* NumPy's maximum and minimum: NaN in, NaN out */
static double np_maximum(double a, double b) { return (a != a || b != b) ? NAN : (a >= b ? a : b); }
static double np_minimum(double a, double b) { return (a != a || b != b) ? NAN : (a <= b ? a : b); }
static double np_clip(double a, double lo, double hi) { return np_minimum(np_maximum(a, lo), hi); }

/* numpy.sum of a contiguous array: 0.0 + its pairwise sum (8 accumulators from 8 terms on) */
static double np_sum(const double *a, int n)
{
    double r[8], res;
    int i, j;
    if (n < 8) {
        res = 0.0;
        for (i = 0; i < n; ++i) res += a[i];
        return 0.0 + res;
    }
    for (j = 0; j < 8; ++j) r[j] = a[j];
    for (i = 8; i < n - (n % 8); i += 8) {
        for (j = 0; j < 8; ++j) r[j] += a[i + j];
    }
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) res += a[i];
    return 0.0 + res;
}

/* hevmpc.vehicle.equations.poly1: Horner, highest power first */
static double poly1(const double *c, int n, double x)
{
    double r = c[0];
    int i;
    for (i = 1; i < n; ++i) r = r * x + c[i];
    return r;
}

/* the prediction model's soc_next on its battery polynomials (paper Eq. 3), as the screening
 * evaluates it */
static double model_soc_next(double soc, double power_w)
{
    double voc = poly1(pil_nmpc_full_voc, PIL_NMPC_FULL_VOC_TERMS, soc);
    double r = power_w > 0 ? poly1(pil_nmpc_full_r_discharge, PIL_NMPC_FULL_R_DISCHARGE_TERMS, soc)
                           : poly1(pil_nmpc_full_r_charge, PIL_NMPC_FULL_R_CHARGE_TERMS, soc);
    double root = sqrt(np_maximum(voc * voc - 4.0 * r * power_w, 0.0));
    double current = (voc - root) / (2.0 * r);
    return soc - current * PIL_NMPC_FULL_MODEL_SAMPLE_TIME_S / PIL_NMPC_FULL_MODEL_CAPACITY_AS;
}

/* EquivalenceFactor.__call__: lambda(SOC), g per unit SOC */
static double lambda_of(double soc)
{
    double d = soc - PIL_NMPC_FULL_SOC_REF;
    return PIL_NMPC_FULL_LAMBDA0 + PIL_NMPC_FULL_KB * d + PIL_NMPC_FULL_KA * d * d;
}

/* NmpcPolicy.lambda_offset_g: the integral feedback's term, within its bound */
static double lambda_offset_g(void)
{
    double offset = PIL_NMPC_FULL_INTEGRAL_GAIN * soc_integral_s;
    return pil_py_min(pil_py_max(offset, -PIL_NMPC_FULL_OFFSET_LIMIT_G), PIL_NMPC_FULL_OFFSET_LIMIT_G);
}

/* NmpcPolicy._integrate_soc: add this step's SOC error, unless the term sits at its bound and the
 * error pushes it further */
static void integrate_soc(double soc)
{
    double error, term;
    if (PIL_NMPC_FULL_INTEGRAL_GAIN == 0.0 || !isfinite(soc)) return;
    error = soc - PIL_NMPC_FULL_SOC_REF;
    term = PIL_NMPC_FULL_INTEGRAL_GAIN * soc_integral_s;
    if ((term >= PIL_NMPC_FULL_OFFSET_LIMIT_G && error > 0) || (term <= -PIL_NMPC_FULL_OFFSET_LIMIT_G && error < 0)) {
        return;
    }
    soc_integral_s += error * PIL_NMPC_FULL_INTEGRAL_DT_S;
}

/* the preview's moving and driving (moving, positive demand) flags */
static void flags(const pil_obs *obs, int *moving, int *driving)
{
    int k;
    for (k = 0; k < N; ++k) {
        moving[k] = obs->preview_moving[k] != 0.0;
        driving[k] = moving[k] && obs->preview_demand_torque_nm[k] > 0;
    }
}

/* ScheduleSearch.hold_steps: steps a running engine must still run before it may stop */
static int hold_steps(double engine_on_time_s)
{
    double remaining;
    int steps;
    if (engine_on_time_s <= 0.0 || pil_full_may_stop(engine_on_time_s)) return 0;
    remaining = PIL_NMPC_FULL_MIN_ENGINE_ON_S - engine_on_time_s;
    steps = (int)ceil(remaining / PIL_NMPC_FULL_SAMPLE_TIME_S - PIL_NMPC_FULL_TIME_TOLERANCE_S);
    return steps > 1 ? steps : 1;
}

/* ScheduleSearch.motor_alone: whether the motor alone can drive each step (within its torque and
 * the battery's power bounds at the current SOC), and the battery power it draws */
static void motor_alone(const pil_obs *obs, const int *driving, int *ok, double *power)
{
    double p_lo, p_hi;
    int k;
    pil_full_power_bounds(obs->soc, &p_lo, &p_hi);
    for (k = 0; k < N; ++k) {
        double td = obs->preview_demand_torque_nm[k];
        power[k] = pil_full_motor_power(driving[k] ? td : 0.0, obs->preview_motor_speed_radps[k])
                   + PIL_NMPC_FULL_ACCESSORY_W;
        ok[k] = driving[k] && td <= obs->preview_motor_max_torque_nm[k] && power[k] >= p_lo && power[k] <= p_hi;
    }
}

/* nmpc_full.admissible_starts: 1 and the starts of eff, or 0 if the plant would refuse it (the
 * motor alone where it cannot drive, a stop before the minimum on-time) */
static int admissible_starts(const unsigned char *eff, int on_now, int hold, const int *moving, const int *driving,
                             const int *off_ok, int *starts)
{
    int on = on_now, ran = on_now ? PIL_NMPC_FULL_MIN_ON_STEPS - hold : 0, k;
    *starts = 0;
    for (k = 0; k < N; ++k) {
        if (!moving[k]) {
            on = 0;
            ran = 0;
            continue;
        }
        if (eff[k]) {
            if (!on) {
                ++*starts;
                on = 1;
                ran = 0;
            }
            ++ran;
            continue;
        }
        if (driving[k] && !off_ok[k]) return 0;
        if (on && ran < PIL_NMPC_FULL_MIN_ON_STEPS) return 0;
        on = 0;
        ran = 0;
    }
    return 1;
}

/* ScheduleSearch._outside_g: a schedule's starts and idling, g */
static double outside_g(int starts, int idle_steps)
{
    return (double)starts * PIL_NMPC_FULL_START_FUEL_G + (double)idle_steps * PIL_NMPC_FULL_IDLE_FUEL_G;
}

/* ScheduleSearch.schedules: the admissible schedules, cheapest screening cost first (a stable
 * sort, as Python's); returns how many */
static int screened_schedules(const pil_obs *obs, double offset, schedule *out)
{
    static unsigned char seen[MAX_SCHEDULES][N];
    int moving[N], driving[N], off_ok[N];
    double off_power[N], c_on[N], c_off[N], terms[N];
    double soc = obs->soc, lam = lambda_of(soc) + offset, p_lo, p_hi;
    int on_now = obs->engine_on_time_s > 0.0, hold = hold_steps(obs->engine_on_time_s);
    int i, j, k, n_seen = 0, count = 0;
    flags(obs, moving, driving);
    pil_full_power_bounds(soc, &p_lo, &p_hi);
    motor_alone(obs, driving, off_ok, off_power);
    for (k = 0; k < N; ++k) {
        double td = obs->preview_demand_torque_nm[k];
        double we = obs->preview_engine_speed_radps[k], wm = obs->preview_motor_speed_radps[k];
        double te_lo = np_maximum(0.0, td - obs->preview_motor_max_torque_nm[k]);
        double te_hi = np_maximum(
            np_minimum(obs->preview_engine_max_torque_nm[k], td + obs->preview_motor_max_generator_torque_nm[k]),
            te_lo);
        double best = 0.0, off = off_ok[k] ? lam * (model_soc_next(soc, off_power[k]) - soc) : INFINITY;
        /* the engine on at a grid of engine torques: fuel + lambda dSOC, the least (numpy.min: NaN wins) */
        for (i = 0; i < PIL_NMPC_FULL_POINTS; ++i) {
            double te = te_lo + (te_hi - te_lo) * pil_nmpc_full_unit[i];
            double fuel = pil_full_engine_fuel_rate(te, we) * PIL_NMPC_FULL_SAMPLE_TIME_S;
            double power = pil_full_motor_power(td - te, wm) + PIL_NMPC_FULL_ACCESSORY_W;
            double cost = fuel + lam * (model_soc_next(soc, power) - soc);
            if (!(power >= p_lo && power <= p_hi)) cost = INFINITY;
            if (i == 0 || (best == best && (cost != cost || cost < best))) best = cost;
        }
        c_on[k] = driving[k] ? best : 0.0; /* idling while braking: outside_g */
        c_off[k] = driving[k] ? off : 0.0;
    }
    /* nmpc_full.effective_schedules: a run of the other state over [i, j) (j = N: to the end),
     * as the plant makes it (off at standstill), each once, in the order they are first met */
    for (i = 0; i <= N; ++i) {
        for (j = i; j <= N; ++j) {
            unsigned char eff[N];
            int starts, idle = 0, m, at;
            double screen;
            if (j != N && PIL_NMPC_FULL_SWITCHES <= 1) continue;
            for (k = 0; k < N; ++k) {
                int b = k >= i && k < j;
                eff[k] = (unsigned char)((on_now ? !b : b) && moving[k]);
            }
            for (m = 0; m < n_seen; ++m) {
                if (memcmp(seen[m], eff, N) == 0) break;
            }
            if (m < n_seen) continue;
            memcpy(seen[n_seen++], eff, N);
            if (!admissible_starts(eff, on_now, hold, moving, driving, off_ok, &starts)) continue;
            for (k = 0; k < N; ++k) {
                idle += eff[k] && moving[k] && !driving[k];
                terms[k] = eff[k] ? c_on[k] : c_off[k];
            }
            screen = np_sum(terms, N) + outside_g(starts, idle);
            if (!isfinite(screen)) continue;
            for (at = count; at > 0 && out[at - 1].screen_g > screen; --at) out[at] = out[at - 1];
            memcpy(out[at].engine_on, eff, N);
            out[at].starts = starts;
            out[at].idle_steps = idle;
            out[at].screen_g = screen;
            ++count;
        }
    }
    return count;
}

/* StageData.for_schedule (StageData.from_preview, then the schedule's engine state: a traction
 * step with the engine off on the motor alone, u pinned; with the engine on u up to
 * min(Te_max, Td + Tgen) / Td) and the lambda offset */
static void stage_for_schedule(const pil_obs *obs, const unsigned char *engine_on, double offset, stage_data *s)
{
    int k;
    s->finite = 1;
    for (k = 0; k < N; ++k) {
        double td = obs->preview_demand_torque_nm[k];
        double t_gen = obs->preview_motor_max_generator_torque_nm[k];
        int moving = obs->preview_moving[k] != 0.0;
        int driving = moving && td > 0;
        int braking = moving != driving;
        int on = driving && engine_on[k], off = driving && !engine_on[k];
        double *p = s->p + k * P;
        double inverse_td, top, upper, lower;
        p[0] = td * (double)on;
        p[1] = obs->preview_engine_speed_radps[k];
        p[2] = obs->preview_motor_speed_radps[k];
        p[3] = off ? td : np_maximum(td, -t_gen) * (double)braking;
        p[4] = on;
        p[5] = moving;
        p[6] = braking;
        inverse_td = 1.0 / (on ? td : 1.0);
        top = np_minimum(obs->preview_engine_max_torque_nm[k], td + t_gen);
        upper = on ? top * inverse_td : 1.0;
        lower = on ? np_maximum(0.0, 1.0 - obs->preview_motor_max_torque_nm[k] * inverse_td) : 0.0;
        lower = np_minimum(lower, np_maximum(upper - PIL_NMPC_MIN_SPLIT_INTERVAL, 0.0));
        s->u_lower[k] = lower;
        s->u_upper[k] = upper;
        s->driving[k] = on;
        if (!(isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]) && isfinite(p[3]) && isfinite(lower)
              && isfinite(upper))) {
            s->finite = 0;
        }
    }
    s->p[P * N] = offset;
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

/* NmpcPolicy._age_plan: a step passes without a solve; the plan, its warm start and its engine
 * state move on by one */
static void age_plan(void)
{
    if (has_plan) ++plan_age;
    if (has_guess) shift_guess(guess, guess_lam_x, guess_lam_g);
    if (has_schedule) memmove(plan_engine_on, plan_engine_on + 1, N - 1);
}

#if PIL_NMPC_SEED_POINTS > 0
/* NmpcSolver._seed_stage: stage k's split in w becomes the cheapest of the candidate splits from
 * SOC w[S k] (none beyond the power limit, above the SOC's upper bound nor, with hard bounds,
 * below the SOC floor; the first of equal ones, as numpy.argmin), SOC(k+1) where it leads */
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
            int bad = power[i] > PIL_NMPC_POWER_LIMIT_W || soc_next[i] > PIL_NMPC_SOC_UPPER;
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

/* the warm start of a schedule (NmpcPolicy._guess_for) */
enum { GUESS_COLD, GUESS_KEPT, GUESS_PRIMAL };

/* NmpcPolicy._guess_for: the kept guess if the schedule's engine state is the kept plan's one step
 * on; else its primal only, the stages where the state differs seeded afresh; cold without one */
static int guess_for(const unsigned char *engine_on, int *reseed, int *n_reseed)
{
    int k;
    *n_reseed = 0;
    if (!has_guess || !has_schedule) return GUESS_COLD;
    for (k = 0; k < N; ++k) {
        unsigned char guessed = plan_engine_on[k < N - 1 ? k + 1 : N - 1];
        if ((engine_on[k] != 0) != (guessed != 0)) reseed[(*n_reseed)++] = k;
    }
    return *n_reseed == 0 ? GUESS_KEPT : GUESS_PRIMAL;
}

/* NmpcSolver.solve from the warm start `kind` with the acceptance checks of NmpcSolver._check;
 * 1 if accepted */
static int solve(double soc0, const stage_data *s, int kind, const int *reseed, int n_reseed, nlp_answer *a,
                 int *reason)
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
    if (kind != GUESS_COLD) {
        memcpy(x0, guess, sizeof x0);
    } else { /* cold start: SOC held, u in the middle of its bounds */
        for (i = 0; i < NX; ++i) x0[i] = 0.0;
        for (i = 0; i < NX; i += S) x0[i] = soc0;
        for (k = 0; k < N; ++k) x0[1 + S * k] = 0.5 * (s->u_lower[k] + s->u_upper[k]);
    }
    for (i = 0; i < NX; ++i) x0[i] = np_clip(x0[i], lbx[i], ubx[i]);
#if PIL_NMPC_SEED_POINTS > 0
    /* the seed: the stages whose engine state changed, then the stage entering the horizon; every
     * stage on a cold start */
    x0[0] = soc0;
    if (kind == GUESS_COLD) {
        for (k = 0; k < N; ++k) seed_stage(x0, k, s);
    } else {
        for (i = 0; i < n_reseed; ++i) seed_stage(x0, reseed[i], s);
        seed_stage(x0, N - 1, s);
    }
    for (i = 0; i < NX; ++i) x0[i] = np_clip(x0[i], lbx[i], ubx[i]);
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
    work_arg[6] = PIL_NMPC_WARM_MULTIPLIERS && kind == GUESS_KEPT ? guess_lam_x : 0;
    work_arg[7] = PIL_NMPC_WARM_MULTIPLIERS && kind == GUESS_KEPT ? guess_lam_g : 0;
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
        a->u[k] = s->driving[k] ? np_clip(a->primal[1 + S * k], s->u_lower[k], s->u_upper[k]) : 0.0;
    }
    if (!PIL_NMPC_WARM_MULTIPLIERS) {
        memset(a->lam_x, 0, sizeof a->lam_x);
        memset(a->lam_g, 0, sizeof a->lam_g);
    }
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

static void request(pil_decision *decision, double u, int engine_on, int source)
{
    decision->u = u;
    decision->engine = engine_on ? PIL_ENGINE_ON : PIL_ENGINE_OFF;
    decision->source = source;
}

/* NmpcPolicy._fall_back_full: the kept plan shifted with its engine state (off after its end) if
 * the plant would accept that state and the model says the plan stays feasible, else the full rule */
static void fall_back(const pil_obs *obs, int reason, pil_decision *decision)
{
    static stage_data stage;
    decision->fallback = 1.0;
    decision->reason = reason;
    if (has_plan && has_schedule && isfinite(obs->soc)) {
        unsigned char eff[N];
        int moving[N], driving[N], off_ok[N], k, starts;
        double off_power[N], u0;
        int on_now = obs->engine_on_time_s > 0.0, hold = hold_steps(obs->engine_on_time_s);
        flags(obs, moving, driving);
        motor_alone(obs, driving, off_ok, off_power);
        for (k = 0; k < N; ++k) eff[k] = (unsigned char)(k < N - 1 && plan_engine_on[k + 1] && moving[k]);
        if (admissible_starts(eff, on_now, hold, moving, driving, off_ok, &starts)) {
            stage_for_schedule(obs, eff, 0.0, &stage);
            if (stage.finite && shifted_plan(obs->soc, &stage, &u0)) {
                age_plan();
                request(decision, u0, eff[0], PIL_SOURCE_SHIFTED_PLAN);
                return;
            }
        }
    }
    has_plan = 0;
    has_guess = 0;
    has_schedule = 0;
    pil_rule_full_decide(obs, decision);
    if (!isfinite(decision->u)) decision->u = 1.0;
    decision->fallback = 1.0;
    decision->reason = reason;
    decision->source = PIL_SOURCE_RULE;
}

static void step(const pil_obs *obs, pil_decision *decision)
{
    static schedule schedules[MAX_SCHEDULES];
    static stage_data stage;
    static nlp_answer answers[2];
    nlp_answer *trial = &answers[0], *best = &answers[1];
    int reseed[N];
    double soc = obs->soc, offset, best_total = 0.0;
    int k, count, candidates, chosen = -1, reason = PIL_REASON_NON_FINITE_INPUT, iterations = 0;
    int finite = isfinite(soc);
    if (!(obs->moving != 0.0)) { /* the engine stops with the car: nothing to decide */
        age_plan();
        request(decision, 0.0, 0, PIL_SOURCE_STANDSTILL);
        return;
    }
    for (k = 0; k < N; ++k) finite = finite && isfinite(obs->preview_demand_torque_nm[k]);
    if (!finite) {
        fall_back(obs, PIL_REASON_NON_FINITE_INPUT, decision);
        return;
    }
    offset = lambda_offset_g();
    count = screened_schedules(obs, offset, schedules);
    if (count == 0) {
        fall_back(obs, PIL_REASON_NO_ADMISSIBLE_SCHEDULE, decision);
        return;
    }
    candidates = PIL_NMPC_FULL_CANDIDATES > 0 && PIL_NMPC_FULL_CANDIDATES < count ? PIL_NMPC_FULL_CANDIDATES : count;
    for (k = 0; k < candidates; ++k) {
        int kind, n_reseed, why;
        double total;
        stage_for_schedule(obs, schedules[k].engine_on, offset, &stage);
        if (!stage.finite) continue;
        kind = guess_for(schedules[k].engine_on, reseed, &n_reseed);
        if (!solve(soc, &stage, kind, reseed, n_reseed, trial, &why)) {
            iterations += pil_sqp_iterations;
            reason = why;
            continue;
        }
        iterations += pil_sqp_iterations;
        total = trial->objective_g + outside_g(schedules[k].starts, schedules[k].idle_steps);
        if (chosen < 0 || total < best_total) {
            nlp_answer *swap = best;
            best = trial;
            trial = swap;
            chosen = k;
            best_total = total;
        }
    }
    decision->iterations = iterations;
    if (chosen < 0) {
        fall_back(obs, reason, decision);
        return;
    }
    memcpy(plan_u, best->u, sizeof plan_u);
    memcpy(plan_engine_on, schedules[chosen].engine_on, sizeof plan_engine_on);
    has_plan = 1;
    has_schedule = 1;
    plan_age = 0;
    shift_guess(best->primal, best->lam_x, best->lam_g);
    has_guess = 1;
    request(decision, best->u[0], schedules[chosen].engine_on[0], PIL_SOURCE_NMPC);
}

void pil_controller_reset(void)
{
    if (solver_memory < 0) solver_memory = PIL_NMPC_SOLVE_CHECKOUT();
    if (solver_memory < 0) solver_memory = 0;
    has_plan = 0;
    plan_age = 0;
    has_guess = 0;
    has_schedule = 0;
    soc_integral_s = 0.0;
}

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    step(obs, decision);
    integrate_soc(obs->soc);
}

/* state: has_plan, plan_age, has_guess, has_schedule, soc_integral_s, plan_u[N],
 * plan_engine_on[N], guess[NX], guess_lam_x[NX], guess_lam_g[NG] */
void pil_controller_get_state(double *state)
{
    int k;
    state[0] = has_plan;
    state[1] = plan_age;
    state[2] = has_guess;
    state[3] = has_schedule;
    state[4] = soc_integral_s;
    memcpy(state + 5, plan_u, sizeof plan_u);
    for (k = 0; k < N; ++k) state[5 + N + k] = plan_engine_on[k];
    memcpy(state + 5 + 2 * N, guess, sizeof guess);
    memcpy(state + 5 + 2 * N + NX, guess_lam_x, sizeof guess_lam_x);
    memcpy(state + 5 + 2 * N + 2 * NX, guess_lam_g, sizeof guess_lam_g);
}

void pil_controller_set_state(const double *state)
{
    int k;
    has_plan = state[0] != 0.0;
    plan_age = (int)state[1];
    has_guess = state[2] != 0.0;
    has_schedule = state[3] != 0.0;
    soc_integral_s = state[4];
    memcpy(plan_u, state + 5, sizeof plan_u);
    for (k = 0; k < N; ++k) plan_engine_on[k] = (unsigned char)(state[5 + N + k] != 0.0);
    memcpy(guess, state + 5 + 2 * N, sizeof guess);
    memcpy(guess_lam_x, state + 5 + 2 * N + NX, sizeof guess_lam_x);
    memcpy(guess_lam_g, state + 5 + 2 * N + 2 * NX, sizeof guess_lam_g);
}
