"""The C of the full-operation DNN-MPC that the PIL and the policy's in-process path share.

``FullNeuralPolicy``'s decision exists once as C: the static port ``pil_strategy_dnn_full.c``
with the plant's rules (``pil_full.c``) and the full rule, its fallback (``pil_rule_full.c``),
shipped as package data in ``hevmpc/pil/c/``, around generated constants. Two builds compile
those very files: the processor-in-the-loop (``hevmpc.pil``: ``c_dnn``, ``c_full``, ``c_rule``,
for the host and the Cortex-A9, behind the pipe protocol) and the policy's in-process C
(``hevmpc.policies.neural_full_compiled``, a CPython extension). This module generates what both
need and sits below both layers (policies may not import ``hevmpc.pil``):

- the observation's layout (``SCALARS``, then each ``PREVIEW_FIELDS`` over the horizon:
  ``pil_obs``, which the ports read by offset) and the decision's codes (``ENGINE_NAMES``,
  ``SOURCES``), which ``hevmpc.pil.protocol`` re-exports;
- the literals (``c_double``, ``c_array``: every constant reads back as the very double the
  Python policy uses) and the static files (``static_source``);
- the generated headers: the plant's (``pil_full_data.h``), the full rule's
  (``pil_rule_full_data.h``) and the policy's (``pil_dnn_full_data.h``, and the paper DNN's
  distance guard in the same form), and the file set of the full DNN (``dnn_full_sources``:
  everything but ``pil_protocol.h``, which each build writes for its own end).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from importlib import resources
from typing import TYPE_CHECKING

import numpy as np

from hevmpc.policies.base import PREVIEW_FIELDS
from hevmpc.policies.features import FeatureExtractor
from hevmpc.policies.network_c import FULL_MODE, FULL_SPLIT, FULL_SPLIT_U
from hevmpc.policies.network_c import header_text as network_header_text
from hevmpc.policies.network_c import source_text as network_source_text
from hevmpc.policies.rule import FULL_ENGINE_TORQUE_POINTS, RulePolicy
from hevmpc.vehicle.plant import TIME_TOLERANCE_S, Plant
from hevmpc.vehicle.vehicle import KPH_TO_MPS, Vehicle

if TYPE_CHECKING:
    from hevmpc.policies.neural import NeuralPolicy
    from hevmpc.policies.neural_full import FullNeuralPolicy

SCALARS: tuple[str, ...] = (
    "step",
    "soc",
    "speed_mps",
    "accel_mps2",
    "demand_torque_nm",
    "motor_speed_radps",
    "engine_speed_radps",
    "engine_max_torque_nm",
    "motor_max_torque_nm",
    "moving",
    "engine_on_time_s",
)
"""``Observation`` attributes, in message order (``moving`` as 0.0 or 1.0)."""


ENGINE_NAMES = ("plant", "on", "off")
"""The decision's engine codes as C names (``PIL_ENGINE_PLANT``, ...): 0 as the operation implies
(every paper controller), 1 on, 2 off (full operation)."""

SOURCES: dict[str, tuple[str, ...]] = {
    "rule": ("rule", "idle"),
    "dnn": ("network", "rule", "idle"),
    "nmpc": ("nmpc", "shifted-plan", "rule", "standstill"),
}
"""What decided a step, by the decision's ``source`` code (``PIL_SOURCE_*``; the NMPC's
``standstill``, the engine off without a solve, in full operation only)."""

C_PACKAGE = "hevmpc"
C_DIRECTORY = ("pil", "c")
"""Where the static C lives: ``hevmpc/pil/c/`` (package data, read as files: no import)."""

FULL_HEADER = "pil_full.h"
FULL_DATA = "pil_full_data.h"
FULL_SOURCE = "pil_full.c"
MAX_POINTS = 128
"""``PIL_FULL_MAX_POINTS`` in ``pil_full.h``: the largest engine-torque grid a port may ask for."""
RULE_FULL_HEADER = "pil_rule_full.h"
RULE_FULL_DATA = "pil_rule_full_data.h"
RULE_FULL_SOURCE = "pil_rule_full.c"
CONTROLLER_HEADER = "pil_controller.h"
DNN_FULL_DATA = "pil_dnn_full_data.h"
DNN_FULL_SOURCE = "pil_strategy_dnn_full.c"
DNN_FULL_STATE_DOUBLES = 1
"""The full port's state: the idling of the current braking phase, s."""


