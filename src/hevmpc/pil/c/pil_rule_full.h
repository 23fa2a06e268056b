/* pil_rule_full.h: the rule of full-hybrid operation (hevmpc.policies.rule.RulePolicy, [rule.full]). */
#ifndef PIL_RULE_FULL_H
#define PIL_RULE_FULL_H

#include "pil_controller.h"

/* The full rule's request for this observation: decision->u, ->engine and ->fallback (the
 * engine-on range inadmissible for the battery); ->source is the caller's. */
void pil_rule_full_decide(const pil_obs *obs, pil_decision *decision);

#endif /* PIL_RULE_FULL_H */
