/* pil_strategy_rule.c: the rule as the PIL controller (stateless). */
#include "pil_controller.h"
#include "pil_rule.h"

void pil_controller_reset(void) {}

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    int idle = !(obs->moving != 0.0) || obs->demand_torque_nm <= 0;
    decision->u = pil_rule_decide(obs);
    decision->fallback = 0.0;
    decision->source = idle ? PIL_SOURCE_IDLE : PIL_SOURCE_RULE;
}

void pil_controller_get_state(double *state) { (void)state; }

void pil_controller_set_state(const double *state) { (void)state; }
