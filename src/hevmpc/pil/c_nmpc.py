"""NMPC (``policies/nmpc.py``) as self-contained C: CasADi's generated SQP solver plus the policy.

The NLP and the solver are the Python policy's own: ``NmpcPolicy`` with ``solver="sqp"``, whose
``NmpcSolver`` transcribes the ``NmpcProblem`` (paper Eq. 4) on the model its settings name
(``model = "polynomial"``, the paper's Eq. 2 fit, or ``"smooth"``, B-splines of the plant's maps,
which CasADi generates as de Boor evaluations on the maps' knots) and hands it to CasADi's
``sqpmethod`` with the ``qrqp`` QP solver (forced here if the settings name ``hpipm``, which does
not generate self-contained C). CasADi's ``CodeGenerator`` writes that very solver, the model
rollout (for the shifted-plan check) and the seed's candidate evaluation into
``pil_nmpc_casadi.c``: plain C, no allocation, libm only. Two lines are patched into it so that
the C end knows what CasADi's ``stats()`` would say in Python: whether the convergence test
passed (``success``; the generated code returns 0 either way) and the iteration count.

What the generator needs it reads from ``NmpcSolver.codegen()`` (the CasADi functions, the bound
templates, whether multipliers warm-start) and the policy's public ``problem`` and ``settings``.

Around the solver, ``c/pil_strategy_nmpc.c`` ports ``NmpcPolicy.step``: the stage data from the
preview, the warm start (the previous solution and, if the settings say so, its multipliers,
shifted by one stage), the seed of the stage entering the horizon (every stage on a cold start:
the cheapest of ``seed_split_points`` candidate splits by the model), the acceptance checks, and
the fallbacks (the rest of the previous plan while the model says it stays feasible, else the
rule). The part both ports share, ``c/pil_nmpc_common.c`` and ``.h`` (``NmpcSolver.solve`` with
its warm or cold start, seed and acceptance checks, ``NmpcSolver.shift``, the shifted plan's
check, the plan and guess kept from step to step), is compiled into either build
(``_solver_files``); ``PIL_NMPC_FULL_OPERATION`` in ``pil_nmpc_data.h`` switches on the seed's
upper SOC bound of full operation, as ``NmpcSolver._seed_stage`` does.

In full operation (``nmpc_full_files``) ``c/pil_strategy_nmpc_full.c`` ports
``NmpcPolicy._step_full`` on the same shared code and generated solver, here of the full NLP (the
schedule's engine state in the stage parameters, ``StageData.for_schedule``; the lambda offset its
last parameter): standstill (engine off, no solve), ``ScheduleSearch`` (the schedules of at most
``[full] switches`` switches as the plant makes them, ``admissible_starts``, the screening cost on
the engine and motor maps with lambda(SOC) plus the offset, NumPy's summation and a stable sort),
the NLP of the ``candidates`` cheapest from the kept plan's warm start (its multipliers only if
the schedule's engine state is the plan's one step on; else the stages that differ seeded afresh),
the cheapest accepted with its starts' and idling fuel, the fallbacks (the plan shifted with its
engine state if the plant accepts it, else the full rule) and the integral SOC feedback on lambda.
``pil_nmpc_full_data.h`` holds the search's constants (a ``ScheduleSearch`` built from the
policy's public vehicle, model, lambda and settings), lambda(SOC), the integral's gain and bound
and the battery polynomials of the screening's SOC step (the smooth model's spline battery is not
ported: refused).

Two differences by design, the same in the Python reference (``python_nmpc``):

- no rescue solver: the settings' ``sqp.rescue`` (fatrop or IPOPT re-solving a failed SQP step)
  is a C++ library, not generated code; the reference runs with ``sqp.rescue = "none"``, so a
  failed SQP step falls back on both ends;
- no wall-time cap in C: the Python policy also rejects a solve slower than
  ``max_solve_time_s``; the C one does not, so that its decisions do not depend on the speed of
  the machine (the emulator's above all). Its times are measured and reported instead.
"""

from __future__ import annotations

import re

import numpy as np

