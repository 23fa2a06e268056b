/* pil_strategy_dnn.c: DNN-MPC, a port of hevmpc.policies.neural.NeuralPolicy around the exported
 * network (hevmpc_policy.c); its constants are the generated pil_dnn_data.h. */
#include <math.h>

#include "hevmpc_policy.h"
#include "pil_controller.h"
#include "pil_dnn_data.h"
#include "pil_rule.h"

/* hevmpc.vehicle.equations.poly1: Horner, highest power first */
static double poly1(const double *c, int n, double x)
{
    double r = c[0];
    int i;
    for (i = 1; i < n; ++i) r = r * x + c[i];
    return r;
}

/* ControlModel.soc_next: paper Eq. 3 on the fitted Vc and R */
static double soc_next(double soc, double power_w)
{
    double voc = poly1(pil_dnn_voc, PIL_DNN_VOC_TERMS, soc);
    double r = power_w > 0 ? poly1(pil_dnn_r_discharge, PIL_DNN_R_DISCHARGE_TERMS, soc)
                           : poly1(pil_dnn_r_charge, PIL_DNN_R_CHARGE_TERMS, soc);
    double root = sqrt(pil_py_max(voc * voc - 4.0 * r * power_w, 0.0));
    double current = (voc - root) / (2.0 * r);
    return soc - current * PIL_DNN_SAMPLE_TIME_S / PIL_DNN_CAPACITY_AS;
}

/* +1: discharges too hard (raise u); -1: charges too hard (lower u); 0: admissible */
static int battery_violation(double u, double soc, double td, double wm)
{
    const double *b = pil_dnn_b;
    double tm = (1.0 - u) * td;
    double pb = b[0] + b[1] * tm + b[2] * wm + b[3] * tm * tm + b[4] * tm * wm + b[5] * wm * wm;
    double next;
    if (pb > PIL_DNN_POWER_LIMIT_W) return 1;
    if (pb < -PIL_DNN_POWER_LIMIT_W) return -1;
    if (PIL_DNN_SOC_SAFE_LOWER < soc && soc < PIL_DNN_SOC_SAFE_UPPER) return 0;
    next = soc_next(soc, pb);
    if (next < PIL_DNN_SOC_LOWER) return 1;
    if (next > PIL_DNN_SOC_UPPER) return -1;
    return 0;
}

/* NeuralPolicy.safe_split: the admissible split nearest to u */
static double safe_split(double u, const pil_obs *obs)
{
    double td = obs->demand_torque_nm, u_hi, u_lo, bound, bad, good;
    double soc = obs->soc, wm = obs->motor_speed_radps;
    int direction, i;
    if (td <= 0.0 || !(obs->moving != 0.0)) return 1.0;
    if (u != u) u = 1.0;
    u_hi = pil_py_min(1.0, obs->engine_max_torque_nm / td);
    u_lo = pil_py_max(0.0, 1.0 - obs->motor_max_torque_nm / td);
    if (u_lo > u_hi) u_lo = u_hi;
    u = pil_py_min(pil_py_max(u, u_lo), u_hi);
    direction = battery_violation(u, soc, td, wm);
    if (direction == 0) return u;
    bound = direction > 0 ? u_hi : u_lo;
    if (battery_violation(bound, soc, td, wm) != 0) return bound;
    bad = u;
    good = bound;
    for (i = 0; i < PIL_DNN_BISECTION_STEPS; ++i) {
        double mid = 0.5 * (bad + good);
        if (battery_violation(mid, soc, td, wm) == 0) good = mid;
        else bad = mid;
        if (fabs(good - bad) < PIL_DNN_BISECTION_GAP) break;
    }
    return good;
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

void pil_controller_reset(void) {}

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    const double *raw = (const double *)obs;
    double x[HEVMPC_POLICY_N_IN];
    double sequence[HEVMPC_POLICY_N_OUT];
    int i, outside = 0;
    if (!(obs->moving != 0.0) || obs->demand_torque_nm <= 0.0) {
        decision->u = 1.0;
        decision->source = PIL_SOURCE_IDLE;
        return;
    }
    for (i = 0; i < PIL_DNN_N_FEATURES; ++i) {
        double v = raw[pil_dnn_feature_offset[i]];
        x[i] = v;
        if (!(pil_dnn_lower[i] <= v && v <= pil_dnn_upper[i])) outside = 1;
    }
#if PIL_DNN_DISTANCE_GUARD
    if (!outside) outside = too_far(x);
#endif
    if (outside) {
        decision->u = safe_split(pil_rule_decide(obs), obs);
        decision->fallback = 1.0;
        decision->source = PIL_SOURCE_RULE;
        return;
    }
    hevmpc_policy_eval(x, sequence);
    decision->u = safe_split(sequence[0], obs);
    decision->source = PIL_SOURCE_NETWORK;
}

void pil_controller_get_state(double *state) { (void)state; }

void pil_controller_set_state(const double *state) { (void)state; }