def preview_offset(field: str, index: int, horizon: int) -> int:
    """Position of preview element ``index`` of ``field`` in the observation."""
    return len(SCALARS) + PREVIEW_FIELDS.index(field) * horizon + index


def static_source(name: str) -> str:
    """The text of the static C file ``name`` (``pil_main.c``, ...)."""
    return resources.files(C_PACKAGE).joinpath(*C_DIRECTORY, name).read_text(encoding="utf-8")


def c_double(value: float, *, infinity: bool = False) -> str:
    """A C double literal that reads back as exactly ``value``; an infinity as ``INFINITY``
    (math.h) if ``infinity``, else an error, as is NaN."""
    value = float(value)
    if infinity and math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    text = format(value, ".17g")
    if text in ("inf", "-inf", "nan"):
        raise ValueError(f"not a finite number: {value}")
    return text if any(c in text for c in ".e") else text + ".0"


def c_array(name: str, values: Iterable[float], *, infinity: bool = False) -> str:
    """``static const double name[n] = {...};``, four values a line."""
    items = [c_double(v, infinity=infinity) for v in values]
    rows = [", ".join(items[i : i + 4]) for i in range(0, len(items), 4)]
    body = ",\n    ".join(rows)
    return f"static const double {name}[{len(items)}] = {{\n    {body}\n}};\n"


# -- the plant's rules and the full rule -------------------------------------------------------------


def full_data_text(vehicle: Vehicle) -> str:
    """``pil_full_data.h``: the motor and engine maps, the battery tables and the plant's
    constants of ``vehicle``."""
    plant = Plant(vehicle)
    motor, battery, engine = vehicle.motor, vehicle.battery, vehicle.engine
    return f"""/* pil_full_data.h: the plant of full-hybrid operation ({vehicle.params.name}).
 * Generated by hevmpc.pil; do not edit. */
#ifndef PIL_FULL_DATA_H
#define PIL_FULL_DATA_H

#define PIL_FULL_MOTOR_SPEEDS {motor.speed_radps.size}
#define PIL_FULL_MOTOR_TORQUES {motor.torque_nm.size}
#define PIL_FULL_ENGINE_TORQUES {engine.torque_nm.size}
#define PIL_FULL_ENGINE_SPEEDS {engine.speed_radps.size}
#define PIL_FULL_SOC_POINTS {battery.soc.size}
#define PIL_FULL_CAPACITY_AS {c_double(plant.capacity_as)}
#define PIL_FULL_SAMPLE_TIME_S {c_double(plant.dt_s)}
#define PIL_FULL_SOC_LOWER {c_double(plant.soc_lower)}
#define PIL_FULL_SOC_UPPER {c_double(plant.soc_upper)}
#define PIL_FULL_POWER_LIMIT_W {c_double(plant.power_limit_w)}
#define PIL_FULL_ACCESSORY_W {c_double(plant.accessory_w)}
#define PIL_FULL_MIN_ENGINE_ON_S {c_double(plant.min_on_s)}
#define PIL_FULL_TIME_TOLERANCE_S {c_double(TIME_TOLERANCE_S)}

{c_array("pil_full_motor_speed_radps", motor.speed_radps)}
{c_array("pil_full_motor_torque_nm", motor.torque_nm)}
/* electrical input power on (speed, torque), row-major by speed */
{c_array("pil_full_motor_power_w", motor.battery_power_w.ravel())}
/* fuel rate in g/s on (torque, speed), row-major by torque (the zero-torque row first) */
{c_array("pil_full_engine_torque_nm", engine.torque_nm)}
{c_array("pil_full_engine_speed_radps", engine.speed_radps)}
{c_array("pil_full_engine_fuel_rate_gps", engine.fuel_rate_gps.ravel())}
{c_array("pil_full_soc", battery.soc)}
{c_array("pil_full_voc_v", battery.voc_v)}
{c_array("pil_full_r_discharge_ohm", battery.r_discharge_ohm)}
{c_array("pil_full_r_charge_ohm", battery.r_charge_ohm)}
#endif /* PIL_FULL_DATA_H */
"""


def full_files(vehicle: Vehicle) -> dict[str, str]:
    """The C files of the plant's full-operation rules for ``vehicle``."""
    return {
        FULL_HEADER: static_source(FULL_HEADER),
        FULL_DATA: full_data_text(vehicle),
        FULL_SOURCE: static_source(FULL_SOURCE),
    }


