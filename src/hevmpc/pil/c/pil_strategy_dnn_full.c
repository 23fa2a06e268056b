/* pil_strategy_dnn_full.c: DNN-MPC of full-hybrid operation, a port of
 * hevmpc.policies.neural_full.FullNeuralPolicy around the two exported networks (hevmpc_mode.c,
 * the engine-state score; hevmpc_policy.c, the split); its constants are pil_dnn_full_data.h, the
 * plant's rules pil_full.c, its fallback the full rule (pil_rule_full.c).
 * State: the idling of the current braking phase (s), one double.
 * PIL_DNN_FULL_COUNT(mode_override) and PIL_DNN_FULL_COUNT(projection) mark the steps the Python
 * policy counts (mode_overrides, projections): nothing in the PIL, counted by the policy's
 * in-process build (hevmpc.policies.neural_full_compiled), which defines the macro. */
#include <math.h>

#include "hevmpc_mode.h"
#include "hevmpc_policy.h"
#include "pil_controller.h"
#include "pil_dnn_full_data.h"
#include "pil_full.h"
#include "pil_rule_full.h"

#ifndef PIL_DNN_FULL_COUNT
#define PIL_DNN_FULL_COUNT(event) ((void)0)
#endif

static double braking_idle_s;

static void request(pil_decision *decision, double u, int engine, int source)
{
    decision->u = u;
    decision->engine = engine;
    decision->source = source;
}

/* the features of one network, read from the observation, its engine-on time clamped */
static void features(const pil_obs *obs, const int *offset, int n, int time_index, double time_lo,
                     double time_hi, double *x)
{
    const double *raw = (const double *)obs;
    int i;
    for (i = 0; i < n; ++i) x[i] = raw[offset[i]];
    if (time_index >= 0) x[time_index] = pil_py_min(pil_py_max(x[time_index], time_lo), time_hi);
}

static int inside(const double *x, const double *lower, const double *upper, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!(lower[i] <= x[i] && x[i] <= upper[i])) return 0;
    }
    return 1;
}

#if PIL_DNN_DISTANCE_GUARD
/* NeuralPolicy.distance_sq above its threshold: a combination of inputs the data never held */
static int too_far(const double *x)
{
    double d2 = 0.0;
    int i, j;
    for (i = 0; i < PIL_DNN_N_FEATURES; ++i) {
        const double *row = pil_dnn_distance + i * (PIL_DNN_N_FEATURES + 1);
        double v = row[PIL_DNN_N_FEATURES];
        for (j = 0; j < PIL_DNN_N_FEATURES; ++j) v += row[j] * x[j];
        d2 += v * v;
    }
    return d2 > PIL_DNN_DISTANCE_THRESHOLD;
}
#endif

/* FullNeuralPolicy._safe_split: u within the engine-on range, at an engine torque the battery can
 * take (else the nearest admissible one on the grid) */
static double safe_split(double u, const pil_obs *obs)
{
    double td = obs->demand_torque_nm, want, motor, p_lo, p_hi, best = 0.0;
    double te[PIL_DNN_FULL_POINTS];
    int ok[PIL_DNN_FULL_POINTS];
    int admissible = pil_full_engine_on(obs, pil_dnn_full_unit, PIL_DNN_FULL_POINTS, te, ok);
    int i, nearest = -1;
    want = u == u ? u * td : te[PIL_DNN_FULL_POINTS - 1]; /* NaN: the engine's most */
    want = pil_py_min(pil_py_max(want, te[0]), te[PIL_DNN_FULL_POINTS - 1]);
    motor = pil_full_battery_power(td - want, obs->motor_speed_radps);
    pil_full_power_bounds(obs->soc, &p_lo, &p_hi);
    if ((p_lo <= motor && motor <= p_hi) || admissible == 0) return want / td;
    PIL_DNN_FULL_COUNT(projection);
    for (i = 0; i < PIL_DNN_FULL_POINTS; ++i) {
        double gap;
        if (!ok[i]) continue;
        gap = fabs(te[i] - want);
        if (nearest < 0 || gap < best) {
            nearest = i;
            best = gap;
        }
    }
    return te[nearest] / td;
}

