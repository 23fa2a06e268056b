"""The full-operation DNN-MPC's step as C, built once with the host's compiler and called in-process.

``FullNeuralPolicy(backend="c")`` (``"auto"``: where it builds) decides each step with one call
into a CPython extension made of the PIL's own port of the policy: ``pil_strategy_dnn_full.c``
(both networks, their guards, the mode logic with the break-even idle, the safety layer) on
``pil_full.c`` (the plant's rules) and ``pil_rule_full.c`` (the full rule), with the generated
constants of ``hevmpc.policies.c_sources`` (the files ``hevmpc pil`` builds, byte for byte, but
``pil_protocol.h``). Only the glue is generated here: this build's ``pil_protocol.h`` (the
observation's struct, the decision's codes and the counting hooks the port marks) and the
extension module, which reads the ``Observation`` into the ``pil_obs`` struct (its scalars by
attribute, on traction steps the preview rows the C reads, float64 or bool, by the buffer
protocol: the port decides standstill and braking before it reads the preview), loads the
caller's state (the braking idle, so that any number of policies share one library), steps, and
returns:

- the ``Decision`` of an engine-on step the networks decided with nothing counted (most steps;
  made in C as the paper path makes it, ``neural_compiled.DECISION_C``; else its split, a float);
- else an int: the outcome (``STANDSTILL``, ``BRAKING``, ``KEPT_ON``, ``OFF``, ``TAKE_OVER``, or
  ``ON`` with its split in the state buffer) plus the flags ``OVERRIDE`` (the safety layer forced
  the engine on) and ``PROJECTION`` (the split was moved to an admissible engine torque).

A ``TAKE_OVER`` step (an input outside a network's guard) is the full rule's, decided in Python
as the NumPy path does (the guard's cause counted there). The arithmetic is the NumPy policy's
operation by operation (``tests/integration/test_pil_full.py`` holds the port to it on every
step of UDDS; ``tests/unit/test_full_dnn_compiled.py`` this module), but for the networks'
last ulp (the NumPy path evaluates a folded form).

Build and cache are the paper path's (``hevmpc.policies.neural_compiled``, on the compiled
NMPC's ``library_key``, flags, compiler and cache): ``$HEVMPC_CACHE_DIR/dnn-full-c/<sha256>.so``,
keyed by every file's text (the extension's names this interpreter's version, ABI and
``Python.h``), compiled as separate translation units (the ports' static helpers share names)
with hidden visibility but the module's entry. Without a compiler or ``Python.h``,
``load_full_compiled`` says why and returns None.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hevmpc.policies.base import Decision
from hevmpc.policies.c_sources import (
    CONTROLLER_HEADER,
    DNN_FULL_STATE_DOUBLES,
    ENGINE_NAMES,
    PREVIEW_FIELDS,
    SCALARS,
    SOURCES,
    dnn_full_sources,
    static_source,
)
from hevmpc.policies.features import FeatureExtractor
from hevmpc.policies.neural_compiled import (
    DECISION_C,
    MODULE_PREFIX,
    _decisions_in_c,
    _load_module,
    python_header,
)

if TYPE_CHECKING:
    from hevmpc.policies.neural_full import FullNeuralPolicy

CACHE_SUBDIR = "dnn-full-c"
MODULE_NAME_PREFIX = MODULE_PREFIX + "full_"
PROTOCOL_HEADER = "pil_protocol.h"
MODULE_SOURCE = "hevmpc_dnn_full_module.c"
EXTRA_CFLAGS = ("-fvisibility=hidden",)
"""Besides the compiled NMPC's flags: only ``PyInit_*`` (``PyMODINIT_FUNC``) is exported, so the
ports' ``pil_*`` functions of two loaded policies cannot bind to each other."""
STANDSTILL, BRAKING, KEPT_ON, OFF, TAKE_OVER, ON = range(6)
"""The outcome of a step that is not a plain network split (``decide``'s int, low three bits)."""
OVERRIDE, PROJECTION = 8, 16
"""Flags added to the outcome: the mode forced on by the safety layer; the split projected."""
OUTCOME_MASK = 7
PLANT_PREVIEW_FIELDS = ("motor_max_generator_torque_nm",)
"""The preview fields the plant's rules read (``pil_full_engine_on``: element 0); the others the
networks name, and no more, are read from the observation (the rest of ``pil_obs`` stays 0)."""
STATE_BYTES = 8 * (DNN_FULL_STATE_DOUBLES + 1)
"""The caller's state buffer: the port's state (the braking idle, s), then an ``ON`` step's split."""