def rule_full_data_text(rule: RulePolicy) -> str:
    """``pil_rule_full_data.h``: the ``[rule.full]`` calibration of ``rule`` and its torque grid."""
    f = rule.settings.full
    points = FULL_ENGINE_TORQUE_POINTS
    if points > MAX_POINTS:
        raise ValueError(f"{points} engine torques: the C port takes at most {MAX_POINTS}")
    return f"""/* pil_rule_full_data.h: calibration of the full-operation rule (default_strategies.toml
 * [rule.full]). Generated by hevmpc.pil; do not edit. */
#ifndef PIL_RULE_FULL_DATA_H
#define PIL_RULE_FULL_DATA_H

#define PIL_RULE_FULL_SOC_LOW {c_double(f.soc_low)}
#define PIL_RULE_FULL_SOC_HIGH {c_double(f.soc_high)}
/* {f.electric_launch_speed_kph:g} and {f.engine_on_speed_kph:g} km/h */
#define PIL_RULE_FULL_LAUNCH_MPS {c_double(f.electric_launch_speed_kph * KPH_TO_MPS)}
#define PIL_RULE_FULL_ENGINE_ON_MPS {c_double(f.engine_on_speed_kph * KPH_TO_MPS)}
#define PIL_RULE_FULL_ENGINE_OFF_TORQUE_FRACTION {c_double(f.engine_off_torque_fraction)}
#define PIL_RULE_FULL_MIN_TORQUE_FRACTION {c_double(f.min_torque_fraction)}
#define PIL_RULE_FULL_CHARGE_TORQUE_NM {c_double(f.charge_torque_nm)}
#define PIL_RULE_FULL_POINTS {points}

/* the engine-on torques are te_lo + (te_hi - te_lo) * unit (FullCandidates) */
{c_array("pil_rule_full_unit", np.linspace(0.0, 1.0, points))}
#endif /* PIL_RULE_FULL_DATA_H */
"""


def rule_full_files(rule: RulePolicy) -> dict[str, str]:
    """The full-operation rule's C files (the plant's rules included), shared by its users."""
    return {
        **full_files(rule.vehicle),
        RULE_FULL_HEADER: static_source(RULE_FULL_HEADER),
        RULE_FULL_DATA: rule_full_data_text(rule),
        RULE_FULL_SOURCE: static_source(RULE_FULL_SOURCE),
    }


# -- the DNN-MPC's constants --------------------------------------------------------------------------


def feature_offsets(policy: NeuralPolicy | FeatureExtractor, horizon: int) -> list[int]:
    """Each feature's position in the observation (``pil_obs`` read as doubles)."""
    extractor = policy if isinstance(policy, FeatureExtractor) else policy.features
    offsets = []
    for source in extractor.sources:
        if source.index is None:
            offsets.append(SCALARS.index(source.field))
        else:
            offsets.append(preview_offset(source.field, source.index, horizon))
    return offsets


def distance_text(policy: NeuralPolicy) -> str:
    """The distance guard's defines and matrix (``PIL_DNN_DISTANCE_GUARD`` 0 without one)."""
    guard = policy.distance_guard
    if guard is None:
        return "#define PIL_DNN_DISTANCE_GUARD 0\n"
    matrix, threshold = guard
    return (
        "#define PIL_DNN_DISTANCE_GUARD 1\n"
        f"#define PIL_DNN_DISTANCE_THRESHOLD {c_double(threshold)}\n"
        "/* [A | a] row by row: the squared Mahalanobis distance is |A x + a|^2 */\n"
        + c_array("pil_dnn_distance", matrix.ravel())
    )


