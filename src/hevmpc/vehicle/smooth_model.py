"""A smooth control-oriented model of the plant's own maps (the NMPC's ``model = "smooth"``).

The paper's quadratic polynomials (``control_model``) cannot follow the engine map at low torque,
where the split decisions are made (R^2 0.71 at zero torque). This model keeps the maps
themselves, made smooth enough for a Newton-type solver:

- fuel rate on (engine torque, speed) and battery power on (motor torque, speed): tensor-product
  cubic B-splines (C2), CasADi's ``bspline`` interpolant with the ``smooth_linear`` algorithm:
  the plant's bilinear interpolation with its kinks rounded (``smoothing`` is the fraction of
  each grid cell over which a kink is rounded, 0 < smoothing < 0.5; more is smoother and further
  from the plant between the grid points);
- each grid is first extended by one cell on every side (values extrapolated linearly), and the
  inputs are clamped into that extended grid: CasADi's B-spline is zero outside its grid, and a
  clamp on the map's own edge would put a kink at zero engine torque and at the motor's torque
  limit, where many optimal splits lie; one cell further out the clamp never binds in use;
- open-circuit voltage and charge/discharge resistance on SOC: the control model's polynomials
  (``battery = "polynomial"``) or 1-D splines of the plant's tables by the same method
  (``battery = "spline"``); Eq. 3 as in ``control_model``.

Every function evaluates on floats, NumPy arrays and CasADi symbols, through the same CasADi
function, so the values agree exactly. ``quality`` reports the fit against the maps as
``ControlModel.quality`` does (RMSE, max error, at zero torque), at the map's points and, denser,
against the plant's bilinear interpolation between them.
"""

from __future__ import annotations

import itertools
import weakref
from dataclasses import asdict, dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from hevmpc.vehicle.components import FloatArray, bilinear
from hevmpc.vehicle.control_model import ControlModel, FitQuality
from hevmpc.vehicle.equations import backend, soc_next
from hevmpc.vehicle.vehicle import Vehicle

BatteryModel = Literal["polynomial", "spline"]
DEFAULT_SMOOTHING = 0.49
DEFAULT_BATTERY: BatteryModel = "polynomial"
_DENSE_PER_CELL = 8
"""Points per grid cell and axis where the fit is compared with the plant's interpolation."""


def _extend(axis: FloatArray) -> FloatArray:
    return np.concatenate([[2 * axis[0] - axis[1]], axis, [2 * axis[-1] - axis[-2]]])


def _extend_table(table: FloatArray) -> FloatArray:
    """Linear extrapolation by one row/column on every side (any number of dimensions)."""
    out = np.asarray(table, dtype=float)
    for axis in range(out.ndim):
        first = 2 * np.take(out, [0], axis) - np.take(out, [1], axis)
        last = 2 * np.take(out, [-1], axis) - np.take(out, [-2], axis)
        out = np.concatenate([first, out, last], axis=axis)
    return out


def _is_symbolic(*args: Any) -> bool:
    return any(isinstance(a, ca.SX | ca.MX) for a in args)


class MapSpline:
    """One map as a cubic B-spline over its grid (extended by one cell), inputs clamped into the
    extended grid. Call with floats, NumPy arrays (broadcast) or CasADi symbols."""

    def __init__(self, name: str, axes: list[FloatArray], table: FloatArray, smoothing: float) -> None:
        if not 0.0 < smoothing < 0.5:
            raise ValueError(f"spline smoothing must be in (0, 0.5), got {smoothing}")
        extended = [_extend(np.asarray(a, dtype=float)) for a in axes]
        self.name = name
        self.grid_shape = tuple(len(a) for a in axes)
        self.lower = tuple(float(a[0]) for a in extended)
        self.upper = tuple(float(a[-1]) for a in extended)
        self.spline = ca.interpolant(
            name,
            "bspline",
            [a.tolist() for a in extended],
            _extend_table(table).ravel(order="F").tolist(),
            {"algorithm": "smooth_linear", "smooth_linear_frac": smoothing},
        )
        inputs = [ca.SX.sym(f"x{i}") for i in range(len(axes))]
        self.numeric = ca.Function(name + "_eval", inputs, [self.symbolic(*inputs)])
        """The same function on numbers (auto-mapped over columns)."""

    def symbolic(self, *args: Any) -> Any:
        """The spline at CasADi symbols, each clamped into the extended grid."""
        clamped = [
            ca.fmin(ca.fmax(a, lo), hi) for a, lo, hi in zip(args, self.lower, self.upper, strict=True)
        ]
        return self.spline(ca.vertcat(*clamped))

    def __call__(self, *args: Any) -> Any:
        """The spline at the arguments: a CasADi expression, a float, or an array of the broadcast shape."""
        if _is_symbolic(*args):
            return self.symbolic(*args)
        if all(type(a) is float for a in args):
            return float(self.numeric(*args))
        arrays = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in args))
        out = self.numeric(*(a.reshape(1, -1) for a in arrays))
        return np.asarray(out, dtype=float).reshape(arrays[0].shape)