from hevmpc.pil.c_files import c_array, c_double, static_source
from hevmpc.pil.c_rule import python_rule, rule_files, rule_full_files
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_full import ScheduleSearch
from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings
from hevmpc.policies.nmpc_solver import NmpcCodegen
from hevmpc.vehicle.control_model import ControlModel
from hevmpc.vehicle.plant import TIME_TOLERANCE_S
from hevmpc.vehicle.vehicle import Vehicle

CASADI_BASENAME = "pil_nmpc_casadi"
NMPC_DATA = "pil_nmpc_data.h"
NMPC_SOURCE = "pil_strategy_nmpc.c"
NMPC_COMMON_HEADER = "pil_nmpc_common.h"
NMPC_COMMON_SOURCE = "pil_nmpc_common.c"
NMPC_FULL_DATA = "pil_nmpc_full_data.h"
NMPC_FULL_SOURCE = "pil_strategy_nmpc_full.c"
NMPC_FULL_SWITCHES_MAX = 2
"""``[full] switches`` the C port enumerates (``MAX_SCHEDULES`` in ``pil_strategy_nmpc_full.c``)."""
PORTED_STAGE_PARAMETERS = (
    "drive_torque_nm",
    "engine_speed_radps",
    "motor_speed_radps",
    "motor_only_torque_nm",
    "driving",
    "moving",
    "braking",
)
"""The rows of ``StageData.parameters`` that ``pil_strategy_nmpc.c`` fills, in this order."""
_CONVERGENCE = re.compile(r"if \(iter_count >= 0 && pr_inf < ([^&]+) && du_inf < ([^)]+)\) break;")
_ITERATION = "iter_count++;"


def pil_settings(settings: NmpcSettings | None = None) -> NmpcSettings:
    """The NMPC settings with a solver that generates self-contained C: sqpmethod + qrqp, and
    no rescue solver (fatrop and IPOPT are C++ libraries, not generated code)."""
    s = settings or default_nmpc_settings()
    sqp = s.sqp.model_copy(update={"qpsol": "qrqp", "rescue": "none"})
    return s.model_copy(update={"jit": False, "sqp": sqp})


def python_nmpc(
    vehicle: Vehicle,
    settings: NmpcSettings | None = None,
    equivalence_factor: EquivalenceFactor | None = None,
) -> NmpcPolicy:
    """The Python NMPC policy the C code is generated from and checked against: ``settings``
    (default: ``default_nmpc.toml``) with ``pil_settings`` applied, CasADi's ``sqp`` (in full
    operation too, whose default ``sqp-c`` is the same generated C built in-process), on
    ``equivalence_factor`` if given (else the policy's own default lambda)."""
    return NmpcPolicy(
        vehicle, settings=pil_settings(settings), solver="sqp", equivalence_factor=equivalence_factor
    )


def _generated_casadi(code: NmpcCodegen) -> dict[str, str]:
    """CasADi's C of the solver, the rollout and the seed, patched to report convergence."""
    generated = code.generate(CASADI_BASENAME)
    source, header = generated[f"{CASADI_BASENAME}.c"], generated[f"{CASADI_BASENAME}.h"]
    if len(_CONVERGENCE.findall(source)) != 1 or source.count(_ITERATION) != 1:
        raise RuntimeError(
            "CasADi's generated sqpmethod has changed: cannot find its convergence test "
            f"({_CONVERGENCE.pattern}) and iteration counter exactly once"
        )
    source = _CONVERGENCE.sub(
        r"if (iter_count >= 0 && pr_inf < \1 && du_inf < \2) { pil_sqp_converged = 1; break; }", source
    )
    source = source.replace(_ITERATION, "iter_count++; pil_sqp_iterations = (int)iter_count;")
    first_code = source.index("\n", source.rindex("#include")) + 1
    source = (
        source[:first_code]
        + "\n/* hevmpc.pil: what CasADi's stats() would report (set by the patched lines below) */\n"
        + "extern int pil_sqp_converged;\nextern int pil_sqp_iterations;\n"
        + source[first_code:]
    )
    notice = "/* Generated by CasADi's CodeGenerator for hevmpc.pil (two lines patched); do not edit. */\n"
    # every generated function takes CasADi's full calling convention (arg, res, iw, w, mem),
    # used or not: the one warning of this file, and not one the generator lets us fix
    unused = '#pragma GCC diagnostic ignored "-Wunused-parameter"\n'
    return {f"{CASADI_BASENAME}.c": notice + unused + source, f"{CASADI_BASENAME}.h": notice + header}


