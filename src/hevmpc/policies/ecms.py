"""Equivalent consumption minimisation strategy (ECMS).

Per step the split minimises fuel plus the equivalent fuel of the battery's chemical energy
change,

    J(u) = mdot_f(u Td, we) dt - s * C * Vc(SOC) * (SOC_next(u) - SOC) / LHV,

over a grid of splits spanning what the engine and motor torque limits allow, that respect the
battery power limit and keep SOC_next
(by the model) within bounds. The model is the component maps (``model = "maps"``, the
default: what a production ECMS calibrates on) or the control-oriented polynomials
(``model = "polynomial"``, the NMPC's model). The equivalence factor has SOC feedback,
s = s0 + kp (SOC_ref - SOC); s0 is tuned once to be charge-sustaining on a reference cycle
(``hevmpc.sim.tuning.tune_equivalence_factor``), never on the cycle being evaluated. In the NMPC's
terms this is N = 1 with lambda = -s C Vc / LHV.

In full-hybrid operation (``operation.mode = "full"``, ``[ecms.full]``) the candidates are the
engine off (the motor alone, if its torque and the battery allow) and the engine on with its
torque on a grid from max(0, Td - Tm_max) to min(Te_max, Td + T_gen) (u = Te/Td; u > 1 charges,
load-point shifting), all within the plant's battery power bounds (``Plant.power_bounds_w``, the
accessory load included). The same cost picks one; while the engine is off, every engine-on
candidate also pays for the start: ``start_fuel_share`` of its fuel (``engine_start_fuel_g``).
All of it (1) weighs a start against one step's saving only, which starts the engine late; the
minimum on-time's share (dt / min_engine_on_s, 0.2) treats the step's cost as standing for each
step of the run a start commits the engine to, which starts it too often on stop-and-go drives;
the share is a calibration (docs/strategies.md, "Full operation"). The minimum on-time is the plant's
own rule: while ``Plant.may_stop`` forbids a stop (``Observation.engine_on_time_s``), engine off
is no candidate, and in braking the engine is asked to stay on (declutched, idling). Once it may
stop, a running engine idles on through a braking phase for ``braking_idle_share`` of the time its
idle fuel takes to reach a start's (1: the break-even rule of stopping under an unknown stop
length, ``engine_start_fuel_g`` over the idle fuel rate, 10 s for the default engine), then
stops; a stop of the car stops it. Measured on route-trained-01 / 02 the break-even idle cut the
A-ECMS's starts from 41 / 44 to 30 and its gap to the DP from 11.8 / 12.6 % to 8.5 / 7.4 % before
retuning. In traction a running engine stops with hysteresis (``stop_restart_share``): only once
what engine off would have saved against the best engine-on candidate, summed over consecutive
traction steps in which it was the cheaper, reaches that share of a start's fuel (a step in which
engine on is the cheaper, or engine off is no candidate, starts the sum afresh). With share 0 it
stops whenever one step favours engine off, which on a noisy demand (a light step between heavy
ones) stops it for 1-3 s and pays a restart each time. The full operation minimises on the
component maps; the shares are calibrations (docs/strategies.md, "Full operation").
"""

from __future__ import annotations

import numpy as np

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.settings import EcmsSettings, default_settings
from hevmpc.vehicle import equations as eq
from hevmpc.vehicle.plant import TIME_TOLERANCE_S, Plant
from hevmpc.vehicle.vehicle import Vehicle

_ENGINE_ONLY = Decision(1.0)
_ENGINE_OFF = Decision(0.0, engine_on=False)
_ENGINE_KEPT_ON = Decision(0.0, engine_on=True)
G_PER_KG = 1000.0


