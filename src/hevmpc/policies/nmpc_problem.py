"""The NMPC problem of the paper's Eq. 4, described as plain data.

``NmpcProblem`` holds everything that defines the optimal control problem: horizon, sample time,
the prediction model and which one it is (``polynomial``: the paper's Eq. 2 fit; ``smooth``: cubic
B-splines of the plant's maps), the equivalence factor lambda(SOC), the SOC and battery power
bounds and the SOC-bound penalty. ``nmpc_solver.NmpcSolver`` builds a solver from
it once; per step only the parameters change: the initial SOC and, for each step of the horizon,
the previewed demand (``StageData``).

Per step k of the horizon, with the preview's demand Td, shaft speeds we, wm and flags:

- driving (moving, Td > 0): Te = u Td, Tm = (1 - u) Td (Eq. 1), fuel = mdot_f(Te, we) (Eq. 2);
  the torque limits become bounds on u: 1 - Tm_max / Td <= u <= Te_max / Td;
- braking (moving, Td <= 0): fuel cut, the motor regenerates Tm = max(Td, -Tgen) as the plant
  does, its battery power no lower than -P_max, and the SOC no higher than soc_upper (the plant
  hands the rest to the friction brakes); u has no effect and is pinned to 0;
- standstill: no fuel, no battery power, u pinned to 0.

In full-hybrid operation (``NmpcProblem.full``, ``hevmpc.policies.nmpc_full``) the engine state of
each step is given (an engine-state schedule, enumerated outside the NLP), and the same rows
express it: a traction step with the engine off is written as ``driving`` 0 and its whole demand
in ``motor_only_torque_nm`` (no fuel, the motor alone, u pinned); with the engine on, u's bounds
reach past 1 (load-point shifting) up to the motor's generating limit. The SOC upper bound is
then a bound of the NLP (charging is no longer capped by the model), and the accessory load adds
to the battery power of every step.

Battery power Pb = Pb(Tm, wm) (Eq. 2) <= P_max, SOC(k+1) = f(SOC(k), Pb) (Eq. 3), and the stage
cost is fuel [g] + lambda(SOC(k)) (SOC(k+1) - SOC(k)) (Eq. 4 with Eq. 7's lambda; in full operation
lambda(SOC(k)) + the solve's ``lambda_offset_g``, one more NLP parameter). The model
functions come from ``vehicle.control_model`` or ``hevmpc.vehicle.smooth_model.smooth_model(vehicle)``,
which have the same interface; the NLP is the same for both, and nothing here re-types an
equation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from hevmpc.policies.base import Preview
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc_settings import ModelName, SmoothModelSettings, SocBoundSettings
from hevmpc.vehicle.control_model import ControlModel
from hevmpc.vehicle.smooth_model import SmoothControlModel, smooth_model
from hevmpc.vehicle.vehicle import Vehicle

FloatArray = NDArray[np.float64]

STAGE_PARAMETERS: tuple[str, ...] = (
    "drive_torque_nm",
    "engine_speed_radps",
    "motor_speed_radps",
    "motor_only_torque_nm",
    "driving",
    "moving",
    "braking",
)
"""Rows of ``StageData.parameters``, one column per step of the horizon."""

PredictionModel = ControlModel | SmoothControlModel
"""What the NMPC predicts with: fuel_rate_gps, battery_power_w, soc_next on floats, NumPy and
CasADi symbols, and the battery's capacity and bounds."""


def prediction_model(
    vehicle: Vehicle, name: ModelName, smooth: SmoothModelSettings | None = None
) -> PredictionModel:
    """The named model of ``vehicle``: ``polynomial`` (``vehicle.control_model``) or ``smooth``
    (built once per vehicle and options)."""
    if name == "polynomial":
        return vehicle.control_model
    if name == "smooth":
        if smooth is None:
            return smooth_model(vehicle)
        return smooth_model(vehicle, smoothing=smooth.smoothing, battery=smooth.battery)
    raise ValueError(f"unknown NMPC model {name!r} (known: polynomial, smooth)")