def nmpc_data_text(policy: NmpcPolicy) -> str:
    """``pil_nmpc_data.h``: the generated NLP's sizes and bounds, the policy's limits and tolerances."""
    code = policy.solver.codegen()
    problem = policy.problem
    settings = policy.settings
    nlpsol, rollout, functions = code.solver, code.rollout, code.functions
    n = problem.horizon
    nx, ng = code.nx, code.ng
    sizes = {
        "SZ_ARG": max(f.sz_arg() for f in functions),
        "SZ_RES": max(f.sz_res() for f in functions),
        "SZ_IW": max(1, *(f.sz_iw() for f in functions)),
        "SZ_W": max(1, *(f.sz_w() for f in functions)),
    }
    grid = code.seed_grid
    seed = ""
    if code.seed is not None:
        seed = f"#define PIL_NMPC_SEED {code.seed.name()}\n" + c_array("pil_nmpc_seed_grid", grid)
    size_lines = "\n".join(f"#define PIL_NMPC_{k} {v}" for k, v in sizes.items())
    return f"""/* pil_nmpc_data.h: the NMPC's dimensions, bounds and tolerances (the Python policy's).
 * Generated by hevmpc.pil; do not edit. Decision vector: stage by stage SOC(k), u(k), ...;
 * then SOC(N). Parameters: one column of {len(STAGE_PARAMETERS)} per step (StageData). */
#ifndef PIL_NMPC_DATA_H
#define PIL_NMPC_DATA_H

#include <math.h>

#define PIL_NMPC_HORIZON {n}
#define PIL_NMPC_P {len(STAGE_PARAMETERS)}
#define PIL_NMPC_NLP_PARAMETERS {nlpsol.sparsity_in("p").numel()}
#define PIL_NMPC_NX {nx}
#define PIL_NMPC_NG {ng}
#define PIL_NMPC_STRIDE {code.stride}
#define PIL_NMPC_ROWS {code.rows}
#define PIL_NMPC_WARM_MULTIPLIERS {int(code.warm_multipliers)}
#define PIL_NMPC_SOLVE {nlpsol.name()}
#define PIL_NMPC_SOLVE_CHECKOUT {nlpsol.name()}_checkout
#define PIL_NMPC_ROLLOUT {rollout.name()}
{size_lines}

#define PIL_NMPC_TOLERANCE {c_double(settings.acceptance_tolerance)}
#define PIL_NMPC_MIN_SPLIT_INTERVAL {c_double(settings.min_split_interval)}
#define PIL_NMPC_SOC_LOWER {c_double(problem.soc_lower)}
#define PIL_NMPC_SOC_UPPER {c_double(problem.soc_upper)}
#define PIL_NMPC_POWER_LIMIT_W {c_double(problem.power_limit_w)}
#define PIL_NMPC_SOFT {int(problem.soft)}
#define PIL_NMPC_SOC_FLOOR {c_double(problem.soc_lower + problem.soc_bounds.lower_backoff)}
/* full-hybrid operation (the seed refuses splits above the SOC's upper bound) */
#define PIL_NMPC_FULL_OPERATION {int(problem.full)}

/* seed of the stage entering the horizon (NmpcSolver's module docstring), on {len(grid)} splits */
#define PIL_NMPC_SEED_POINTS {len(grid)}
{seed}
{c_array("pil_nmpc_lbx", code.lbx, infinity=True)}
{c_array("pil_nmpc_ubx", code.ubx, infinity=True)}
{c_array("pil_nmpc_lbg", code.lbg, infinity=True)}
{c_array("pil_nmpc_ubg", code.ubg, infinity=True)}
#endif /* PIL_NMPC_DATA_H */
"""


def nmpc_state_doubles(policy: NmpcPolicy) -> int:
    """Doubles of the C controller's state: has_plan, plan_age, has_guess, the plan's u(0..N-1),
    the guess and its multipliers (``pil_controller_get_state``)."""
    code = policy.solver.codegen()
    return 3 + policy.problem.horizon + 2 * code.nx + code.ng


