/* pil_nmpc_common.h: what both NMPC ports share around CasADi's generated SQP solver
 * (pil_nmpc_common.c): the stage data's form, the plan and warm start kept from step to step,
 * NmpcSolver.solve with its seed and acceptance checks, the warm start's shift and the shifted
 * plan's check. The paper port (pil_strategy_nmpc.c) and the full-operation port
 * (pil_strategy_nmpc_full.c) each fill the stage data their own way and decide around these. */
#ifndef PIL_NMPC_COMMON_H
#define PIL_NMPC_COMMON_H

#include <math.h>

#include "pil_nmpc_data.h"

/* what CasADi's stats() would report, set by the patched lines of pil_nmpc_casadi.c */
extern int pil_sqp_converged;
extern int pil_sqp_iterations;

/* NumPy's maximum and minimum: NaN in, NaN out */
static inline double pil_np_maximum(double a, double b) { return (a != a || b != b) ? NAN : (a >= b ? a : b); }
static inline double pil_np_minimum(double a, double b) { return (a != a || b != b) ? NAN : (a <= b ? a : b); }
static inline double pil_np_clip(double a, double lo, double hi) { return pil_np_minimum(pil_np_maximum(a, lo), hi); }

/* StageData as the NLP takes it */
typedef struct {
    double p[PIL_NMPC_NLP_PARAMETERS]; /* column k: StageData.parameters[:, k]; full: then the lambda offset */
    double u_lower[PIL_NMPC_HORIZON];
    double u_upper[PIL_NMPC_HORIZON];
    int driving[PIL_NMPC_HORIZON]; /* u matters (full operation: and the engine on) */
    int finite;
} pil_nmpc_stage;

/* the state both ports carry from step to step (NmpcPolicy._plan, _plan_age, _guess) */
typedef struct {
    int has_plan, plan_age, has_guess;
    double plan_u[PIL_NMPC_HORIZON];
    double guess[PIL_NMPC_NX], guess_lam_x[PIL_NMPC_NX], guess_lam_g[PIL_NMPC_NG];
} pil_nmpc_memory;

extern pil_nmpc_memory pil_nmpc;

/* an accepted NLP's answer: the primal, its multipliers (zeros unless they warm-start), the
 * split applied at each stage and the objective */
typedef struct {
    double primal[PIL_NMPC_NX], lam_x[PIL_NMPC_NX], lam_g[PIL_NMPC_NG], u[PIL_NMPC_HORIZON], objective_g;
} pil_nmpc_answer;

/* the warm start of a solve: none (cold), the kept guess with its multipliers, its primal only */
enum { PIL_NMPC_GUESS_COLD, PIL_NMPC_GUESS_KEPT, PIL_NMPC_GUESS_PRIMAL };

/* PIL_STATE layout of the kept guess: guess[NX], guess_lam_x[NX], guess_lam_g[NG] */
#define PIL_NMPC_GUESS_DOUBLES (2 * PIL_NMPC_NX + PIL_NMPC_NG)

/* StageData's stage k closed: u within [lower, upper] (lower kept PIL_NMPC_MIN_SPLIT_INTERVAL below
 * upper, not below 0), whether u matters, and s->finite cleared if the stage's column or bounds are
 * not finite */
void pil_nmpc_stage_bounds(pil_nmpc_stage *s, int k, double lower, double upper, int driving);
/* the solver's memory checked out once; no plan, no guess */
void pil_nmpc_reset(void);
/* NmpcSolver.solve from the warm start `kind` (the stages `reseed` seeded afresh besides the last
 * one; every stage on a cold start) with the acceptance checks of NmpcSolver._check; 1 if
 * accepted, else 0 and the reason (PIL_REASON_*) */
int pil_nmpc_solve(double soc0, const pil_nmpc_stage *s, int kind, const int *reseed, int n_reseed,
                   pil_nmpc_answer *a, int *reason);
/* the answer becomes the plan, and its shift the next step's guess */
void pil_nmpc_keep(const pil_nmpc_answer *a);
/* NmpcPolicy._shifted_plan: the rest of the kept plan, if the model says it stays feasible */
int pil_nmpc_shifted_plan(double soc, const pil_nmpc_stage *s, double *u0);
/* a step passes on the kept plan without a solve: it ages by one, its guess shifts by one stage */
void pil_nmpc_age_plan(void);
/* the kept plan and guess dropped (the fallback to the rule) */
void pil_nmpc_forget(void);
/* the kept guess and its multipliers to and from PIL_NMPC_GUESS_DOUBLES doubles */
void pil_nmpc_get_guess(double *state);
void pil_nmpc_set_guess(const double *state);

#endif /* PIL_NMPC_COMMON_H */