def protocol_text(horizon: int) -> str:
    """This build's ``pil_protocol.h``: the observation's struct (the PIL's layout), the decision's
    codes and the counting hooks of the port (``PIL_DNN_FULL_COUNT``)."""
    scalars = "\n".join(f"    double {name};" for name in SCALARS)
    previews = "\n".join(f"    double preview_{name}[PIL_HORIZON];" for name in PREVIEW_FIELDS)
    sources = "\n".join(
        f"#define PIL_SOURCE_{name.upper().replace('-', '_')} {i}" for i, name in enumerate(SOURCES["dnn"])
    )
    engine = "\n".join(f"#define PIL_ENGINE_{name.upper()} {i}" for i, name in enumerate(ENGINE_NAMES))
    return f"""/* pil_protocol.h of the in-process full DNN-MPC (hevmpc.policies.neural_full_compiled):
 * the PIL's observation without the pipe. Generated; do not edit. All fields are doubles. */
#ifndef PIL_PROTOCOL_H
#define PIL_PROTOCOL_H

#define PIL_HORIZON {horizon}
#define PIL_STATE_DOUBLES {DNN_FULL_STATE_DOUBLES}

{sources}

/* decision.engine: the requested engine state */
{engine}

/* One observation: the step's scalars, then each previewed field over the horizon. */
typedef struct {{
{scalars}
{previews}
}} pil_obs;

/* the steps the Python policy counts, marked in the port (pil_strategy_dnn_full.c) */
#define PIL_DNN_FULL_COUNT_mode_override 0
#define PIL_DNN_FULL_COUNT_projection 1
extern long long hevmpc_dnn_full_counts[2];
#define PIL_DNN_FULL_COUNT(event) (++hevmpc_dnn_full_counts[PIL_DNN_FULL_COUNT_##event])

#endif /* PIL_PROTOCOL_H */
"""


def read_fields(policy: FullNeuralPolicy) -> tuple[str, ...]:
    """The preview fields the C reads: the networks' (either's features) and the plant's."""
    features = (*policy.split.features.sources, *FeatureExtractor(policy.mode.features).sources)
    named = {source.field for source in features if source.index is not None} | set(PLANT_PREVIEW_FIELDS)
    return tuple(field for field in PREVIEW_FIELDS if field in named)


def module_text(module_name: str, fields: tuple[str, ...]) -> str:
    """The extension module's C: the observation (its preview ``fields``) read into ``pil_obs``,
    the step, the outcome."""
    return _TEMPLATE.format(
        decision_code=DECISION_C,
        field_read=", ".join("1" if field in fields else "0" for field in PREVIEW_FIELDS),
        module=module_name,
        python_h=str(python_header()),
        python=f"{sys.version.split()[0]} {sysconfig.get_config_var('SOABI')}",
        n_scalars=len(SCALARS),
        n_fields=len(PREVIEW_FIELDS),
        scalar_names=", ".join(f'"{name}"' for name in SCALARS),
        field_names=", ".join(f'"{name}"' for name in PREVIEW_FIELDS),
        state_doubles=DNN_FULL_STATE_DOUBLES,
        s_moving=SCALARS.index("moving"),
        s_demand=SCALARS.index("demand_torque_nm"),
        state_bytes=STATE_BYTES,
        standstill=STANDSTILL,
        braking=BRAKING,
        kept_on=KEPT_ON,
        off=OFF,
        take_over=TAKE_OVER,
        on=ON,
        override=OVERRIDE,
        projection=PROJECTION,
    )


def full_files(policy: FullNeuralPolicy, module_name: str) -> dict[str, str]:
    """Every file of the extension: the PIL's full DNN-MPC files, this build's protocol, the module."""
    horizon = policy.preview_steps
    return {
        PROTOCOL_HEADER: protocol_text(horizon),
        CONTROLLER_HEADER: static_source(CONTROLLER_HEADER),
        **dnn_full_sources(policy, horizon),
        MODULE_SOURCE: module_text(module_name, read_fields(policy)),
    }


def files_key(files: dict[str, str]) -> str:
    """The cache key of a file set: the compiled NMPC's key of every name and text, and the flags."""
    from hevmpc.policies.nmpc_compiled import library_key

    manifest = "\0".join(f"{name}\n{text}" for name, text in sorted(files.items()))
    return library_key(manifest + "\0" + " ".join(EXTRA_CFLAGS))


