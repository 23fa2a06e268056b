/* pil_strategy_rule_full.c: the rule of full-hybrid operation as the PIL controller (stateless). */
#include "pil_controller.h"
#include "pil_rule_full.h"

void pil_controller_reset(void) {}

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    int idle = !(obs->moving != 0.0) || obs->demand_torque_nm <= 0;
    pil_rule_full_decide(obs, decision);
    decision->source = idle ? PIL_SOURCE_IDLE : PIL_SOURCE_RULE;
}

void pil_controller_get_state(double *state) { (void)state; }

void pil_controller_set_state(const double *state) { (void)state; }
