/* pil_full.c: the plant's rules of full-hybrid operation (pil_full.h), operation by operation as
 * the Python code computes them, on the constants of pil_full_data.h. */
#include "pil_full.h"

#include "pil_controller.h"
#include "pil_full_data.h"

/* hevmpc.vehicle.components.bilinear: table[i, j] on (x_grid[i], y_grid[j]), held at the edges;
 * the interval by searchsorted(side="right") - 1, clipped to the last one. */
static int interval(const double *grid, int n, double x)
{
    int lo = 0, hi = n;
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (x < grid[mid]) hi = mid;
        else lo = mid + 1;
    }
    lo -= 1;
    if (lo < 0) return 0;
    if (lo > n - 2) return n - 2;
    return lo;
}

static double clip(double x, double lo, double hi)
{
    /* numpy.clip: minimum(maximum(x, lo), hi) */
    double y = x < lo ? lo : x;
    return y > hi ? hi : y;
}

/* bilinear on a row-major table[i * ny + j] over (xg[i], yg[j]); always inlined, so that each map's
 * look-up compiles to the code it had written out (the full rule's and DNN's instruction counts) */
static inline __attribute__((always_inline)) double bilinear(const double *xg, int nx, const double *yg, int ny, const double *t, double x, double y)
{
    double xa = clip(x, xg[0], xg[nx - 1]);
    double ya = clip(y, yg[0], yg[ny - 1]);
    int i = interval(xg, nx, xa), j = interval(yg, ny, ya);
    double tx = (xa - xg[i]) / (xg[i + 1] - xg[i]);
    double ty = (ya - yg[j]) / (yg[j + 1] - yg[j]);
    double top = t[i * ny + j] * (1 - ty) + t[i * ny + j + 1] * ty;
    double bottom = t[(i + 1) * ny + j] * (1 - ty) + t[(i + 1) * ny + j + 1] * ty;
    return top * (1 - tx) + bottom * tx;
}

double pil_full_motor_power(double torque_nm, double speed_radps)
{
    return bilinear(pil_full_motor_speed_radps, PIL_FULL_MOTOR_SPEEDS, pil_full_motor_torque_nm,
                    PIL_FULL_MOTOR_TORQUES, pil_full_motor_power_w, speed_radps, torque_nm);
}

double pil_full_engine_fuel_rate(double torque_nm, double speed_radps)
{
    return bilinear(pil_full_engine_torque_nm, PIL_FULL_ENGINE_TORQUES, pil_full_engine_speed_radps,
                    PIL_FULL_ENGINE_SPEEDS, pil_full_engine_fuel_rate_gps, torque_nm, speed_radps);
}

double pil_full_battery_power(double torque_nm, double speed_radps)
{
    return pil_full_motor_power(torque_nm, speed_radps) + PIL_FULL_ACCESSORY_W;
}

void pil_full_power_bounds(double soc, double *lower_w, double *upper_w)
{
    const int n = PIL_FULL_SOC_POINTS;
    double voc = pil_interp1(soc, pil_full_soc, pil_full_voc_v, n);
    double i_max = (soc - PIL_FULL_SOC_LOWER) * PIL_FULL_CAPACITY_AS / PIL_FULL_SAMPLE_TIME_S;
    double r_hi = pil_interp1(soc, pil_full_soc, i_max > 0 ? pil_full_r_discharge_ohm : pil_full_r_charge_ohm, n);
    double p_hi = i_max >= voc / (2 * r_hi) ? voc * voc / (4 * r_hi) : voc * i_max - r_hi * i_max * i_max;
    double i_min = (soc - PIL_FULL_SOC_UPPER) * PIL_FULL_CAPACITY_AS / PIL_FULL_SAMPLE_TIME_S;
    double r_lo = pil_interp1(soc, pil_full_soc, i_min < 0 ? pil_full_r_charge_ohm : pil_full_r_discharge_ohm, n);
    double p_lo = voc * i_min - r_lo * i_min * i_min;
    *lower_w = pil_py_max(p_lo, -PIL_FULL_POWER_LIMIT_W);
    *upper_w = pil_py_min(p_hi, PIL_FULL_POWER_LIMIT_W);
}

int pil_full_may_stop(double engine_on_time_s)
{
    return engine_on_time_s <= 0.0 || engine_on_time_s >= PIL_FULL_MIN_ENGINE_ON_S - PIL_FULL_TIME_TOLERANCE_S;
}

int pil_full_engine_off_ok(const pil_obs *obs)
{
    double td = obs->demand_torque_nm, p_lo, p_hi;
    double power = pil_full_battery_power(td, obs->motor_speed_radps);
    pil_full_power_bounds(obs->soc, &p_lo, &p_hi);
    return td <= obs->motor_max_torque_nm && p_lo <= power && power <= p_hi
           && pil_full_may_stop(obs->engine_on_time_s);
}

int pil_full_engine_on(const pil_obs *obs, const double *unit, int n, double *te, int *ok)
{
    double td = obs->demand_torque_nm, wm = obs->motor_speed_radps, p_lo, p_hi;
    double t_gen = obs->preview_motor_max_generator_torque_nm[0];
    double te_lo = pil_py_max(0.0, td - obs->motor_max_torque_nm);
    double te_hi = pil_py_max(pil_py_min(obs->engine_max_torque_nm, td + t_gen), te_lo);
    int i, admissible = 0;
    pil_full_power_bounds(obs->soc, &p_lo, &p_hi);
    for (i = 0; i < n; ++i) {
        double power;
        te[i] = te_lo + (te_hi - te_lo) * unit[i];
        power = pil_full_battery_power(td - te[i], wm);
        ok[i] = power >= p_lo && power <= p_hi;
        admissible += ok[i];
    }
    return admissible;
}
