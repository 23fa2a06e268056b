"""The control-oriented model: the paper's Eq. 2 polynomials and Eq. 3, fitted from the maps.

The plant evaluates maps; controllers (ECMS, NMPC, the network's data) use this smooth model.
Fitted by least squares:

- fuel rate a0..a5 on the engine map's own points inside the full-load curve (g/s, Nm, rad/s),
  kept non-negative when evaluated;
- battery power b0..b5 on the motor map's points inside its torque limits (W, Nm, rad/s);
- Vc(SOC), R_discharge(SOC), R_charge(SOC) as polynomials fitted to the plant's interpolated
  tables on ``control_model.fit_soc_range``.

Every function evaluates on floats, NumPy arrays and CasADi symbols (see ``equations``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from hevmpc.vehicle.equations import backend, poly1, quadratic_poly, soc_next
from hevmpc.vehicle.vehicle import Vehicle

_DENSE_SOC_POINTS = 81


@dataclass(frozen=True)
class FitQuality:
    """How well one fit matches its data: R^2, RMS and largest absolute error (in ``unit``), points."""

    r2: float
    rmse: float
    max_abs_error: float
    points: int
    unit: str

    @classmethod
    def of(cls, fitted: np.ndarray, data: np.ndarray, unit: str) -> FitQuality:
        """The quality of ``fitted`` against ``data``."""
        residual = fitted - data
        ss_res = float(np.sum(residual**2))
        ss_tot = float(np.sum((data - data.mean()) ** 2))
        return cls(
            r2=1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0,
            rmse=float(np.sqrt(np.mean(residual**2))),
            max_abs_error=float(np.max(np.abs(residual))),
            points=int(data.size),
            unit=unit,
        )


@dataclass(frozen=True)
class ControlModel:
    """Smooth powertrain model for controllers. All coefficients are plain tuples."""

    fuel_coefficients: tuple[float, ...]
    """a0..a5 of mdot_f(Te, we) in g/s."""
    battery_power_coefficients: tuple[float, ...]
    """b0..b5 of Pb(Tm, wm) in W."""
    voc_poly: tuple[float, ...]
    r_discharge_poly: tuple[float, ...]
    r_charge_poly: tuple[float, ...]
    capacity_as: float
    sample_time_s: float
    soc_lower: float
    soc_upper: float
    power_limit_w: float
    quality: dict[str, FitQuality]

    def fuel_rate_gps(self, engine_torque_nm: Any, engine_speed_radps: Any) -> Any:
        """Fuel rate in g/s by the Eq. 2 polynomial (a0..a5) at (torque Nm, speed rad/s), floored at 0."""
        ops = backend(engine_torque_nm, engine_speed_radps)
        return ops.fmax(quadratic_poly(self.fuel_coefficients, engine_torque_nm, engine_speed_radps), 0.0)

    def battery_power_w(self, motor_torque_nm: Any, motor_speed_radps: Any) -> Any:
        """Battery power in W by Eq. 2b (b0..b5) at (motor torque Nm, speed rad/s); negative when charging."""
        return quadratic_poly(self.battery_power_coefficients, motor_torque_nm, motor_speed_radps)

    def voc_v(self, soc: Any) -> Any:
        """Open-circuit voltage in V at a SOC, by the fitted polynomial."""
        return poly1(self.voc_poly, soc)

    def resistance_ohm(self, soc: Any, power_w: Any) -> Any:
        """Internal resistance in ohm at a SOC: the discharge fit for positive power, else the charge fit."""
        ops = backend(soc, power_w)
        return ops.if_else(power_w > 0, poly1(self.r_discharge_poly, soc), poly1(self.r_charge_poly, soc))

    def soc_next(self, soc: Any, power_w: Any) -> Any:
        """Eq. 3 on the fitted Vc and R. Charge or discharge resistance by the power's sign: the
        current is continuous there (zero at zero power for either R), so the step is C1."""
        return soc_next(
            soc,
            self.voc_v(soc),
            self.resistance_ohm(soc, power_w),
            power_w,
            self.capacity_as,
            self.sample_time_s,
        )

    def report(self) -> dict[str, Any]:
        """The coefficients and fit qualities (what ``hevmpc vehicle fit`` prints)."""
        return {
            "fuel_rate_gps": {"coefficients_a0_a5": list(self.fuel_coefficients)},
            "battery_power_w": {"coefficients_b0_b5": list(self.battery_power_coefficients)},
            "open_circuit_voltage_v": {"poly_high_first": list(self.voc_poly)},
            "resistance_discharge_ohm": {"poly_high_first": list(self.r_discharge_poly)},
            "resistance_charge_ohm": {"poly_high_first": list(self.r_charge_poly)},
            "quality": {k: asdict(v) for k, v in self.quality.items()},
        }


def _quadratic_design(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)


def fit_control_model(vehicle: Vehicle) -> ControlModel:
    """The control-oriented model of ``vehicle``, fitted by least squares to its maps (module docstring)."""
    engine, motor, battery = vehicle.engine, vehicle.motor, vehicle.battery
    settings = vehicle.params.control_model

    # engine: map points inside the full-load curve
    te, we = np.meshgrid(engine.source_torque_nm, engine.speed_radps, indexing="ij")
    inside = te <= engine.max_torque_at_speed_nm[None, :] + 1e-9
    design = _quadratic_design(te[inside], we[inside])
    fuel_data = engine.source_fuel_rate_gps[inside]
    a, *_ = np.linalg.lstsq(design, fuel_data, rcond=None)
    quality = {"fuel_rate_gps": FitQuality.of(design @ a, fuel_data, "g/s")}
    zero_fit = np.maximum(quadratic_poly(a, 0.0, engine.speed_radps), 0.0)
    quality["fuel_rate_gps_at_zero_torque"] = FitQuality.of(zero_fit, engine.fuel_rate_gps[0], "g/s")

    # motor: map points inside the motoring and generating limits
    wm, tm = np.meshgrid(motor.speed_radps, motor.torque_nm, indexing="ij")
    inside = (tm <= motor.max_motor_torque_at_speed_nm[:, None] + 1e-9) & (
        tm >= -motor.max_generator_torque_at_speed_nm[:, None] - 1e-9
    )
    design = _quadratic_design(tm[inside], wm[inside])
    power_data = motor.battery_power_w[inside]
    b, *_ = np.linalg.lstsq(design, power_data, rcond=None)
    quality["battery_power_w"] = FitQuality.of(design @ b, power_data, "W")

    soc = np.linspace(*settings.fit_soc_range, _DENSE_SOC_POINTS)
    polys = {}
    for key, table, degree in (
        ("open_circuit_voltage_v", battery.voc_v, settings.open_circuit_voltage_poly_degree),
        ("resistance_discharge_ohm", battery.r_discharge_ohm, settings.resistance_poly_degree),
        ("resistance_charge_ohm", battery.r_charge_ohm, settings.resistance_poly_degree),
    ):
        data = np.interp(soc, battery.soc, table)
        coefficients = np.polyfit(soc, data, degree)
        polys[key] = tuple(float(c) for c in coefficients)
        quality[key] = FitQuality.of(
            np.polyval(coefficients, soc), data, "V" if key.startswith("open") else "ohm"
        )

    return ControlModel(
        fuel_coefficients=tuple(float(c) for c in a),
        battery_power_coefficients=tuple(float(c) for c in b),
        voc_poly=polys["open_circuit_voltage_v"],
        r_discharge_poly=polys["resistance_discharge_ohm"],
        r_charge_poly=polys["resistance_charge_ohm"],
        capacity_as=battery.capacity_as,
        sample_time_s=vehicle.sample_time_s,
        soc_lower=battery.soc_lower,
        soc_upper=battery.soc_upper,
        power_limit_w=battery.power_limit_w,
        quality=quality,
    )