@dataclass(frozen=True)
class SmoothControlModel:
    """The plant's maps as smooth functions, with the interface of ``ControlModel`` that the
    controllers use."""

    fuel: MapSpline
    """g/s on (engine torque Nm, engine speed rad/s)."""
    power: MapSpline
    """Battery power W on (motor torque Nm, motor speed rad/s)."""
    battery: BatteryModel
    voc: MapSpline | None
    r_discharge: MapSpline | None
    r_charge: MapSpline | None
    polynomial: ControlModel
    """The paper's model: its battery polynomials when ``battery = "polynomial"``."""
    smoothing: float
    capacity_as: float
    sample_time_s: float
    soc_lower: float
    soc_upper: float
    power_limit_w: float
    quality: dict[str, FitQuality]

    def fuel_rate_gps(self, engine_torque_nm: Any, engine_speed_radps: Any) -> Any:
        """Fuel rate in g/s on the fuel spline at (engine torque Nm, speed rad/s)."""
        return self.fuel(engine_torque_nm, engine_speed_radps)

    def battery_power_w(self, motor_torque_nm: Any, motor_speed_radps: Any) -> Any:
        """Battery power in W on the power spline at (motor torque Nm, speed rad/s)."""
        return self.power(motor_torque_nm, motor_speed_radps)

    def voc_v(self, soc: Any) -> Any:
        """Open-circuit voltage in V at a SOC: the spline, or the polynomial of the ``polynomial`` battery."""
        if self.voc is None:
            return self.polynomial.voc_v(soc)
        return self.voc(soc)

    def resistance_ohm(self, soc: Any, power_w: Any) -> Any:
        """Resistance in ohm at a SOC, discharge for positive power, else charge: splines or polynomials."""
        if self.r_discharge is None or self.r_charge is None:
            return self.polynomial.resistance_ohm(soc, power_w)
        ops = backend(soc, power_w)
        return ops.if_else(power_w > 0, self.r_discharge(soc), self.r_charge(soc))

    def soc_next(self, soc: Any, power_w: Any) -> Any:
        """Eq. 3 on Vc(SOC) and R(SOC) (charge or discharge by the power's sign: the current is
        continuous there, so the step is C1)."""
        return soc_next(
            soc,
            self.voc_v(soc),
            self.resistance_ohm(soc, power_w),
            power_w,
            self.capacity_as,
            self.sample_time_s,
        )

    def report(self) -> dict[str, Any]:
        """The model's kind, spline grids and smoothing, battery model and fit qualities, for a report."""
        return {
            "kind": "smooth",
            "fuel_rate_gps": {"bspline_grid": list(self.fuel.grid_shape), "smoothing": self.smoothing},
            "battery_power_w": {"bspline_grid": list(self.power.grid_shape), "smoothing": self.smoothing},
            "battery": self.battery,
            "quality": {k: asdict(v) for k, v in self.quality.items()},
        }


def _dense(axis: FloatArray) -> FloatArray:
    cells = [np.linspace(a, b, _DENSE_PER_CELL + 1)[:-1] for a, b in itertools.pairwise(axis)]
    return np.concatenate([*cells, axis[-1:]])