@dataclass(frozen=True)
class NmpcProblem:
    """The optimal control problem of Eq. 4 as plain data; ``NmpcSolver`` builds from it."""

    horizon: int
    """N: steps of the prediction (and of the preview it needs)."""
    sample_time_s: float
    model: PredictionModel
    """The control-oriented model (Eqs. 2-3): the polynomials or the smooth maps."""
    model_name: ModelName
    """Which model: ``polynomial`` or ``smooth``."""
    equivalence_factor: EquivalenceFactor
    """lambda(SOC), g per unit SOC (negative)."""
    soc_lower: float
    soc_upper: float
    power_limit_w: float
    """Battery power limit, both directions."""
    soc_bounds: SocBoundSettings
    """Soft or hard SOC bounds, and the penalty of the soft ones."""
    idle_split_weight_g: float
    """g per unit u^2 where u has no effect (braking, standstill): pins the plan's u to 0."""
    full: bool = False
    """Full-hybrid operation: each solve is for a given engine-state schedule (module docstring)."""
    accessory_w: float = 0.0
    """Accessory load on the battery, W, every step (full operation; 0 in the paper's)."""

    @classmethod
    def for_vehicle(
        cls,
        vehicle: Vehicle,
        *,
        horizon: int,
        equivalence_factor: EquivalenceFactor,
        soc_bounds: SocBoundSettings,
        idle_split_weight_g: float,
        model: ModelName = "polynomial",
        smooth: SmoothModelSettings | None = None,
    ) -> NmpcProblem:
        """The problem of ``vehicle``: its sample time, battery bounds and named prediction model."""
        if horizon < 1:
            raise ValueError(f"NMPC horizon must be at least 1, got {horizon}")
        battery = vehicle.params.battery
        operation = vehicle.params.operation
        return cls(
            horizon=horizon,
            sample_time_s=vehicle.sample_time_s,
            model=prediction_model(vehicle, model, smooth),
            model_name=model,
            equivalence_factor=equivalence_factor,
            soc_lower=battery.soc_lower,
            soc_upper=battery.soc_upper,
            power_limit_w=battery.power_limit_w,
            soc_bounds=soc_bounds,
            idle_split_weight_g=idle_split_weight_g,
            full=operation.mode == "full",
            accessory_w=float(operation.accessory_load_w),
        )

    @property
    def soft(self) -> bool:
        """Whether the SOC bounds are soft (penalised) rather than hard."""
        return self.soc_bounds.mode == "soft"

    def stage_function(self) -> ca.Function:
        """One step of the horizon on CasADi symbols:
        (SOC, u, parameters) -> (SOC next, fuel g, battery power W)."""
        m = self.model
        soc = ca.SX.sym("soc")
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(STAGE_PARAMETERS))
        td, we, wm, t_motor, driving, moving, braking = (p[i] for i in range(len(STAGE_PARAMETERS)))
        engine_torque = u * td
        motor_torque = (1 - u) * td + t_motor
        fuel_g = driving * m.fuel_rate_gps(engine_torque, we) * self.sample_time_s
        power = ca.fmax(moving * m.battery_power_w(motor_torque, wm), -self.power_limit_w)
        if self.accessory_w:
            power = power + self.accessory_w
        soc_next = m.soc_next(soc, power)
        # the plant caps regeneration at the SOC upper bound (friction brakes take the rest)
        soc_next = ca.if_else(braking > 0, ca.fmin(soc_next, self.soc_upper), soc_next)
        return ca.Function(
            "nmpc_stage",
            [soc, u, p],
            [soc_next, fuel_g, power],
            ["soc", "u", "p"],
            ["soc_next", "fuel_g", "pb_w"],
        )

    def describe(self) -> dict[str, Any]:
        """The problem for a summary: horizon, model and its fit errors, bounds, lambda."""
        quality = self.model.quality
        return {
            "horizon": self.horizon,
            "model": self.model_name,
            "model_fit": {
                key: {"rmse": q.rmse, "max_abs_error": q.max_abs_error, "unit": q.unit}
                for key, q in quality.items()
                if key.startswith(("fuel_rate_gps", "battery_power_w"))
            },
            "sample_time_s": self.sample_time_s,
            "soc_lower": self.soc_lower,
            "soc_upper": self.soc_upper,
            "power_limit_w": self.power_limit_w,
            "soc_bounds": self.soc_bounds.model_dump(),
            "idle_split_weight_g": self.idle_split_weight_g,
            "operation": "full" if self.full else "paper",
            "accessory_w": self.accessory_w,
            "lambda": asdict(self.equivalence_factor),
        }


