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
 * The solver's call with its seed and acceptance checks, the guess's shift and the shifted plan's
 * check are the paper port's (pil_strategy_nmpc.c), shared in pil_nmpc_common.c: this port adds
 * the schedule's warm start (guess_for: the stages to seed afresh), the schedule kept with the
 * plan and the lambda offset; the seed's upper SOC bound of full operation is the common code's
 * (PIL_NMPC_FULL_OPERATION). */
#include <math.h>
#include <string.h>

#include "pil_controller.h"
#include "pil_full.h"
#include "pil_nmpc_common.h"
#include "pil_nmpc_data.h"
#include "pil_nmpc_full_data.h"
#include "pil_rule_full.h"

#define N PIL_NMPC_HORIZON
#define P PIL_NMPC_P
#define NP PIL_NMPC_NLP_PARAMETERS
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

typedef struct {
    unsigned char engine_on[N];
    int starts;
    int idle_steps;
    double screen_g;
} schedule;

/* the state carried from step to step besides the plan and guess of pil_nmpc (NmpcPolicy._schedule,
 * _soc_integral_s) */
static int has_schedule;
static unsigned char plan_engine_on[N];
static double soc_integral_s;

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
    double root = sqrt(pil_np_maximum(voc * voc - 4.0 * r * power_w, 0.0));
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
        double te_lo = pil_np_maximum(0.0, td - obs->preview_motor_max_torque_nm[k]);
        double te_hi = pil_np_maximum(
            pil_np_minimum(obs->preview_engine_max_torque_nm[k], td + obs->preview_motor_max_generator_torque_nm[k]),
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
static void stage_for_schedule(const pil_obs *obs, const unsigned char *engine_on, double offset, pil_nmpc_stage *s)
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
        p[3] = off ? td : pil_np_maximum(td, -t_gen) * (double)braking;
        p[4] = on;
        p[5] = moving;
        p[6] = braking;
        inverse_td = 1.0 / (on ? td : 1.0);
        top = pil_np_minimum(obs->preview_engine_max_torque_nm[k], td + t_gen);
        upper = on ? top * inverse_td : 1.0;
        lower = on ? pil_np_maximum(0.0, 1.0 - obs->preview_motor_max_torque_nm[k] * inverse_td) : 0.0;
        pil_nmpc_stage_bounds(s, k, lower, upper, on);
    }
    s->p[P * N] = offset;
}

/* NmpcPolicy._age_plan: a step passes without a solve; the plan, its warm start and its engine
 * state move on by one */
static void age_plan(void)
{
    pil_nmpc_age_plan();
    if (has_schedule) memmove(plan_engine_on, plan_engine_on + 1, N - 1);
}

/* NmpcPolicy._guess_for: the kept guess if the schedule's engine state is the kept plan's one step
 * on; else its primal only, the stages where the state differs seeded afresh; cold without one */
static int guess_for(const unsigned char *engine_on, int *reseed, int *n_reseed)
{
    int k;
    *n_reseed = 0;
    if (!pil_nmpc.has_guess || !has_schedule) return PIL_NMPC_GUESS_COLD;
    for (k = 0; k < N; ++k) {
        unsigned char guessed = plan_engine_on[k < N - 1 ? k + 1 : N - 1];
        if ((engine_on[k] != 0) != (guessed != 0)) reseed[(*n_reseed)++] = k;
    }
    return *n_reseed == 0 ? PIL_NMPC_GUESS_KEPT : PIL_NMPC_GUESS_PRIMAL;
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
    static pil_nmpc_stage stage;
    decision->fallback = 1.0;
    decision->reason = reason;
    if (pil_nmpc.has_plan && has_schedule && isfinite(obs->soc)) {
        unsigned char eff[N];
        int moving[N], driving[N], off_ok[N], k, starts;
        double off_power[N], u0;
        int on_now = obs->engine_on_time_s > 0.0, hold = hold_steps(obs->engine_on_time_s);
        flags(obs, moving, driving);
        motor_alone(obs, driving, off_ok, off_power);
        for (k = 0; k < N; ++k) eff[k] = (unsigned char)(k < N - 1 && plan_engine_on[k + 1] && moving[k]);
        if (admissible_starts(eff, on_now, hold, moving, driving, off_ok, &starts)) {
            stage_for_schedule(obs, eff, 0.0, &stage);
            if (stage.finite && pil_nmpc_shifted_plan(obs->soc, &stage, &u0)) {
                age_plan();
                request(decision, u0, eff[0], PIL_SOURCE_SHIFTED_PLAN);
                return;
            }
        }
    }
    pil_nmpc_forget();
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
    static pil_nmpc_stage stage;
    static pil_nmpc_answer answers[2];
    pil_nmpc_answer *trial = &answers[0], *best = &answers[1];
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
        if (!pil_nmpc_solve(soc, &stage, kind, reseed, n_reseed, trial, &why)) {
            iterations += pil_sqp_iterations;
            reason = why;
            continue;
        }
        iterations += pil_sqp_iterations;
        total = trial->objective_g + outside_g(schedules[k].starts, schedules[k].idle_steps);
        if (chosen < 0 || total < best_total) {
            pil_nmpc_answer *swap = best;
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
    pil_nmpc_keep(best);
    memcpy(plan_engine_on, schedules[chosen].engine_on, sizeof plan_engine_on);
    has_schedule = 1;
    request(decision, best->u[0], schedules[chosen].engine_on[0], PIL_SOURCE_NMPC);
}

void pil_controller_reset(void)
{
    pil_nmpc_reset();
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
    state[0] = pil_nmpc.has_plan;
    state[1] = pil_nmpc.plan_age;
    state[2] = pil_nmpc.has_guess;
    state[3] = has_schedule;
    state[4] = soc_integral_s;
    memcpy(state + 5, pil_nmpc.plan_u, sizeof pil_nmpc.plan_u);
    for (k = 0; k < N; ++k) state[5 + N + k] = plan_engine_on[k];
    pil_nmpc_get_guess(state + 5 + 2 * N);
}

void pil_controller_set_state(const double *state)
{
    int k;
    pil_nmpc.has_plan = state[0] != 0.0;
    pil_nmpc.plan_age = (int)state[1];
    pil_nmpc.has_guess = state[2] != 0.0;
    has_schedule = state[3] != 0.0;
    soc_integral_s = state[4];
    memcpy(pil_nmpc.plan_u, state + 5, sizeof pil_nmpc.plan_u);
    for (k = 0; k < N; ++k) plan_engine_on[k] = (unsigned char)(state[5 + N + k] != 0.0);
    pil_nmpc_set_guess(state + 5 + 2 * N);
}
