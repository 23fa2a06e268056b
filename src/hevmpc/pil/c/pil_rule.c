/* pil_rule.c: the rule-based split, a port of hevmpc.policies.rule.RulePolicy; its calibration is
 * the generated pil_rule_data.h. */
#include "pil_controller.h"
#include "pil_rule.h"
#include "pil_rule_data.h"

static double split(const pil_obs *obs)
{
    double td = obs->demand_torque_nm;
    double soc = obs->soc;
    double ev_torque = PIL_RULE_EV_TORQUE_MAX_NM * (soc - PIL_RULE_EV_SOC_MIN)
                       / (PIL_RULE_SOC_REFERENCE - PIL_RULE_EV_SOC_MIN);
    double target;
    if (obs->speed_mps < PIL_RULE_EV_SPEED_MAX_MPS && td < ev_torque) return 0.0;
    if (soc <= PIL_RULE_ASSIST_SOC_MIN) return 1.0;
    target = pil_interp1(obs->engine_speed_radps, pil_rule_speed_grid_radps, pil_rule_best_torque_nm,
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
