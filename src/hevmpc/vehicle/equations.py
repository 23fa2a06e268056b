"""Powertrain equations, written once for NumPy arrays and CasADi symbols alike.

Every function here takes plain numbers, NumPy arrays or CasADi expressions and returns the same
kind; the back end is chosen from the arguments. No constant lives here: parameters come in as
arguments (see ``params.py`` and ``default_vehicle.toml``).
"""

from __future__ import annotations

import functools
import math
import sys
from types import SimpleNamespace
from typing import Any

import numpy as np

_NUMPY = SimpleNamespace(sqrt=np.sqrt, fmax=np.maximum, fmin=np.minimum, if_else=np.where, is_symbolic=False)
# plain floats: the simulator's per-step path, where NumPy's scalar overhead would dominate
_MATH = SimpleNamespace(
    sqrt=math.sqrt, fmax=max, fmin=min, if_else=lambda c, a, b: a if c else b, is_symbolic=False
)


@functools.cache
def _casadi() -> SimpleNamespace:
    import casadi as ca

    return SimpleNamespace(
        types=(ca.SX, ca.MX, ca.DM),
        sqrt=ca.sqrt,
        fmax=ca.fmax,
        fmin=ca.fmin,
        if_else=ca.if_else,
        is_symbolic=True,
    )


def backend(*args: Any) -> SimpleNamespace:
    """The operations that fit the arguments: CasADi if any is symbolic, math for plain floats,
    else NumPy. CasADi is imported only by who builds a symbol (``import hevmpc`` stays light):
    before that, no argument can be one."""
    if all(type(a) is float for a in args):
        return _MATH
    if "casadi" in sys.modules:
        ca = _casadi()
        if any(isinstance(a, ca.types) for a in args):
            return ca
    return _NUMPY


def quadratic_poly(c: Any, x: Any, y: Any) -> Any:
    """The paper's Eq. 2 form: c0 + c1 x + c2 y + c3 x^2 + c4 x y + c5 y^2."""
    return c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * x * y + c[5] * y * y


def poly1(coefficients: Any, x: Any) -> Any:
    """Polynomial in one variable, highest power first (NumPy ``polyfit`` order), by Horner."""
    result = coefficients[0] * (x * 0 + 1)
    for c in coefficients[1:]:
        result = result * x + c
    return result


def battery_current_a(voc_v: Any, r_ohm: Any, power_w: Any) -> Any:
    """Terminal current of an internal-resistance battery delivering ``power_w`` (paper Eq. 3).

    Positive current discharges. The square root's argument is floored at zero: a request beyond
    the pack's maximum power Vc^2 / 4R gives the current at that maximum.
    """
    ops = backend(voc_v, r_ohm, power_w)
    root = ops.sqrt(ops.fmax(voc_v * voc_v - 4.0 * r_ohm * power_w, 0.0))
    return (voc_v - root) / (2.0 * r_ohm)


def soc_next(soc: Any, voc_v: Any, r_ohm: Any, power_w: Any, capacity_as: float, dt_s: float) -> Any:
    """Paper Eq. 3, Euler step: SOC(k+1) = SOC(k) - I dt / C, I from the battery power.

    The paper writes the fraction with a plus sign; with discharge power positive, as here and in
    its Eq. 2, the SOC falls, so the sign is minus.
    """
    return soc - battery_current_a(voc_v, r_ohm, power_w) * dt_s / capacity_as


def battery_power_for_current(voc_v: Any, r_ohm: Any, current_a: Any) -> Any:
    """Terminal power for a given current, the inverse of ``battery_current_a``."""
    return voc_v * current_a - r_ohm * current_a * current_a


def road_load_force_n(
    speed_mps: Any,
    accel_mps2: Any,
    grade_rad: Any,
    *,
    mass_kg: float,
    rotating_mass_factor: float,
    drag_coefficient: float,
    frontal_area_m2: float,
    rolling_resistance_coefficient: float,
    air_density_kgpm3: float,
    gravity_mps2: float,
) -> Any:
    """Tractive force at the wheels: inertia, aerodynamic drag, rolling resistance and grade."""
    inertia = rotating_mass_factor * mass_kg * accel_mps2
    aero = 0.5 * air_density_kgpm3 * drag_coefficient * frontal_area_m2 * speed_mps * speed_mps
    rolling = rolling_resistance_coefficient * mass_kg * gravity_mps2 * np.cos(grade_rad)
    climbing = mass_kg * gravity_mps2 * np.sin(grade_rad)
    # rolling resistance acts only while the vehicle moves
    moving = np.asarray(speed_mps) > 0
    return inertia + aero + np.where(moving, rolling, 0.0) + climbing


def shaft_torque_nm(wheel_torque_nm: Any, overall_ratio: Any, efficiency: float) -> Any:
    """Torque at the engine/motor shaft that gives ``wheel_torque_nm`` at the wheels.

    Driveline losses act in the direction of the power flow: traction needs more shaft torque,
    braking returns less of the wheel torque to the shaft.
    """
    ops = backend(wheel_torque_nm)
    return ops.if_else(
        wheel_torque_nm >= 0,
        wheel_torque_nm / (overall_ratio * efficiency),
        wheel_torque_nm * efficiency / overall_ratio,
    )