def fit_smooth_model(
    vehicle: Vehicle, *, smoothing: float = DEFAULT_SMOOTHING, battery: BatteryModel = DEFAULT_BATTERY
) -> SmoothControlModel:
    """Build the smooth model from ``vehicle``'s maps and report its fit."""
    engine, motor, tables = vehicle.engine, vehicle.motor, vehicle.battery
    polynomial = vehicle.control_model
    fuel = MapSpline(
        "smooth_fuel_rate", [engine.torque_nm, engine.speed_radps], engine.fuel_rate_gps, smoothing
    )
    power = MapSpline(
        "smooth_battery_power", [motor.torque_nm, motor.speed_radps], motor.battery_power_w.T, smoothing
    )
    quality: dict[str, FitQuality] = {}

    # engine, at the map's own points inside the full-load curve (as ControlModel), at zero
    # torque, and against the plant's interpolation on a dense grid inside the full-load curve
    te, we = np.meshgrid(engine.source_torque_nm, engine.speed_radps, indexing="ij")
    inside = te <= engine.max_torque_at_speed_nm[None, :] + 1e-9
    quality["fuel_rate_gps"] = FitQuality.of(
        fuel(te[inside], we[inside]), engine.source_fuel_rate_gps[inside], "g/s"
    )
    zero = np.zeros_like(engine.speed_radps)
    quality["fuel_rate_gps_at_zero_torque"] = FitQuality.of(
        fuel(zero, engine.speed_radps), engine.fuel_rate_gps[0], "g/s"
    )
    te, we = np.meshgrid(_dense(engine.torque_nm), _dense(engine.speed_radps), indexing="ij")
    inside = te <= engine.max_torque(we) + 1e-9
    plant = bilinear(engine.torque_nm, engine.speed_radps, engine.fuel_rate_gps, te[inside], we[inside])
    quality["fuel_rate_gps_dense"] = FitQuality.of(fuel(te[inside], we[inside]), plant, "g/s")

    # motor, at the map's points inside the torque limits, and densely against the plant's
    wm, tm = np.meshgrid(motor.speed_radps, motor.torque_nm, indexing="ij")
    inside = (tm <= motor.max_motor_torque_at_speed_nm[:, None] + 1e-9) & (
        tm >= -motor.max_generator_torque_at_speed_nm[:, None] - 1e-9
    )
    quality["battery_power_w"] = FitQuality.of(
        power(tm[inside], wm[inside]), motor.battery_power_w[inside], "W"
    )
    wm, tm = np.meshgrid(_dense(motor.speed_radps), _dense(motor.torque_nm), indexing="ij")
    inside = (tm <= motor.max_motor_torque(wm) + 1e-9) & (tm >= -motor.max_generator_torque(wm) - 1e-9)
    plant = bilinear(motor.speed_radps, motor.torque_nm, motor.battery_power_w, wm[inside], tm[inside])
    quality["battery_power_w_dense"] = FitQuality.of(power(tm[inside], wm[inside]), plant, "W")

    voc = r_dis = r_chg = None
    if battery == "spline":
        voc = MapSpline("smooth_voc", [tables.soc], tables.voc_v, smoothing)
        r_dis = MapSpline("smooth_r_discharge", [tables.soc], tables.r_discharge_ohm, smoothing)
        r_chg = MapSpline("smooth_r_charge", [tables.soc], tables.r_charge_ohm, smoothing)
        soc = np.linspace(*vehicle.params.control_model.fit_soc_range, 81)
        for key, spline, table, unit in (
            ("open_circuit_voltage_v", voc, tables.voc_v, "V"),
            ("resistance_discharge_ohm", r_dis, tables.r_discharge_ohm, "ohm"),
            ("resistance_charge_ohm", r_chg, tables.r_charge_ohm, "ohm"),
        ):
            quality[key] = FitQuality.of(spline(soc), np.interp(soc, tables.soc, table), unit)
    elif battery == "polynomial":
        for key in ("open_circuit_voltage_v", "resistance_discharge_ohm", "resistance_charge_ohm"):
            quality[key] = polynomial.quality[key]
    else:
        raise ValueError(f"unknown battery model {battery!r} (known: polynomial, spline)")

    return SmoothControlModel(
        fuel=fuel,
        power=power,
        battery=battery,
        voc=voc,
        r_discharge=r_dis,
        r_charge=r_chg,
        polynomial=polynomial,
        smoothing=smoothing,
        capacity_as=tables.capacity_as,
        sample_time_s=vehicle.sample_time_s,
        soc_lower=tables.soc_lower,
        soc_upper=tables.soc_upper,
        power_limit_w=tables.power_limit_w,
        quality=quality,
    )


_CACHE: weakref.WeakKeyDictionary[Vehicle, dict[tuple[float, str], SmoothControlModel]] = (
    weakref.WeakKeyDictionary()
)


def smooth_model(
    vehicle: Vehicle, *, smoothing: float = DEFAULT_SMOOTHING, battery: BatteryModel = DEFAULT_BATTERY
) -> SmoothControlModel:
    """``fit_smooth_model``, built once per vehicle and options."""
    per_vehicle = _CACHE.setdefault(vehicle, {})
    key = (float(smoothing), battery)
    if key not in per_vehicle:
        per_vehicle[key] = fit_smooth_model(vehicle, smoothing=smoothing, battery=battery)
    return per_vehicle[key]
