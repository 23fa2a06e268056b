/* pil_strategy_nmpc.c: NMPC, a port of hevmpc.policies.nmpc.NmpcPolicy.step around CasADi's
 * generated SQP solver (pil_nmpc_casadi.c); its dimensions and bounds are pil_nmpc_data.h. The
 * stage data from the preview and the step's decision (the solve, else the shifted plan, else the
 * rule) are here; the solve itself (warm start, seed, solver call, acceptance checks), the warm
 * start's shift and the shifted plan's check are pil_nmpc_common.c's, which the full-operation
 * port (pil_strategy_nmpc_full.c) calls too. */
#include <math.h>
#include <string.h>

#include "pil_controller.h"
#include "pil_nmpc_common.h"
#include "pil_nmpc_data.h"
#include "pil_rule.h"

#define N PIL_NMPC_HORIZON
#define P PIL_NMPC_P

#if PIL_NMPC_HORIZON != PIL_HORIZON
#error "the NMPC's horizon differs from the preview's"
#endif
#if PIL_NMPC_NLP_PARAMETERS != P * N
#error "the paper NLP's parameters are the stage columns"
#endif

/* StageData.from_preview */
static void stage_from_preview(const pil_obs *obs, pil_nmpc_stage *s)
{
    int k;
    s->finite = 1;
    for (k = 0; k < N; ++k) {
        double td = obs->preview_demand_torque_nm[k];
        int moving = obs->preview_moving[k] != 0.0;
        int driving = moving && td > 0;
        int braking = moving != driving;
        double *p = s->p + k * P;
        double inverse_td, upper, lower;
        p[0] = td * (double)driving;
        p[1] = obs->preview_engine_speed_radps[k];
        p[2] = obs->preview_motor_speed_radps[k];
        p[3] = pil_np_maximum(td, -obs->preview_motor_max_generator_torque_nm[k]) * (double)braking;
        p[4] = driving;
        p[5] = moving;
        p[6] = braking;
        inverse_td = 1.0 / (driving ? td : 1.0);
        upper = driving ? pil_np_minimum(1.0, obs->preview_engine_max_torque_nm[k] * inverse_td) : 1.0;
        lower = driving ? pil_np_maximum(0.0, 1.0 - obs->preview_motor_max_torque_nm[k] * inverse_td) : 0.0;
        pil_nmpc_stage_bounds(s, k, lower, upper, driving);
    }
}

void pil_controller_reset(void) { pil_nmpc_reset(); }

void pil_controller_step(const pil_obs *obs, pil_decision *decision)
{
    static pil_nmpc_stage stage;
    static pil_nmpc_answer answer;
    double u0;
    int reason = PIL_REASON_OK, kind = pil_nmpc.has_guess ? PIL_NMPC_GUESS_KEPT : PIL_NMPC_GUESS_COLD;
    stage_from_preview(obs, &stage);
    if (!(isfinite(obs->soc) && stage.finite)) {
        reason = PIL_REASON_NON_FINITE_INPUT;
    } else if (pil_nmpc_solve(obs->soc, &stage, kind, 0, 0, &answer, &reason)) {
        pil_nmpc_keep(&answer);
        decision->u = answer.u[0];
        decision->source = PIL_SOURCE_NMPC;
        decision->iterations = pil_sqp_iterations;
        return;
    }
    /* NmpcPolicy._fall_back */
    decision->fallback = 1.0;
    decision->reason = reason;
    decision->iterations = pil_sqp_iterations;
    if (pil_nmpc_shifted_plan(obs->soc, &stage, &u0)) {
        pil_nmpc_age_plan();
        decision->u = u0;
        decision->source = PIL_SOURCE_SHIFTED_PLAN;
        return;
    }
    pil_nmpc_forget();
    u0 = pil_rule_decide(obs);
    if (!isfinite(u0)) u0 = 1.0;
    decision->u = pil_py_min(pil_py_max(u0, 0.0), 1.0);
    decision->source = PIL_SOURCE_RULE;
}

/* state: has_plan, plan_age, has_guess, plan_u[N], guess[NX], guess_lam_x[NX], guess_lam_g[NG] */
void pil_controller_get_state(double *state)
{
    state[0] = pil_nmpc.has_plan;
    state[1] = pil_nmpc.plan_age;
    state[2] = pil_nmpc.has_guess;
    memcpy(state + 3, pil_nmpc.plan_u, sizeof pil_nmpc.plan_u);
    pil_nmpc_get_guess(state + 3 + N);
}

void pil_controller_set_state(const double *state)
{
    pil_nmpc.has_plan = state[0] != 0.0;
    pil_nmpc.plan_age = (int)state[1];
    pil_nmpc.has_guess = state[2] != 0.0;
    memcpy(pil_nmpc.plan_u, state + 3, sizeof pil_nmpc.plan_u);
    pil_nmpc_set_guess(state + 3 + N);
}