/* an input outside a network's guard: the full rule decides this step */
static void take_over(const pil_obs *obs, pil_decision *decision)
{
    pil_rule_full_decide(obs, decision);
    decision->fallback = 1.0;
    decision->source = PIL_SOURCE_RULE;
}

void pil_controller_reset(void) { braking_idle_s = 0.0; }

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    double x[HEVMPC_POLICY_N_IN], xm[HEVMPC_MODE_N_IN];
    double split[HEVMPC_POLICY_N_OUT], mode[HEVMPC_MODE_N_OUT];
    double score, out, u;
    int on, outside;
    if (!(obs->moving != 0.0)) {
        request(decision, 0.0, PIL_ENGINE_OFF, PIL_SOURCE_IDLE);
        return;
    }
    if (obs->demand_torque_nm <= 0.0) {
        /* braking: a running engine idles on until its idle fuel would reach a start's, then stops */
        if (obs->engine_on_time_s > 0.0) {
            braking_idle_s += PIL_DNN_FULL_SAMPLE_TIME_S;
            if (braking_idle_s <= PIL_DNN_FULL_BREAK_EVEN_S + PIL_DNN_FULL_TIME_TOLERANCE_S) {
                request(decision, 0.0, PIL_ENGINE_ON, PIL_SOURCE_IDLE);
                return;
            }
        }
        request(decision, 0.0, PIL_ENGINE_PLANT, PIL_SOURCE_IDLE);
        return;
    }
    braking_idle_s = 0.0;
    features(obs, pil_dnn_feature_offset, PIL_DNN_N_FEATURES, PIL_DNN_TIME_INDEX, PIL_DNN_TIME_LOW,
             PIL_DNN_TIME_HIGH, x);
    features(obs, pil_dnn_mode_feature_offset, PIL_DNN_MODE_N_FEATURES, PIL_DNN_MODE_TIME_INDEX,
             PIL_DNN_MODE_TIME_LOW, PIL_DNN_MODE_TIME_HIGH, xm);
#if PIL_DNN_MODE_SOC_INDEX >= 0
    /* the mode network's SOC gain: it reads a deviation from the reference 1 + gain times larger */
    xm[PIL_DNN_MODE_SOC_INDEX] = PIL_DNN_MODE_SOC_REFERENCE +
                                 PIL_DNN_MODE_SOC_SCALE * (xm[PIL_DNN_MODE_SOC_INDEX] - PIL_DNN_MODE_SOC_REFERENCE);
#endif
    /* each network's guard where its output is used: the mode's on every traction step, the
     * split's (trained on engine-on samples only) only when the engine is on */
    if (!inside(xm, pil_dnn_mode_lower, pil_dnn_mode_upper, PIL_DNN_MODE_N_FEATURES)) {
        take_over(obs, decision);
        return;
    }
    hevmpc_mode_eval(xm, mode);
    score = mode[0];
    on = obs->engine_on_time_s > 0.0 ? score >= PIL_DNN_FULL_STOP_BELOW : score >= PIL_DNN_FULL_START_AT;
    if (!on && !pil_full_engine_off_ok(obs)) { /* the motor alone cannot, or the minimum on-time */
        on = 1;
        PIL_DNN_FULL_COUNT(mode_override);
    }
    if (!on) {
        request(decision, 0.0, PIL_ENGINE_OFF, PIL_SOURCE_NETWORK);
        return;
    }
    outside = !inside(x, pil_dnn_lower, pil_dnn_upper, PIL_DNN_N_FEATURES);
#if PIL_DNN_DISTANCE_GUARD
    if (!outside) outside = too_far(x);
#endif
    if (outside) {
        take_over(obs, decision);
        return;
    }
    hevmpc_policy_eval(x, split);
    out = split[0];
    u = PIL_DNN_FULL_TORQUE_TARGET ? out / obs->demand_torque_nm : out;
    request(decision, safe_split(u, obs), PIL_ENGINE_ON, PIL_SOURCE_NETWORK);
}

void pil_controller_get_state(double *state) { state[0] = braking_idle_s; }

void pil_controller_set_state(const double *state) { braking_idle_s = state[0]; }