@dataclass(frozen=True)
class StageData:
    """The per-step parameters of one solve, from the preview."""

    parameters: FloatArray
    """(len(STAGE_PARAMETERS), N), rows as ``STAGE_PARAMETERS``."""
    u_lower: FloatArray
    u_upper: FloatArray
    driving: NDArray[np.bool_]
    """Steps where u matters (moving, positive demand)."""
    finite: bool
    """Every parameter and bound is a finite number (else no solve is attempted)."""
    lambda_offset_g: float = 0.0
    """Full operation: added to lambda(SOC) over the whole horizon, g per unit SOC (the NMPC's
    integral SOC feedback, ``FullOperationSettings.lambda_integral_gain``); the paper NLP has no
    such parameter."""

    def nlp_parameters(self, full: bool) -> FloatArray:
        """The NLP's parameter vector: the stage columns one after another, and in full operation
        the lambda offset after them."""
        p = self.parameters.ravel(order="F")
        return np.append(p, self.lambda_offset_g) if full else p

    @classmethod
    def from_preview(cls, preview: Preview, horizon: int, min_interval: float) -> StageData:
        """Parameters and u bounds of the next ``horizon`` steps; u's interval is never narrower
        than ``min_interval``. A preview of another length than the horizon is an error: the
        simulator must be run with the policy's horizon."""
        td = preview.demand_torque_nm
        if td.shape[0] != horizon:
            raise ValueError(
                f"the preview has {td.shape[0]} steps, the NMPC's horizon is {horizon}: "
                "simulate with the same horizon"
            )
        moving = preview.moving
        driving = moving & (td > 0)
        braking = moving ^ driving
        p = np.empty((len(STAGE_PARAMETERS), horizon))
        p[0] = td * driving  # a NaN demand stays NaN (NaN * 0)
        p[1] = preview.engine_speed_radps
        p[2] = preview.motor_speed_radps
        p[3] = np.maximum(td, -preview.motor_max_generator_torque_nm) * braking
        p[4] = driving
        p[5] = moving
        p[6] = braking
        inverse_td = 1.0 / np.where(driving, td, 1.0)
        # off the drive steps u has no effect: free on [0, 1], pinned to 0 by a tiny cost (equal
        # bounds would change fatrop's structure from step to step)
        u_upper = np.where(driving, np.minimum(1.0, preview.engine_max_torque_nm * inverse_td), 1.0)
        u_lower = np.where(driving, np.maximum(0.0, 1.0 - preview.motor_max_torque_nm * inverse_td), 0.0)
        # demand beyond engine plus motor: both at their maximum, as the plant does (a sliver of
        # an interval rather than equal bounds, for the same reason)
        u_lower = np.minimum(u_lower, np.maximum(u_upper - min_interval, 0.0))
        finite = bool(np.isfinite(p.sum() + u_lower.sum() + u_upper.sum()))
        return cls(p, u_lower, u_upper, driving, finite)

    @classmethod
    def for_schedule(
        cls,
        preview: Preview,
        horizon: int,
        min_interval: float,
        engine_on: NDArray[np.bool_],
        lambda_offset_g: float = 0.0,
    ) -> StageData:
        """``from_preview`` in full-hybrid operation for the engine-state schedule ``engine_on``
        (one flag per step of the horizon): a traction step with the engine off drives on the
        motor alone (its demand in ``motor_only_torque_nm``, u pinned); with the engine on, u runs
        from max(0, 1 - Tm_max/Td) to min(Te_max, Td + Tgen)/Td, past 1 when the engine charges."""
        stage = cls.from_preview(preview, horizon, min_interval)
        p = stage.parameters.copy()
        td = preview.demand_torque_nm
        driving = stage.driving
        on = driving & engine_on
        off = driving & ~engine_on
        p[0] = td * on
        p[3] = np.where(off, td, p[3])
        p[4] = on
        inverse_td = 1.0 / np.where(on, td, 1.0)
        top = np.minimum(preview.engine_max_torque_nm, td + preview.motor_max_generator_torque_nm)
        u_upper = np.where(on, top * inverse_td, 1.0)
        u_lower = np.where(on, np.maximum(0.0, 1.0 - preview.motor_max_torque_nm * inverse_td), 0.0)
        u_lower = np.minimum(u_lower, np.maximum(u_upper - min_interval, 0.0))
        finite = bool(np.isfinite(p.sum() + u_lower.sum() + u_upper.sum()))
        return cls(p, u_lower, u_upper, on, finite, lambda_offset_g)