class FullCandidates:
    """The admissible requests of one step in full-hybrid operation, by the plant's rules
    (``Plant._step_full``): engine off (the motor alone) and engine on at a grid of engine
    torques, each with its fuel and the battery's next SOC."""

    def __init__(self, vehicle: Vehicle, engine_torque_points: int, start_fuel_share: float = 1.0) -> None:
        self.vehicle = vehicle
        self.plant = Plant(vehicle)
        op = vehicle.params.operation
        self.accessory_w = float(op.accessory_load_w)
        self.start_fuel_g = float(op.engine_start_fuel_g)
        self._unit = np.linspace(0.0, 1.0, engine_torque_points)
        self._dt = float(vehicle.sample_time_s)
        self.start_share = float(start_fuel_share)
        """The share of a start's fuel an engine-on candidate pays while the engine is off."""

    def may_stop(self, obs: Observation) -> bool:
        """Whether the engine may be off in this step (the plant's minimum on-time)."""
        return self.plant.may_stop(obs.engine_on_time_s)

    def braking(self, obs: Observation) -> Decision:
        """Braking or standstill: engine off, or kept on (idling) while it may not stop."""
        return _ENGINE_OFF if not obs.moving or self.may_stop(obs) else _ENGINE_KEPT_ON

    @property
    def break_even_idle_s(self) -> float:
        """How long idling burns a start's fuel."""
        idle = self.vehicle.engine.idle_speed_radps
        return self.start_fuel_g / float(self.vehicle.engine.fuel_rate(0.0, idle))

    def soc_next(self, soc: float, power_w: np.ndarray) -> np.ndarray:
        """SOC after one step from ``soc`` at each battery power ``power_w`` (W)."""
        b = self.vehicle.battery
        s = np.full_like(power_w, soc)
        return eq.soc_next(s, float(b.voc(soc)), b.resistance(s, power_w), power_w, b.capacity_as, self._dt)

    def engine_off(self, obs: Observation) -> tuple[bool, float]:
        """(admissible, battery power W) of the motor driving alone."""
        td = obs.demand_torque_nm
        power = float(self.vehicle.motor.power(td, obs.motor_speed_radps)) + self.accessory_w
        p_lo, p_hi = self.plant.power_bounds_w(obs.soc)
        ok = td <= obs.motor_max_torque_nm and p_lo <= power <= p_hi and self.may_stop(obs)
        return ok, power

    def engine_on(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(engine torque Nm, fuel rate g/s, battery power W, admissible) of the engine-on grid."""
        td = obs.demand_torque_nm
        t_gen = float(obs.preview.motor_max_generator_torque_nm[0])
        te_lo = max(0.0, td - obs.motor_max_torque_nm)
        te_hi = max(min(obs.engine_max_torque_nm, td + t_gen), te_lo)
        te = te_lo + (te_hi - te_lo) * self._unit
        v = self.vehicle
        fuel_gps = v.engine.fuel_rate(te, np.full_like(te, obs.engine_speed_radps))
        power = v.motor.power(td - te, np.full_like(te, obs.motor_speed_radps)) + self.accessory_w
        p_lo, p_hi = self.plant.power_bounds_w(obs.soc)
        return te, fuel_gps, power, (power >= p_lo) & (power <= p_hi)


class EcmsPolicy(Policy):
    """ECMS (``--strategy ecms``): per step, the split minimising fuel plus the equivalent fuel of
    the battery's energy change, with a proportional SOC feedback on the equivalence factor."""

    name = "ecms"

    def __init__(self, vehicle: Vehicle, settings: EcmsSettings | None = None) -> None:
        super().__init__(vehicle)
        self.settings = settings or default_settings().ecms
        self.model = vehicle.control_model
        self._u = np.linspace(0.0, 1.0, self.settings.split_grid_points)
        self._soc_ref = vehicle.params.battery.soc_reference
        self._lhv_jpg = vehicle.params.engine.lower_heating_value_jpkg / G_PER_KG
        self._dt = vehicle.sample_time_s
        battery = vehicle.params.battery
        self._capacity_as = battery.capacity_as
        self._power_limit_w = battery.power_limit_w
        self._soc_lower = battery.soc_lower
        self.full = vehicle.params.operation.mode == "full"
        self._full: FullCandidates | None = None
        if self.full:
            if self.settings.model != "maps":
                raise InputError(
                    f"{self.name}: full-hybrid operation minimises on the component maps only "
                    f"(model = 'maps', not {self.settings.model!r})"
                )
            f = self.settings.full
            self._full = FullCandidates(vehicle, f.engine_torque_points, f.start_fuel_share)
            self._braking_idle_limit_s = f.braking_idle_share * self._full.break_even_idle_s
            """How long a running engine idles through a braking phase before it stops, s."""
            self._stop_restart_g = f.stop_restart_share * self._full.start_fuel_g
            """Stop hysteresis: the summed saving at which a running engine stops, g."""
        self._braking_idle_s = 0.0
        """Idling in the current braking phase since the engine could have stopped, s."""
        self._stop_saving_g = 0.0
        """What engine off would have saved over the running engine's consecutive traction
        steps in which it was the cheaper (full operation), g."""

    def reset(self) -> None:
        """Forget the braking phase's idling and the stop hysteresis's saving (full operation)."""
        self._braking_idle_s = 0.0
        self._stop_saving_g = 0.0

    def equivalence_factor(self, soc: float) -> float:
        """s at this SOC: s0 + kp (SOC_ref - SOC), ``[ecms.full]``'s in full operation."""
        if self.full:
            f = self.settings.full
            return f.equivalence_factor + f.soc_feedback_gain * (self._soc_ref - soc)
        return self.settings.equivalence_factor + self.settings.soc_feedback_gain * (self._soc_ref - soc)

    def decide(self, obs: Observation) -> Decision:
        """The split (and in full operation the engine state) of least equivalent fuel."""
        if self._full is not None:
            return self._decide_full(obs, self._full)
        td = obs.demand_torque_nm
        if not obs.moving or td <= 0:
            return _ENGINE_ONLY
        # candidates span the splits the engine and motor torque limits allow
        u_lo = max(0.0, 1.0 - obs.motor_max_torque_nm / td)
        u_hi = min(1.0, obs.engine_max_torque_nm / td)
        if u_lo >= u_hi:  # demand beyond engine plus motor: the most the engine can give
            return Decision(min(max(u_hi, 0.0), 1.0))
        u = u_lo + (u_hi - u_lo) * self._u
        te = u * td
        tm = td - te
        soc = np.full_like(u, obs.soc)
        if self.settings.model == "maps":
            v = self.vehicle
            fuel_gps = v.engine.fuel_rate(te, np.full_like(u, obs.engine_speed_radps))
            pb = v.motor.power(tm, np.full_like(u, obs.motor_speed_radps))
            b = v.battery
            voc = float(b.voc(obs.soc))
            soc_next = eq.soc_next(soc, voc, b.resistance(soc, pb), pb, b.capacity_as, self._dt)
        else:
            m = self.model
            fuel_gps = m.fuel_rate_gps(te, obs.engine_speed_radps)
            pb = m.battery_power_w(tm, obs.motor_speed_radps)
            voc = m.voc_v(obs.soc)
            soc_next = m.soc_next(soc, pb)
        s = self.equivalence_factor(obs.soc)
        cost = fuel_gps * self._dt - s * self._capacity_as * voc * (soc_next - obs.soc) / self._lhv_jpg
        feasible = (pb <= self._power_limit_w) & (soc_next >= self._soc_lower)
        if not feasible.any():
            return Decision(1.0, fallback=True)
        cost = np.where(feasible, cost, np.inf)
        return Decision(float(u[int(np.argmin(cost))]))

    def _decide_full(self, obs: Observation, c: FullCandidates) -> Decision:
        td = obs.demand_torque_nm
        if not obs.moving or td <= 0:
            decision = c.braking(obs)
            if obs.moving and obs.engine_on_time_s > 0.0 and decision.engine_on is False:
                self._braking_idle_s += self._dt
                if self._braking_idle_s <= self._braking_idle_limit_s + TIME_TOLERANCE_S:
                    return _ENGINE_KEPT_ON
            return decision
        self._braking_idle_s = 0.0
        s = self.equivalence_factor(obs.soc)
        voc = float(self.vehicle.battery.voc(obs.soc))
        price = s * self._capacity_as * voc / self._lhv_jpg  # g per unit SOC
        off_ok, off_power = c.engine_off(obs)
        te, fuel_gps, power, ok = c.engine_on(obs)
        if not ok.any():
            return Decision(1.0, fallback=True, engine_on=True)
        running = obs.engine_on_time_s > 0.0
        start_g = 0.0 if running else c.start_share * c.start_fuel_g
        cost = fuel_gps * self._dt + start_g - price * (c.soc_next(obs.soc, power) - obs.soc)
        cost = np.where(ok, cost, np.inf)
        i = int(np.argmin(cost))
        if not off_ok:  # off is no candidate: a stop would force a restart, or may not be yet
            self._stop_saving_g = 0.0
            return Decision(float(te[i] / td), engine_on=True)
        off_cost = -price * (float(c.soc_next(obs.soc, np.array([off_power]))[0]) - obs.soc)
        saving = float(cost[i]) - off_cost  # what engine off saves in this step, g
        # stop hysteresis: a running engine stops once engine off's savings over consecutive
        # traction steps reach the share of a restart (share 0: whenever this step favours off)
        self._stop_saving_g = self._stop_saving_g + saving if running and saving >= 0.0 else 0.0
        if saving >= 0.0 and (not running or self._stop_saving_g >= self._stop_restart_g):
            self._stop_saving_g = 0.0
            return _ENGINE_OFF
        return Decision(float(te[i] / td), engine_on=True)

    def describe(self) -> dict[str, object]:
        """The strategy's name and its settings (the paper operation's and the ``full`` table)."""
        return {"name": self.name, **self.settings.model_dump()}