def dnn_full_data_text(policy: FullNeuralPolicy, horizon: int) -> str:
    """``pil_dnn_full_data.h``: both networks' feature offsets, input bounds and engine-time
    clamps, the split's distance guard, the mode's thresholds and SOC gain, the break-even idle,
    the torque grid."""
    from hevmpc.policies.neural_full import ENGINE_TORQUE_POINTS

    split = policy.split
    offsets = feature_offsets(split, horizon)
    mode_offsets = feature_offsets(FeatureExtractor(policy.mode.features), horizon)
    lo, hi = split.input_bounds
    mode_lo, mode_hi = policy.mode_input_bounds
    clamps = policy.engine_time_clamps
    soc_index, soc_reference, soc_scale = policy.mode_soc_feedback
    if ENGINE_TORQUE_POINTS > MAX_POINTS:
        raise ValueError(f"{ENGINE_TORQUE_POINTS} engine torques: the C port takes at most {MAX_POINTS}")

    def clamp(prefix: str, role: str) -> str:
        index, low, high = clamps[role]
        return (
            f"#define {prefix}_TIME_INDEX {index}\n"
            f"#define {prefix}_TIME_LOW {c_double(low)}\n"
            f"#define {prefix}_TIME_HIGH {c_double(high)}"
        )

    names = "\n".join(f" *   x[{i:2d}] = {name}" for i, name in enumerate(split.features.names))
    mode_names = "\n".join(f" *   xm[{i:2d}] = {name}" for i, name in enumerate(policy.mode.features))
    return f"""/* pil_dnn_full_data.h: the full-operation DNN-MPC policy's constants. Generated by hevmpc.pil;
 * do not edit. Split-network features, read from the observation at pil_dnn_feature_offset:
{names}
 * Mode-network features, at pil_dnn_mode_feature_offset:
{mode_names}
 */
#ifndef PIL_DNN_FULL_DATA_H
#define PIL_DNN_FULL_DATA_H

#define PIL_DNN_N_FEATURES {len(offsets)}
#define PIL_DNN_MODE_N_FEATURES {len(mode_offsets)}
{clamp("PIL_DNN", "split")}
{clamp("PIL_DNN_MODE", "mode")}
#define PIL_DNN_FULL_START_AT {c_double(policy.start_at, infinity=True)}
#define PIL_DNN_FULL_STOP_BELOW {c_double(policy.stop_below, infinity=True)}
#define PIL_DNN_FULL_BREAK_EVEN_S {c_double(policy.break_even_idle_s)}
#define PIL_DNN_FULL_TIME_TOLERANCE_S {c_double(TIME_TOLERANCE_S)}
#define PIL_DNN_FULL_SAMPLE_TIME_S {c_double(policy.vehicle.sample_time_s)}
#define PIL_DNN_FULL_TORQUE_TARGET {int(policy.split_on_engine_torque)}
#define PIL_DNN_FULL_POINTS {ENGINE_TORQUE_POINTS}
/* the mode network reads its SOC as REFERENCE + SCALE x (SOC - REFERENCE) (index -1: as it is) */
#define PIL_DNN_MODE_SOC_INDEX {soc_index}
#define PIL_DNN_MODE_SOC_REFERENCE {c_double(soc_reference)}
#define PIL_DNN_MODE_SOC_SCALE {c_double(soc_scale)}

static const int pil_dnn_feature_offset[{len(offsets)}] = {{{", ".join(map(str, offsets))}}};
static const int pil_dnn_mode_feature_offset[{len(mode_offsets)}] = {{{", ".join(map(str, mode_offsets))}}};
{c_array("pil_dnn_lower", lo)}
{c_array("pil_dnn_upper", hi)}
{c_array("pil_dnn_mode_lower", mode_lo)}
{c_array("pil_dnn_mode_upper", mode_hi)}
/* the engine-on torques are te_lo + (te_hi - te_lo) * unit (FullCandidates) */
{c_array("pil_dnn_full_unit", np.linspace(0.0, 1.0, ENGINE_TORQUE_POINTS))}
{distance_text(split)}#endif /* PIL_DNN_FULL_DATA_H */
"""


def network_origin(policy: NeuralPolicy) -> str:
    """The policy folder and its training data's hash, as the generated networks name them."""
    data = policy.network.info.get("training_data", {})
    data_hash = data.get("hash") if isinstance(data, dict) else None
    return f"{policy.policy_dir.resolve().name} (training data {data_hash})".replace("*/", "* /")


def dnn_full_sources(policy: FullNeuralPolicy, horizon: int) -> dict[str, str]:
    """The full-operation DNN-MPC's C files but ``pil_protocol.h`` and the harness: the full
    rule's (its fallback, the plant's rules with it), both networks, its constants, the port."""
    split, mode = policy.split.network, policy.mode
    split_c = FULL_SPLIT if policy.split_on_engine_torque else FULL_SPLIT_U
    origin = network_origin(policy.split)
    return {
        **rule_full_files(RulePolicy(policy.vehicle)),
        split_c.header: network_header_text(split, origin, split_c),
        split_c.source: network_source_text(split, origin, split_c),
        FULL_MODE.header: network_header_text(mode, origin, FULL_MODE),
        FULL_MODE.source: network_source_text(mode, origin, FULL_MODE),
        DNN_FULL_DATA: dnn_full_data_text(policy, horizon),
        DNN_FULL_SOURCE: static_source(DNN_FULL_SOURCE),
    }