def build_files(files: dict[str, str], folder: Path, compiler: str | None = None) -> Path:
    """The extension of ``files``: from the cache, else its ``.c`` files compiled into it
    (atomically, as ``nmpc_compiled.build_library`` does). Raises ``CompileError``."""
    from hevmpc.policies.nmpc_compiled import (
        CFLAGS,
        COMPILERS,
        LIBS,
        CompileError,
        compile_into,
        find_compiler,
    )

    target = folder / f"{files_key(files)}.so"
    if target.is_file():
        return target
    compiler = compiler or find_compiler()
    if compiler is None:
        raise CompileError(f"no C compiler ({' or '.join(COMPILERS)}) on the PATH")
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hevmpc-dnn-full-c-") as tmp:
        for name, text in files.items():
            (Path(tmp) / name).write_text(text, encoding="utf-8")
        sources = [str(Path(tmp) / name) for name in sorted(files) if name.endswith(".c")]
        compile_into(target, [compiler, *CFLAGS, *EXTRA_CFLAGS, "-I", tmp], [*sources, *LIBS])
    return target


@dataclass(frozen=True)
class CompiledFullStep:
    """The loaded extension: ``decide(obs, state)``, ``state`` a bytearray of ``STATE_BYTES``
    (zeros at the start of a drive), the caller's own."""

    decide: Callable[[Any, bytearray], Decision | float | int]
    path: Path
    origin: str
    """``cache:PATH`` or ``built:PATH``."""
    decisions_in_c: bool
    """Whether ``decide`` makes a plain step's ``Decision`` itself (else it returns the split)."""


