/* pil_full.h: the plant's rules of full-hybrid operation, as the full-operation policies read them
 * (hevmpc.policies.ecms.FullCandidates, hevmpc.vehicle.plant.Plant); constants in pil_full_data.h. */
#ifndef PIL_FULL_H
#define PIL_FULL_H

#include "pil_protocol.h"

/* The largest engine-torque grid a full-operation policy asks for (the rule's 101 points). */
#define PIL_FULL_MAX_POINTS 128

/* MotorMap.power: the motor's electrical input power in W at (torque Nm, speed rad/s). */
double pil_full_motor_power(double torque_nm, double speed_radps);
/* EngineMap.fuel_rate: the engine's fuel rate in g/s at (torque Nm, speed rad/s). */
double pil_full_engine_fuel_rate(double torque_nm, double speed_radps);
/* The battery's power with the motor at (torque, speed): its input power plus the accessory load. */
double pil_full_battery_power(double torque_nm, double speed_radps);
/* Plant.power_bounds_w: the battery powers that keep the next SOC in bounds, within the limit. */
void pil_full_power_bounds(double soc, double *lower_w, double *upper_w);
/* Plant.may_stop: whether an engine that has run engine_on_time_s (0: off) may be off. */
int pil_full_may_stop(double engine_on_time_s);
/* FullCandidates.engine_off: whether the motor alone may drive this step. */
int pil_full_engine_off_ok(const pil_obs *obs);
/* FullCandidates.engine_on: the engine torques te_lo + (te_hi - te_lo) * unit[i] and whether the
 * battery can take each; returns how many are admissible. */
int pil_full_engine_on(const pil_obs *obs, const double *unit, int n, double *te, int *ok);

#endif /* PIL_FULL_H */
