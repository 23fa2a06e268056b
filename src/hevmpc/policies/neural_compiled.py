"""DNN-MPC's per-step path as C, compiled once with the host's compiler and called in-process.

``NeuralPolicy(backend="c")`` (``"auto"``: when a compiler is present) decides with one call into
a CPython extension generated here per policy: from the ``Observation`` object itself it reads the
scalars and the preview rows it needs (attributes and the buffer protocol, as the NumPy path's
``FeatureExtractor`` does), applies the box guard and, with the Mahalanobis detector, the
distance guard, evaluates the exported network (``hevmpc.policies.network_c``, the code of
``hevmpc export --format c``) and the safety layer, and returns the ``Decision`` (made in C as
the frozen dataclass's ``__init__`` makes it, field by field). A step the guards refuse comes
back as its cause; the rule decides it in Python, and this module's ``safe_split`` clamps it.

The C is the NumPy policy's arithmetic operation by operation (the safety layer as in the PIL's
port, ``hevmpc/pil/c/pil_strategy_dnn.c``), so the decisions agree to rounding: the network's
last few ulp (the export evaluates the unfolded form in four partial sums a row, and here its
``tanh`` is bound to one by ``exp``, twice as fast as glibc's, a few ulp from it) and, through
them, the safety layer's bisection (1e-12); ``tests/unit/test_neural_compiled.py`` checks 1e-12
on random and real observations, out-of-range, clamped and NaN ones included.

Build and cache are the compiled NMPC's (``hevmpc.policies.nmpc_compiled``: ``build_library``,
``library_key``, the same flags): ``$HEVMPC_CACHE_DIR/dnn-c/<sha256>.so``, keyed by the generated
source, which names this interpreter's version, ABI and ``Python.h``. It needs the interpreter's
C headers besides the compiler; without either, ``load_compiled`` says why and returns None.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import subprocess
import sys
import sysconfig
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from hevmpc.policies.base import Decision
from hevmpc.policies.features import FeatureExtractor
from hevmpc.policies.network import Network
from hevmpc.policies.network_c import header_text, source_text

if TYPE_CHECKING:
    from hevmpc.policies.neural import SafetyLimits
    from hevmpc.vehicle.control_model import ControlModel

CACHE_SUBDIR = "dnn-c"
MODULE_PREFIX = "_hevmpc_dnn_"
SAFETY_SCALARS = (
    "soc",
    "demand_torque_nm",
    "motor_speed_radps",
    "engine_max_torque_nm",
    "motor_max_torque_nm",
)
"""``Observation`` attributes the safety layer reads; the C reads these, then the features' own
scalars, then the preview fields they name (any attribute or field ``hevmpc.policies.features``
knows: the names are the C's table, not a fixed list)."""
IDLE, BOX, DISTANCE = 0, 1, 2
"""What ``decide`` returns instead of a split: braking or standstill (engine only, no network),
or the guard that refused the step (the rule decides it)."""


def _number(value: float) -> str:
    text = format(float(value), ".17g")
    if text in ("inf", "-inf", "nan"):
        raise ValueError(f"not a finite number: {value}")
    return text if any(c in text for c in ".e") else text + ".0"


def _array(c_type: str, name: str, values: Any) -> str:
    items = [_number(v) if c_type == "double" else str(int(v)) for v in values] or ["0"]
    rows = [", ".join(items[i : i + 4]) for i in range(0, len(items), 4)]
    return f"static const {c_type} {name}[{len(items)}] = {{\n    " + ",\n    ".join(rows) + "\n};\n"


def python_header() -> Path:
    """This interpreter's ``Python.h`` (it may not be installed: a build then fails)."""
    return Path(sysconfig.get_paths()["include"]) / "Python.h"


@dataclass(frozen=True)
class CompiledGuards:
    """What the C needs besides the network: the features, the guards and the safety layer."""

    features: FeatureExtractor
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    distance: np.ndarray | None
    """[A | a] of the squared distance |A x + a|^2, or None (the box alone)."""
    distance_threshold: float
    limits: SafetyLimits
    model: ControlModel


DECISION_C = r"""/* set by decisions(): the Decision type, its slots' descriptors and a template's values (u's
 * replaced); while unset, decide returns the split as a float */
#define MAX_SLOTS 8
static PyTypeObject *decision_type;
static PyObject *decision_slots[MAX_SLOTS];
static PyObject *decision_values[MAX_SLOTS];
static Py_ssize_t decision_n_slots, decision_u_slot;

/* The Decision of split u: the template's values but u, set slot by slot as the frozen
 * dataclass's own __init__ does (object.__setattr__), without its Python frame. */
static PyObject *new_decision(double u)
{
    PyObject *decision, *value;
    Py_ssize_t i;
    value = PyFloat_FromDouble(u);
    if (value == NULL || decision_type == NULL) return value;
    decision = decision_type->tp_alloc(decision_type, 0);
    if (decision == NULL) goto fail;
    for (i = 0; i < decision_n_slots; ++i) {
        PyObject *slot = decision_slots[i];
        PyObject *field = i == decision_u_slot ? value : decision_values[i];
        if (Py_TYPE(slot)->tp_descr_set(slot, decision, field) != 0) {
            Py_DECREF(decision);
            goto fail;
        }
    }
    Py_DECREF(value);
    return decision;
fail:
    Py_DECREF(value);
    return NULL;
}

/* decisions(type, slots, values, u_slot): decide returns instances of type from now on */
static PyObject *step_decisions(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_ssize_t i, n;
    (void)self;
    if (nargs != 4 || !PyType_Check(args[0]) || !PyTuple_Check(args[1]) || !PyTuple_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError, "decisions(type, slots, values, u_slot)");
        return NULL;
    }
    n = PyTuple_GET_SIZE(args[1]);
    if (n > MAX_SLOTS || PyTuple_GET_SIZE(args[2]) != n) {
        PyErr_SetString(PyExc_ValueError, "decisions: one value per slot, at most 8");
        return NULL;
    }
    for (i = 0; i < n; ++i) {
        if (Py_TYPE(PyTuple_GET_ITEM(args[1], i))->tp_descr_set == NULL) {
            PyErr_SetString(PyExc_TypeError, "decisions: a slot is not a settable descriptor");
            return NULL;
        }
    }
    decision_u_slot = PyLong_AsSsize_t(args[3]);
    if (decision_u_slot == -1 && PyErr_Occurred()) return NULL;
    for (i = 0; i < n; ++i) {
        Py_XSETREF(decision_slots[i], Py_NewRef(PyTuple_GET_ITEM(args[1], i)));
        Py_XSETREF(decision_values[i], Py_NewRef(PyTuple_GET_ITEM(args[2], i)));
    }
    decision_n_slots = n;
    Py_XSETREF(decision_type, (PyTypeObject *)Py_NewRef(args[0]));
    Py_RETURN_NONE;
}
"""
"""The C that makes ``Decision`` objects in an extension (``decisions(type, slots, values,
u_slot)`` hands it the type, its slots' descriptors and a template's values; ``new_decision(u)``
then makes one with u replaced), shared by the compiled DNN-MPC steps."""


def generate_source(network: Network, guards: CompiledGuards, module_name: str) -> str:
    """The extension module's C: the network, the guards, the safety layer and the entry points."""
    sources = guards.features.sources
    scalars = tuple(dict.fromkeys([*SAFETY_SCALARS, *(s.field for s in sources if s.index is None)]))
    fields = tuple(dict.fromkeys(s.field for s in sources if s.index is not None))
    kinds = [0 if src.index is None else 1 for src in sources]
    slots = [scalars.index(src.field) if src.index is None else fields.index(src.field) for src in sources]
    indices = [src.index or 0 for src in sources]
    limits, model = guards.limits, guards.model
    if guards.distance is None:
        distance = "#define DISTANCE_GUARD 0\n#define DISTANCE_THRESHOLD 0.0\n" + _array(
            "double", "distance_matrix", [0.0]
        )
    else:
        distance = (
            f"#define DISTANCE_GUARD 1\n#define DISTANCE_THRESHOLD {_number(guards.distance_threshold)}\n"
            + _array("double", "distance_matrix", guards.distance.ravel())
        )
    network_code = source_text(network, module_name).replace('#include "hevmpc_policy.h"\n', "")
    names = "\n".join(f" *   x[{i:2d}] = {name}" for i, name in enumerate(guards.features.names))
    return _TEMPLATE.format(
        module=module_name,
        decision_code=DECISION_C,
        python_h=str(python_header()),
        python=f"{sys.version.split()[0]} {sysconfig.get_config_var('SOABI')}",
        idle=IDLE,
        box=BOX,
        distance_code=DISTANCE,
        names=names,
        network_header=header_text(network, module_name),
        network_code=network_code,
        n_features=len(sources),
        n_scalars=len(scalars),
        n_fields=len(fields),
        scalar_names=", ".join(f'"{name}"' for name in scalars),
        field_names="".join(f'"{name}", ' for name in fields) + "NULL",
        feature_kind=_array("int", "feature_kind", kinds),
        feature_slot=_array("int", "feature_slot", slots),
        feature_index=_array("int", "feature_index", indices),
        lower=_array("double", "lower", guards.lower),
        upper=_array("double", "upper", guards.upper),
        distance=distance,
        b=_array("double", "battery_b", limits.battery_power_coefficients),
        voc=_array("double", "voc_poly", model.voc_poly),
        r_discharge=_array("double", "r_discharge_poly", model.r_discharge_poly),
        r_charge=_array("double", "r_charge_poly", model.r_charge_poly),
        n_voc=len(model.voc_poly),
        n_r_discharge=len(model.r_discharge_poly),
        n_r_charge=len(model.r_charge_poly),
        power_limit=_number(limits.power_limit_w),
        soc_lower=_number(limits.soc_lower),
        soc_upper=_number(limits.soc_upper),
        soc_safe_lower=_number(limits.soc_safe_lower),
        soc_safe_upper=_number(limits.soc_safe_upper),
        capacity=_number(model.capacity_as),
        sample_time=_number(model.sample_time_s),
        bisection_steps=limits.bisection_steps,
        bisection_gap=_number(limits.bisection_gap),
        s_soc=scalars.index("soc"),
        s_td=scalars.index("demand_torque_nm"),
        s_wm=scalars.index("motor_speed_radps"),
        s_te=scalars.index("engine_max_torque_nm"),
        s_tm=scalars.index("motor_max_torque_nm"),
    )


@dataclass(frozen=True)
class CompiledStep:
    """The loaded extension: ``decide(obs, counts)`` and ``safe_split(u, obs, counts)``; ``counts``
    is a bytearray of one int64 (the safety layer's projections), the caller's own. ``decide``
    returns a ``Decision`` when the split is the network's (a float if ``Decision`` cannot be
    made in C: ``decisions_in_c``), else ``IDLE``, ``BOX`` or ``DISTANCE``."""

    decide: Callable[[Any, bytearray], Decision | float | int]
    safe_split: Callable[[float, Any, bytearray], float]
    path: Path
    origin: str
    """``cache:PATH`` or ``built:PATH``."""
    decisions_in_c: bool
    """Whether ``decide`` makes the ``Decision`` itself (``Decision`` is a slotted dataclass without
    ``__post_init__``: its ``__init__`` only sets the fields, which the C does, 0.4 us less)."""


def _decisions_in_c(module: ModuleType, template: Decision | None = None) -> bool:
    """Hand the extension ``Decision``'s slots and ``template``'s values (default ``Decision(0.0)``;
    its u is replaced), if it can make them (``DECISION_C``)."""
    slots = getattr(Decision, "__slots__", None)
    if not slots or hasattr(Decision, "__post_init__") or "u" not in slots:
        return False
    template = Decision(0.0) if template is None else template
    descriptors = tuple(Decision.__dict__[name] for name in slots)
    module.decisions(Decision, descriptors, tuple(getattr(template, n) for n in slots), slots.index("u"))
    return True


def _load_module(name: str, path: Path) -> ModuleType:
    loaded = sys.modules.get(name)
    if loaded is not None:
        return loaded
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
    if spec is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    sys.modules[name] = module
    return module


def load_compiled(network: Network, guards: CompiledGuards) -> tuple[CompiledStep | None, str]:
    """The compiled step of this network and these guards, or None and why not (no compiler, no
    ``Python.h``, a failed build or load)."""
    # the compiled NMPC's helpers (they import CasADi: loaded only when a C path is wanted)
    from hevmpc.policies.nmpc_compiled import CompileError, build_library, cache_dir, library_key

    try:
        if not python_header().is_file():
            raise CompileError(f"no Python.h for this interpreter ({python_header()})")
        # the key of a source that names its module is a fixed point: name it by the key of the
        # source with a placeholder
        key = library_key(generate_source(network, guards, MODULE_PREFIX + "X" * 16))[:16]
        name = MODULE_PREFIX + key
        source = generate_source(network, guards, name)
        folder = cache_dir().parent / CACHE_SUBDIR
        cached = (folder / f"{library_key(source)}.so").is_file()
        path = build_library(source, folder=folder)
        module = _load_module(name, path)
        origin = f"{'cache' if cached else 'built'}:{path}"
        in_c = _decisions_in_c(module)
        return CompiledStep(module.decide, module.safe_split, path, origin, in_c), origin
    except (CompileError, OSError, ImportError, subprocess.SubprocessError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return None, f"{type(exc).__name__}: {first}"


_TEMPLATE = r"""/* {module}: hevmpc's DNN-MPC step (hevmpc.policies.neural_compiled); generated, do not edit.
 * Python {python}
 * Features, read from the observation:
{names}
 */
#define PY_SSIZE_T_CLEAN
#include "{python_h}"
#include <math.h>
#include <string.h>

#pragma GCC visibility push(hidden)
/* tanh by exp, which glibc computes in about half the time of its tanh (a few ulp from it, 2e-16
 * at most measured on [-3, 3]; NaN stays NaN); expm1 near 0, where 1 - 2 / (e + 1) would cancel */
static double hevmpc_tanh(double x)
{{
    double a = fabs(x), t;
    if (a >= 22.0) {{
        t = 1.0;
    }} else if (a >= 0.5) {{
        t = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    }} else {{
        double e = expm1(2.0 * a);
        t = e / (e + 2.0);
    }}
    return copysign(t, x);
}}
#define tanh(x) hevmpc_tanh(x)
{network_header}
{network_code}
#pragma GCC visibility pop

#define N_FEATURES {n_features}
#define N_SCALARS {n_scalars}
#define N_FIELDS {n_fields}
#define S_SOC {s_soc}
#define S_TD {s_td}
#define S_WM {s_wm}
#define S_TE {s_te}
#define S_TM {s_tm}
#define POWER_LIMIT_W {power_limit}
#define SOC_LOWER {soc_lower}
#define SOC_UPPER {soc_upper}
#define SOC_SAFE_LOWER {soc_safe_lower}
#define SOC_SAFE_UPPER {soc_safe_upper}
#define CAPACITY_AS {capacity}
#define SAMPLE_TIME_S {sample_time}
#define BISECTION_STEPS {bisection_steps}
#define BISECTION_GAP {bisection_gap}
#define N_VOC {n_voc}
#define N_R_DISCHARGE {n_r_discharge}
#define N_R_CHARGE {n_r_charge}

/* the observation's scalars, the preview's fields (NULL-terminated: there may be none) */
static const char *scalar_names[N_SCALARS] = {{{scalar_names}}};
static const char *field_names[N_FIELDS + 1] = {{{field_names}}};
/* per feature: 0 a scalar, 1 a preview field; which one; the preview element */
{feature_kind}{feature_slot}{feature_index}
/* the widened training ranges (NeuralPolicy.input_bounds) */
{lower}{upper}
{distance}
/* battery power b0..b5 of Pb(Tm, wm) in W (paper Eq. 2b); Vc, R_discharge, R_charge (SOC) */
{b}{voc}{r_discharge}{r_charge}
static PyObject *scalar_keys[N_SCALARS];
static PyObject *field_keys[N_FIELDS + 1];
static PyObject *key_moving;
static PyObject *key_preview;

{decision_code}
static double py_max(double a, double b) {{ return b > a ? b : a; }}
static double py_min(double a, double b) {{ return b < a ? b : a; }}

/* hevmpc.vehicle.equations.poly1: Horner, highest power first */
static double poly1(const double *c, int n, double x)
{{
    double r = c[0];
    int i;
    for (i = 1; i < n; ++i) r = r * x + c[i];
    return r;
}}

/* ControlModel.soc_next: paper Eq. 3 on the fitted Vc and R */
static double soc_next(double soc, double power_w)
{{
    double voc = poly1(voc_poly, N_VOC, soc);
    double r = power_w > 0 ? poly1(r_discharge_poly, N_R_DISCHARGE, soc)
                           : poly1(r_charge_poly, N_R_CHARGE, soc);
    double root = sqrt(py_max(voc * voc - 4.0 * r * power_w, 0.0));
    double current = (voc - root) / (2.0 * r);
    return soc - current * SAMPLE_TIME_S / CAPACITY_AS;
}}

/* NeuralPolicy._battery_violation: +1 raise u, -1 lower u, 0 admissible */
static int battery_violation(double u, double soc, double td, double wm)
{{
    const double *b = battery_b;
    double tm = (1.0 - u) * td;
    double pb = b[0] + b[1] * tm + b[2] * wm + b[3] * tm * tm + b[4] * tm * wm + b[5] * wm * wm;
    double next;
    if (pb > POWER_LIMIT_W) return 1;
    if (pb < -POWER_LIMIT_W) return -1;
    if (SOC_SAFE_LOWER < soc && soc < SOC_SAFE_UPPER) return 0;
    next = soc_next(soc, pb);
    if (next < SOC_LOWER) return 1;
    if (next > SOC_UPPER) return -1;
    return 0;
}}

/* NeuralPolicy.safe_split, for a moving step with positive demand; counts a projection */
static double safe_split(double u, const double *s, long long *projections)
{{
    double td = s[S_TD], soc = s[S_SOC], wm = s[S_WM], u_hi, u_lo, bound, bad, good;
    int direction, i;
    if (u != u) u = 1.0;
    u_hi = py_min(1.0, s[S_TE] / td);
    u_lo = py_max(0.0, 1.0 - s[S_TM] / td);
    if (u_lo > u_hi) u_lo = u_hi;
    u = py_min(py_max(u, u_lo), u_hi);
    direction = battery_violation(u, soc, td, wm);
    if (direction == 0) return u;
    *projections += 1;
    bound = direction > 0 ? u_hi : u_lo;
    if (battery_violation(bound, soc, td, wm) != 0) return bound;
    bad = u;
    good = bound;
    for (i = 0; i < BISECTION_STEPS; ++i) {{
        double mid = 0.5 * (bad + good);
        if (battery_violation(mid, soc, td, wm) == 0) good = mid;
        else bad = mid;
        if (fabs(good - bad) < BISECTION_GAP) break;
    }}
    return good;
}}

/* the scalars, 0 if braking or at standstill (NeuralPolicy.decide's first test), 1 if a decision
 * is needed, -1 on an error */
static int read_scalars(PyObject *obs, double *s)
{{
    PyObject *value;
    int i, moving;
    value = PyObject_GetAttr(obs, key_moving);
    if (value == NULL) return -1;
    moving = PyObject_IsTrue(value);
    Py_DECREF(value);
    if (moving <= 0) return moving;
    for (i = -1; i < N_SCALARS; ++i) {{
        int k = i < 0 ? S_TD : i; /* the demand first */
        if (k == S_TD && i >= 0) continue;
        value = PyObject_GetAttr(obs, scalar_keys[k]);
        if (value == NULL) return -1;
        s[k] = PyFloat_AsDouble(value);
        Py_DECREF(value);
        if (s[k] == -1.0 && PyErr_Occurred()) return -1;
        if (k == S_TD && s[k] <= 0.0) return 0;
    }}
    return 1;
}}

/* FeatureExtractor: x in policy.json's order from the scalars and the preview's rows */
static int read_features(PyObject *obs, const double *s, double *x)
{{
    PyObject *preview, *row;
    Py_buffer view;
    int f, i;
    for (i = 0; i < N_FEATURES; ++i)
        if (feature_kind[i] == 0) x[i] = s[feature_slot[i]];
    preview = NULL;
    for (f = 0; f < N_FIELDS; ++f) {{
        if (preview == NULL) {{
            preview = PyObject_GetAttr(obs, key_preview);
            if (preview == NULL) return -1;
        }}
        row = PyObject_GetAttr(preview, field_keys[f]);
        if (row == NULL) goto fail;
        if (PyObject_GetBuffer(row, &view, PyBUF_STRIDES | PyBUF_FORMAT) != 0) {{
            Py_DECREF(row);
            goto fail;
        }}
        if (view.ndim != 1 || view.itemsize != 8 || view.format == NULL || strcmp(view.format, "d") != 0) {{
            PyErr_Format(PyExc_TypeError, "preview %s: expected a 1-D float64 array", field_names[f]);
            PyBuffer_Release(&view);
            Py_DECREF(row);
            goto fail;
        }}
        for (i = 0; i < N_FEATURES; ++i) {{
            if (feature_kind[i] != 1 || feature_slot[i] != f) continue;
            if (feature_index[i] >= view.shape[0]) {{
                PyErr_Format(PyExc_ValueError, "preview %s has %zd steps, feature %d reads element %d",
                             field_names[f], view.shape[0], i, feature_index[i]);
                PyBuffer_Release(&view);
                Py_DECREF(row);
                goto fail;
            }}
            memcpy(&x[i], (const char *)view.buf + (Py_ssize_t)feature_index[i] * view.strides[0],
                   sizeof(double));
        }}
        PyBuffer_Release(&view);
        Py_DECREF(row);
    }}
    Py_XDECREF(preview);
    return 0;
fail:
    Py_XDECREF(preview);
    return -1;
}}

/* NeuralPolicy.distance_sq above its threshold */
static int too_far(const double *x)
{{
    double d2 = 0.0;
    int i, j;
    if (!DISTANCE_GUARD) return 0;
    for (i = 0; i < N_FEATURES; ++i) {{
        const double *row = distance_matrix + i * (N_FEATURES + 1);
        double v0 = 0.0, v1 = 0.0, v2 = 0.0, v3 = 0.0, v; /* four partial sums, as the network's */
        for (j = 0; j + 3 < N_FEATURES; j += 4) {{
            v0 += row[j] * x[j];
            v1 += row[j + 1] * x[j + 1];
            v2 += row[j + 2] * x[j + 2];
            v3 += row[j + 3] * x[j + 3];
        }}
        for (; j < N_FEATURES; ++j) v0 += row[j] * x[j];
        v = row[N_FEATURES] + ((v0 + v1) + (v2 + v3));
        d2 += v * v;
    }}
    return d2 > DISTANCE_THRESHOLD;
}}

static long long *counts_of(PyObject *counts)
{{
    if (!PyByteArray_CheckExact(counts) || PyByteArray_GET_SIZE(counts) < (Py_ssize_t)sizeof(long long)) {{
        PyErr_SetString(PyExc_TypeError, "counts: a bytearray of at least 8 bytes");
        return NULL;
    }}
    return (long long *)PyByteArray_AS_STRING(counts);
}}

/* decide(obs, counts): the Decision of the network's u(k) through the safety layer (its split as a
 * float while decisions() was not called), or IDLE / BOX / DISTANCE (an int) */
static PyObject *step_decide(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    double s[N_SCALARS], x[HEVMPC_POLICY_N_IN], sequence[HEVMPC_POLICY_N_OUT];
    long long *projections, count;
    int i, status;
    (void)self;
    if (nargs != 2) {{
        PyErr_SetString(PyExc_TypeError, "decide(obs, counts)");
        return NULL;
    }}
    projections = counts_of(args[1]);
    if (projections == NULL) return NULL;
    status = read_scalars(args[0], s);
    if (status < 0) return NULL;
    if (status == 0) return PyLong_FromLong({idle});
    if (read_features(args[0], s, x) != 0) return NULL;
    for (i = 0; i < N_FEATURES; ++i)
        if (!(lower[i] <= x[i] && x[i] <= upper[i])) return PyLong_FromLong({box});
    if (too_far(x)) return PyLong_FromLong({distance_code});
    hevmpc_policy_eval(x, sequence);
    memcpy(&count, projections, sizeof count);
    sequence[0] = safe_split(sequence[0], s, &count);
    memcpy(projections, &count, sizeof count);
    return new_decision(sequence[0]);
}}

/* safe_split(u, obs, counts): NeuralPolicy.safe_split */
static PyObject *step_safe_split(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    double s[N_SCALARS], u;
    long long *projections, count;
    int status;
    (void)self;
    if (nargs != 3) {{
        PyErr_SetString(PyExc_TypeError, "safe_split(u, obs, counts)");
        return NULL;
    }}
    u = PyFloat_AsDouble(args[0]);
    if (u == -1.0 && PyErr_Occurred()) return NULL;
    projections = counts_of(args[2]);
    if (projections == NULL) return NULL;
    status = read_scalars(args[1], s);
    if (status < 0) return NULL;
    if (status == 0) return PyFloat_FromDouble(1.0);
    memcpy(&count, projections, sizeof count);
    u = safe_split(u, s, &count);
    memcpy(projections, &count, sizeof count);
    return PyFloat_FromDouble(u);
}}

static PyMethodDef methods[] = {{
    {{"decisions", (PyCFunction)(void (*)(void))step_decisions, METH_FASTCALL,
      "decisions(type, slots, values, u_slot)"}},
    {{"decide", (PyCFunction)(void (*)(void))step_decide, METH_FASTCALL, "decide(obs, counts)"}},
    {{"safe_split", (PyCFunction)(void (*)(void))step_safe_split, METH_FASTCALL,
      "safe_split(u, obs, counts)"}},
    {{NULL, NULL, 0, NULL}}
}};

static struct PyModuleDef module_def = {{
    PyModuleDef_HEAD_INIT, "{module}", "hevmpc's DNN-MPC step in C", -1, methods, NULL, NULL, NULL, NULL
}};

PyMODINIT_FUNC PyInit_{module}(void)
{{
    int i;
    for (i = 0; i < N_SCALARS; ++i)
        if ((scalar_keys[i] = PyUnicode_InternFromString(scalar_names[i])) == NULL) return NULL;
    for (i = 0; i < N_FIELDS; ++i)
        if ((field_keys[i] = PyUnicode_InternFromString(field_names[i])) == NULL) return NULL;
    if ((key_moving = PyUnicode_InternFromString("moving")) == NULL) return NULL;
    if ((key_preview = PyUnicode_InternFromString("preview")) == NULL) return NULL;
    return PyModule_Create(&module_def);
}}
"""