def _check_portable(policy: NmpcPolicy) -> None:
    """Refuse what the C does not have: other stage parameters, another solver, a rescue."""
    if tuple(STAGE_PARAMETERS) != PORTED_STAGE_PARAMETERS:
        raise RuntimeError(
            f"NMPC stage parameters are now {STAGE_PARAMETERS}; pil_strategy_nmpc.c and "
            f"pil_strategy_nmpc_full.c fill {PORTED_STAGE_PARAMETERS}: port StageData again"
        )
    solver = policy.solver
    if solver.solver_name != "sqp" or policy.settings.sqp.qpsol != "qrqp":
        raise ValueError("the C NMPC is generated from the sqp solver with qrqp (use python_nmpc)")
    if solver.rescue_name is not None:
        raise ValueError(f"the C NMPC has no {solver.rescue_name} rescue (use python_nmpc: no rescue)")


def _solver_files(policy: NmpcPolicy) -> dict[str, str]:
    """What both ports compile around: CasADi's generated solver, its constants and the code they
    share (``pil_nmpc_common.c``: the solve, the seed, the warm start's shift, the shifted plan)."""
    return {
        **_generated_casadi(policy.solver.codegen()),
        NMPC_DATA: nmpc_data_text(policy),
        NMPC_COMMON_HEADER: static_source(NMPC_COMMON_HEADER),
        NMPC_COMMON_SOURCE: static_source(NMPC_COMMON_SOURCE),
    }


def nmpc_files(policy: NmpcPolicy) -> dict[str, str]:
    """The NMPC's C files: the rule's (its fallback), CasADi's generated solver, its constants, the
    code shared with the full port, the port. A policy on another solver or with a rescue is
    refused: the C has only sqp with qrqp."""
    _check_portable(policy)
    if policy.problem.full:
        raise ValueError("nmpc_files: a full-operation NMPC (use nmpc_full_files)")
    return {
        **rule_files(python_rule(policy.vehicle)),
        **_solver_files(policy),
        NMPC_SOURCE: static_source(NMPC_SOURCE),
    }


# -- full operation ---------------------------------------------------------------------------------


def _battery_polynomials(policy: NmpcPolicy) -> ControlModel:
    """The polynomials of the prediction model's battery, which the screening's SOC step uses: the
    polynomial model's, or the smooth model's with ``battery = "polynomial"`` (its splines of
    Vc and R are not ported)."""
    model = policy.problem.model
    if isinstance(model, ControlModel):
        return model
    if model.voc is not None or model.r_discharge is not None or model.r_charge is not None:
        raise ValueError(
            'the C full NMPC screens on the polynomial battery: smooth_model.battery = "spline" is not ported'
        )
    return model.polynomial


