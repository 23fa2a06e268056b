/* pil_rule.h: the rule-based split (hevmpc.policies.rule.RulePolicy.decide). */
#ifndef PIL_RULE_H
#define PIL_RULE_H

#include "pil_protocol.h"

/* The rule's u for this observation: 1 while braking or at standstill. */
double pil_rule_decide(const pil_obs *obs);

#endif /* PIL_RULE_H */
