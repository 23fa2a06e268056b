/* pil_rule_full.c: the parallel-assist rule of full-hybrid operation, a port of
 * hevmpc.policies.rule.RulePolicy._decide_full; its calibration is pil_rule_full_data.h, the
 * plant's rules pil_full.c. */
#include <math.h>

#include "pil_full.h"
#include "pil_rule_full.h"
#include "pil_rule_full_data.h"

static void request(pil_decision *decision, double u, int engine, int fallback)
{
    decision->u = u;
    decision->engine = engine;
    decision->fallback = fallback;
}

void pil_rule_full_decide(const pil_obs *obs, pil_decision *decision)
{
    double td = obs->demand_torque_nm, soc = obs->soc;
    double half_band, share, target, lo, hi, best;
    double te[PIL_RULE_FULL_POINTS];
    int ok[PIL_RULE_FULL_POINTS];
    int i, admissible, nearest;
    if (!(obs->moving != 0.0) || td <= 0) {
        /* FullCandidates.braking: off, or kept on (idling) while the minimum on-time forbids a stop */
        int off = !(obs->moving != 0.0) || pil_full_may_stop(obs->engine_on_time_s);
        request(decision, 0.0, off ? PIL_ENGINE_OFF : PIL_ENGINE_ON, 0);
        return;
    }
    if (soc > PIL_RULE_FULL_SOC_LOW && obs->speed_mps < PIL_RULE_FULL_ENGINE_ON_MPS) {
        int electric = obs->speed_mps < PIL_RULE_FULL_LAUNCH_MPS || soc >= PIL_RULE_FULL_SOC_HIGH
                       || td < PIL_RULE_FULL_ENGINE_OFF_TORQUE_FRACTION * obs->engine_max_torque_nm;
        if (electric && pil_full_engine_off_ok(obs)) {
            request(decision, 0.0, PIL_ENGINE_OFF, 0);
            return;
        }
    }
    /* ADVISOR's charge torque, in proportion to the SOC's distance below the band's middle */
    half_band = 0.5 * (PIL_RULE_FULL_SOC_HIGH - PIL_RULE_FULL_SOC_LOW);
    share = pil_py_min(pil_py_max((PIL_RULE_FULL_SOC_LOW + half_band - soc) / half_band, -1.0), 1.0);
    target = td + PIL_RULE_FULL_CHARGE_TORQUE_NM * share;
    if (share > 0.0) {
        target = pil_py_max(td, PIL_RULE_FULL_MIN_TORQUE_FRACTION * obs->engine_max_torque_nm)
                 + PIL_RULE_FULL_CHARGE_TORQUE_NM * share;
    }
    admissible = pil_full_engine_on(obs, pil_rule_full_unit, PIL_RULE_FULL_POINTS, te, ok);
    if (admissible == 0) {
        request(decision, 1.0, PIL_ENGINE_ON, 1);
        return;
    }
    lo = te[0];
    hi = te[PIL_RULE_FULL_POINTS - 1];
    target = pil_py_min(pil_py_max(target, lo), hi);
    if (admissible == PIL_RULE_FULL_POINTS) {
        request(decision, target / td, PIL_ENGINE_ON, 0);
        return;
    }
    nearest = -1;
    best = 0.0;
    for (i = 0; i < PIL_RULE_FULL_POINTS; ++i) {
        double gap;
        if (!ok[i]) continue;
        gap = fabs(te[i] - target);
        if (nearest < 0 || gap < best) {
            nearest = i;
            best = gap;
        }
    }
    request(decision, te[nearest] / td, PIL_ENGINE_ON, 0);
}
