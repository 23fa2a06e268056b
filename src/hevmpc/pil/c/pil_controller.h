/* pil_controller.h: what every PIL controller gives the harness (pil_main.c). */
#ifndef PIL_CONTROLLER_H
#define PIL_CONTROLLER_H

#include "pil_protocol.h"

typedef struct {
    double u;          /* torque split applied this step */
    double fallback;   /* 1 if the strategy could not decide as designed */
    double source;     /* PIL_SOURCE_* */
    double reason;     /* PIL_REASON_* (NMPC) */
    double iterations; /* solver iterations (NMPC) */
    double engine;     /* PIL_ENGINE_*: the requested engine state (full operation; 0 = as the plant implies) */
} pil_decision;

void pil_controller_reset(void);
void pil_controller_step(const pil_obs *obs, pil_decision *decision);
/* The state that carries from step to step, PIL_STATE_DOUBLES doubles (none for the rule). */
void pil_controller_get_state(double *state);
void pil_controller_set_state(const double *state);

/* Python's max(a, b) and min(a, b) on floats, NaN cases included: the ports follow the Python
 * policies operation by operation, so that the decisions agree to the last bit where they can. */
static inline double pil_py_max(double a, double b) { return b > a ? b : a; }
static inline double pil_py_min(double a, double b) { return b < a ? b : a; }

/* hevmpc.vehicle.plant.interp1: linear, held at the ends, the interval by bisect_right. */
static inline double pil_interp1(double x, const double *xs, const double *ys, int n)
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

#endif /* PIL_CONTROLLER_H */