def nmpc_full_data_text(policy: NmpcPolicy) -> str:
    """``pil_nmpc_full_data.h``: the schedule search's constants (``ScheduleSearch`` of the policy's
    vehicle, model, lambda and ``[full]`` settings), lambda(SOC), the integral feedback's gain and
    bound, and the battery polynomials of the screening."""
    problem, f = policy.problem, policy.settings.full
    if f.search != "screened":
        raise ValueError(f'[full] search = "{f.search}": the C port screens the schedules ("screened")')
    lam = problem.equivalence_factor
    search = ScheduleSearch(policy.vehicle, problem.model, lam, f.engine_torque_points, f.switches)
    battery = _battery_polynomials(policy)
    if f.switches > NMPC_FULL_SWITCHES_MAX:
        raise ValueError(
            f"[full] switches = {f.switches}: the C port enumerates at most {NMPC_FULL_SWITCHES_MAX}"
        )
    return f"""/* pil_nmpc_full_data.h: the full-operation NMPC's schedule search and integral feedback (the
 * Python policy's: ScheduleSearch, default_nmpc.toml [full], its lambda). Generated by hevmpc.pil;
 * do not edit. */
#ifndef PIL_NMPC_FULL_DATA_H
#define PIL_NMPC_FULL_DATA_H

#define PIL_NMPC_FULL_CANDIDATES {f.candidates}
#define PIL_NMPC_FULL_SWITCHES {search.switches}
#define PIL_NMPC_FULL_POINTS {f.engine_torque_points}
#define PIL_NMPC_FULL_MIN_ON_STEPS {search.min_on_steps}
#define PIL_NMPC_FULL_MIN_ENGINE_ON_S {c_double(policy.vehicle.params.operation.min_engine_on_s)}
#define PIL_NMPC_FULL_SAMPLE_TIME_S {c_double(search.dt)}
#define PIL_NMPC_FULL_TIME_TOLERANCE_S {c_double(TIME_TOLERANCE_S)}
#define PIL_NMPC_FULL_ACCESSORY_W {c_double(search.accessory_w)}
#define PIL_NMPC_FULL_START_FUEL_G {c_double(search.start_fuel_g)}
/* one idling step by the prediction model (an engine on while braking) */
#define PIL_NMPC_FULL_IDLE_FUEL_G {c_double(search.idle_fuel_g)}

/* lambda(SOC) = lambda0 + kb (SOC - SOC_ref) + ka (SOC - SOC_ref)^2 ({lam.form}), g per unit SOC */
#define PIL_NMPC_FULL_LAMBDA0 {c_double(lam.lambda0)}
#define PIL_NMPC_FULL_KB {c_double(lam.kb)}
#define PIL_NMPC_FULL_KA {c_double(lam.ka)}
#define PIL_NMPC_FULL_SOC_REF {c_double(lam.soc_ref)}
/* the integral feedback on lambda: gain (g per unit SOC per SOC x s), bound (g per unit SOC), step (s) */
#define PIL_NMPC_FULL_INTEGRAL_GAIN {c_double(f.lambda_integral_gain)}
#define PIL_NMPC_FULL_OFFSET_LIMIT_G {c_double(f.lambda_offset_limit_g)}
#define PIL_NMPC_FULL_INTEGRAL_DT_S {c_double(problem.sample_time_s)}

/* the screening's SOC step: the prediction model's battery (Eq. 3 on Vc(SOC), R(SOC), highest power first) */
#define PIL_NMPC_FULL_MODEL_CAPACITY_AS {c_double(battery.capacity_as)}
#define PIL_NMPC_FULL_MODEL_SAMPLE_TIME_S {c_double(battery.sample_time_s)}
#define PIL_NMPC_FULL_VOC_TERMS {len(battery.voc_poly)}
#define PIL_NMPC_FULL_R_DISCHARGE_TERMS {len(battery.r_discharge_poly)}
#define PIL_NMPC_FULL_R_CHARGE_TERMS {len(battery.r_charge_poly)}
{c_array("pil_nmpc_full_voc", battery.voc_poly)}
{c_array("pil_nmpc_full_r_discharge", battery.r_discharge_poly)}
{c_array("pil_nmpc_full_r_charge", battery.r_charge_poly)}
/* the engine torques the screening prices: te_lo + (te_hi - te_lo) * unit */
{c_array("pil_nmpc_full_unit", np.linspace(0.0, 1.0, f.engine_torque_points))}
#endif /* PIL_NMPC_FULL_DATA_H */
"""


def nmpc_full_state_doubles(policy: NmpcPolicy) -> int:
    """Doubles of the full C controller's state: has_plan, plan_age, has_guess, has_schedule, the
    SOC integral, the plan's u(0..N-1) and engine state, the guess and its multipliers."""
    code = policy.solver.codegen()
    return 5 + 2 * policy.problem.horizon + 2 * code.nx + code.ng


def nmpc_full_files(policy: NmpcPolicy) -> dict[str, str]:
    """The full-operation NMPC's C files: the full rule's (its last fallback, the plant's rules with
    it), CasADi's generated solver of the full NLP, its constants, the code shared with the paper
    port, the port."""
    _check_portable(policy)
    if not policy.problem.full:
        raise ValueError("nmpc_full_files: a paper-operation NMPC (use nmpc_files)")
    return {
        **rule_full_files(python_rule(policy.vehicle)),
        **_solver_files(policy),
        NMPC_FULL_DATA: nmpc_full_data_text(policy),
        NMPC_FULL_SOURCE: static_source(NMPC_FULL_SOURCE),
    }
