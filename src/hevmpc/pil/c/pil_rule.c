/* pil_rule.c: the rule-based split, a port of hevmpc.policies.rule.RulePolicy; its calibration is
 * the generated pil_rule_data.h. */
#include "pil_controller.h"
#include "pil_rule.h"
#include "pil_rule_data.h"

/* hevmpc.vehicle.plant.interp1: linear, held at the ends, the interval by bisect_right. */
static double interp1(double x, const double *xs, const double *ys, int n)
{
    int lo = 0, hi = n, i;
    double x0;
    if (x <= xs[0]) return ys[0];
    if (x >= xs[n - 1]) return ys[n - 1];
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (x < xs[mid]) hi = mid;
        else lo = mid + 1;
    }
    i = lo - 1;
    if (i > n - 2) i = n - 2; /* NaN only */
    x0 = xs[i];
    return ys[i] + (x - x0) / (xs[i + 1] - x0) * (ys[i + 1] - ys[i]);
}

static double split(const pil_obs *obs)
{
    double td = obs->demand_torque_nm;
    double soc = obs->soc;
    double ev_torque = PIL_RULE_EV_TORQUE_MAX_NM * (soc - PIL_RULE_EV_SOC_MIN)
                       / (PIL_RULE_SOC_REFERENCE - PIL_RULE_EV_SOC_MIN);
    double target;
    if (obs->speed_mps < PIL_RULE_EV_SPEED_MAX_MPS && td < ev_torque) return 0.0;
    if (soc <= PIL_RULE_ASSIST_SOC_MIN) return 1.0;
    target = interp1(obs->engine_speed_radps, pil_rule_speed_grid_radps, pil_rule_best_torque_nm,
                     PIL_RULE_GRID_POINTS);
    target *= 1.0 + PIL_RULE_SOC_GAIN * (PIL_RULE_SOC_REFERENCE - soc);
    return td <= target ? 1.0 : target / td;
}

/* Within the motor's torque (u >= 1 - Tm_max / Td) and the engine's (u <= Te_max / Td). */
static double within_limits(double u, const pil_obs *obs)
{
    double td = obs->demand_torque_nm;
    u = pil_py_max(u, 1.0 - obs->motor_max_torque_nm / td);
    return pil_py_min(pil_py_min(pil_py_max(u, 0.0), 1.0), obs->engine_max_torque_nm / td);
}

double pil_rule_decide(const pil_obs *obs)
{
    double td = obs->demand_torque_nm;
    if (!(obs->moving != 0.0) || td <= 0) return 1.0;
    return within_limits(split(obs), obs);
}