def load_full_compiled(policy: FullNeuralPolicy) -> tuple[CompiledFullStep | None, str]:
    """The compiled step of this policy, or None and why not (no compiler, no ``Python.h``, a
    failed build or load)."""
    from hevmpc.policies.nmpc_compiled import CompileError, cache_dir

    try:
        if not python_header().is_file():
            raise CompileError(f"no Python.h for this interpreter ({python_header()})")
        # the key of files that name their module is a fixed point: name it by the key of the
        # files with a placeholder
        key = files_key(full_files(policy, MODULE_NAME_PREFIX + "X" * 16))[:16]
        name = MODULE_NAME_PREFIX + key
        files = full_files(policy, name)
        folder = cache_dir().parent / CACHE_SUBDIR
        cached = (folder / f"{files_key(files)}.so").is_file()
        path = build_files(files, folder)
        module = _load_module(name, path)
        origin = f"{'cache' if cached else 'built'}:{path}"
        in_c = _decisions_in_c(module, Decision(0.0, engine_on=True))
        return CompiledFullStep(module.decide, path, origin, in_c), origin
    except (CompileError, OSError, ImportError, subprocess.SubprocessError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return None, f"{type(exc).__name__}: {first}"


_TEMPLATE = r"""/* {module}: hevmpc's full-operation DNN-MPC step in-process
 * (hevmpc.policies.neural_full_compiled); generated, do not edit.
 * Python {python} */
#define PY_SSIZE_T_CLEAN
#include "{python_h}"
#include <string.h>

#include "pil_controller.h"

#define N_SCALARS {n_scalars}
#define N_FIELDS {n_fields}
#define STATE_BYTES {state_bytes}
#define S_MOVING {s_moving}
#define S_DEMAND {s_demand}

long long hevmpc_dnn_full_counts[2];

static const char *scalar_names[N_SCALARS] = {{{scalar_names}}};
static const char *field_names[N_FIELDS] = {{{field_names}}};
/* whether the C reads a preview field (the others stay 0): the networks' and the plant's */
static const int field_read[N_FIELDS] = {{{field_read}}};
static PyObject *scalar_keys[N_SCALARS];
static PyObject *field_keys[N_FIELDS];
static PyObject *key_preview;

/* the Observation into pil_obs: the scalars in order, then, on a traction step, each read preview
 * row's first PIL_HORIZON elements (a 1-D float64 array of at least that many) */
static int read_obs(PyObject *obs, pil_obs *o)
{{
    double *raw = (double *)o;
    PyObject *value, *preview, *row;
    Py_buffer view;
    Py_ssize_t j;
    int i, f, is_double, is_bool;
    for (i = 0; i < N_SCALARS; ++i) {{
        value = PyObject_GetAttr(obs, scalar_keys[i]);
        if (value == NULL) return -1;
        raw[i] = PyFloat_AsDouble(value);
        Py_DECREF(value);
        if (raw[i] == -1.0 && PyErr_Occurred()) return -1;
    }}
    if (!(raw[S_MOVING] != 0.0) || raw[S_DEMAND] <= 0.0) {{
        /* standstill or braking: the port decides before it reads the preview */
        memset(raw + N_SCALARS, 0, (size_t)N_FIELDS * PIL_HORIZON * sizeof(double));
        return 0;
    }}
    preview = PyObject_GetAttr(obs, key_preview);
    if (preview == NULL) return -1;
    for (f = 0; f < N_FIELDS; ++f) {{
        double *out = raw + N_SCALARS + (Py_ssize_t)f * PIL_HORIZON;
        if (!field_read[f]) {{
            memset(out, 0, PIL_HORIZON * sizeof(double));
            continue;
        }}
        row = PyObject_GetAttr(preview, field_keys[f]);
        if (row == NULL) goto fail;
        if (PyObject_GetBuffer(row, &view, PyBUF_STRIDES | PyBUF_FORMAT) != 0) {{
            Py_DECREF(row);
            goto fail;
        }}
        is_double = view.format != NULL && strcmp(view.format, "d") == 0 && view.itemsize == 8;
        is_bool = view.format != NULL && strcmp(view.format, "?") == 0 && view.itemsize == 1;
        if (view.ndim != 1 || !(is_double || is_bool) || view.shape[0] < PIL_HORIZON) {{
            PyErr_Format(PyExc_ValueError,
                         "preview %s: expected a 1-D float64 or bool array of at least %d steps",
                         field_names[f], PIL_HORIZON);
            PyBuffer_Release(&view);
            Py_DECREF(row);
            goto fail;
        }}
        for (j = 0; j < PIL_HORIZON; ++j) {{
            const char *item = (const char *)view.buf + j * view.strides[0];
            if (is_double) memcpy(&out[j], item, sizeof(double));
            else out[j] = *item ? 1.0 : 0.0; /* as numpy casts a bool row (the PIL's packing) */
        }}
        PyBuffer_Release(&view);
        Py_DECREF(row);
    }}
    Py_DECREF(preview);
    return 0;
fail:
    Py_DECREF(preview);
    return -1;
}}

{decision_code}
/* decide(obs, state): the Decision of a plain engine-on network step (its split as a float while
 * decisions() was not called), else the outcome plus the flags (an int); state: the port's state,
 * then an ON step's split */
static PyObject *step_decide(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    pil_obs obs;
    pil_decision decision;
    double state[{state_doubles} + 1];
    char *buffer;
    long flags, outcome;
    (void)self;
    if (nargs != 2 || !PyByteArray_CheckExact(args[1]) || PyByteArray_GET_SIZE(args[1]) != STATE_BYTES) {{
        PyErr_SetString(PyExc_TypeError, "decide(obs, state): state a bytearray of {state_bytes} bytes");
        return NULL;
    }}
    if (read_obs(args[0], &obs) != 0) return NULL;
    buffer = PyByteArray_AS_STRING(args[1]);
    memcpy(state, buffer, sizeof state);
    memset(&decision, 0, sizeof decision);
    hevmpc_dnn_full_counts[0] = hevmpc_dnn_full_counts[1] = 0;
    pil_controller_set_state(state);
    pil_controller_step(&obs, &decision);
    pil_controller_get_state(state);
    flags = (hevmpc_dnn_full_counts[0] ? {override} : 0) | (hevmpc_dnn_full_counts[1] ? {projection} : 0);
    if (decision.source == PIL_SOURCE_IDLE) {{
        outcome = decision.engine == PIL_ENGINE_OFF ? {standstill}
                  : decision.engine == PIL_ENGINE_ON ? {kept_on} : {braking};
    }} else if (decision.source == PIL_SOURCE_RULE) {{
        outcome = {take_over};
    }} else if (decision.engine == PIL_ENGINE_OFF) {{
        outcome = {off};
    }} else if (flags == 0) {{
        memcpy(buffer, state, sizeof state);
        return new_decision(decision.u);
    }} else {{
        outcome = {on};
        state[{state_doubles}] = decision.u;
    }}
    memcpy(buffer, state, sizeof state);
    return PyLong_FromLong(outcome | flags);
}}

static PyMethodDef methods[] = {{
    {{"decisions", (PyCFunction)(void (*)(void))step_decisions, METH_FASTCALL,
      "decisions(type, slots, values, u_slot)"}},
    {{"decide", (PyCFunction)(void (*)(void))step_decide, METH_FASTCALL, "decide(obs, state)"}},
    {{NULL, NULL, 0, NULL}}
}};

static struct PyModuleDef module_def = {{
    PyModuleDef_HEAD_INIT, "{module}", "hevmpc's full-operation DNN-MPC step in C", -1, methods,
    NULL, NULL, NULL, NULL
}};

PyMODINIT_FUNC PyInit_{module}(void)
{{
    int i;
    for (i = 0; i < N_SCALARS; ++i)
        if ((scalar_keys[i] = PyUnicode_InternFromString(scalar_names[i])) == NULL) return NULL;
    for (i = 0; i < N_FIELDS; ++i)
        if ((field_keys[i] = PyUnicode_InternFromString(field_names[i])) == NULL) return NULL;
    if ((key_preview = PyUnicode_InternFromString("preview")) == NULL) return NULL;
    return PyModule_Create(&module_def);
}}
"""
