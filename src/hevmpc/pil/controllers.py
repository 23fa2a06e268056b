"""The three controllers as C, each with the Python policy it must agree with.

``controller(name, vehicle, policy_dir)`` gathers what a PIL run of one strategy needs: the C
files (harness, protocol header, the strategy's port and its generated constants or code), which
of them are the controller's own translation units, the message layout, the horizon the
closed loop runs with, the Python reference policy and the tolerance of the comparison. The NMPC
is generated from ``nmpc_settings`` (default: ``default_nmpc.toml``, its model included).

On a full-operation vehicle the three are their full-operation ports (the ``[rule.full]`` rule,
``FullNeuralPolicy`` on a full-operation policy folder, the NMPC's schedule search with the NLP
of each screened schedule, on the vehicle's own lambda).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hevmpc.errors import InputError
from hevmpc.pil import c_dnn, c_nmpc, c_rule
from hevmpc.pil.c_harness import CONTROLLER_HEADER, CONTROLLER_HEADER_TEXT, MAIN_SOURCE, MAIN_TEXT
from hevmpc.pil.protocol import Layout, header_text
from hevmpc.policies.base import Policy
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.neural import NeuralPolicy
from hevmpc.policies.neural_full import MODE_DIR, FullNeuralPolicy, is_full_policy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings
from hevmpc.sim.simulator import DEFAULT_HORIZON
from hevmpc.vehicle.vehicle import Vehicle

STRATEGIES = ("rule", "dnn", "nmpc")
PROTOCOL_HEADER = "pil_protocol.h"
EXACT_TOLERANCE = 1e-9
"""Rule and DNN-MPC: the same arithmetic on both ends (the network to a few ulp)."""
NMPC_TOLERANCE = 1e-6
"""NMPC: the solvers' tolerance (``tol_pr``/``tol_du``, ``acceptance_tolerance``)."""


@dataclass(frozen=True)
class Controller:
    """What a PIL run of one strategy needs: its C files and sources, the message layout, the Python
    policy it must agree with and the tolerance of that comparison."""

    name: str
    files: dict[str, str]
    """File name -> C text."""
    harness_sources: tuple[str, ...]
    controller_sources: tuple[str, ...]
    layout: Layout
    python_policy: Policy
    tolerance: float
    describe: dict[str, object]

    @property
    def horizon(self) -> int:
        """Preview steps the controller is built for, and the closed loop runs with."""
        return self.layout.horizon


def _assemble(
    name: str, body: dict[str, str], layout: Layout, python_policy: Policy, tolerance: float, info: dict
) -> Controller:
    files = {
        PROTOCOL_HEADER: header_text(layout, name),
        CONTROLLER_HEADER: CONTROLLER_HEADER_TEXT,
        MAIN_SOURCE: MAIN_TEXT,
        **body,
    }
    sources = tuple(sorted(f for f in body if f.endswith(".c")))
    return Controller(name, files, (MAIN_SOURCE,), sources, layout, python_policy, tolerance, info)


NOT_PORTED_FULL: dict[str, str] = {}
"""Strategies without a full-operation port, and why (none since the full NMPC's port)."""


def not_ported(name: str, vehicle: Vehicle) -> str | None:
    """Why strategy ``name`` has no C port for ``vehicle``'s operation, or None if it has one."""
    return NOT_PORTED_FULL.get(name) if is_full(vehicle) else None


def is_full(vehicle: Vehicle) -> bool:
    """Whether ``vehicle`` runs in full-hybrid operation (the full-operation ports)."""
    return vehicle.params.operation.mode == "full"


def _nmpc_description(nmpc: NmpcPolicy, settings: NmpcSettings, lambda_origin: str) -> dict[str, object]:
    """What the C NMPC is and is not, for pil.json."""
    solver = settings.full.solver if nmpc.problem.full else settings.solver
    rescue = settings.sqp.rescue if solver in ("sqp", "sqp-c") else "none"
    return {
        "python_policy": "hevmpc.policies.nmpc.NmpcPolicy, solver sqp (qrqp), rescue none",
        "solver": "CasADi sqpmethod with qrqp, C by CasADi's CodeGenerator",
        "model": nmpc.problem.model_name,
        "horizon": nmpc.horizon,
        "seed_split_points": nmpc.settings.seed_split_points,
        "sqp_max_iterations": nmpc.settings.sqp.max_iterations,
        "lambda_origin": lambda_origin,
        "rescue": (
            "none in the settings"
            if rescue == "none"
            else f"not in C: the settings' {rescue} rescue of failed SQP steps is a C++ library, "
            "not generated code; the Python reference runs without it (sqp.rescue = none), so "
            "such steps fall back on both ends"
        ),
        "time_cap": "none in C (the Python policy's max_solve_time_s is not ported)",
    }


def _full_nmpc(vehicle: Vehicle, settings: NmpcSettings, lam: EquivalenceFactor | None) -> Controller:
    """The full-operation NMPC: schedule screening, the cheapest schedules' NLPs, the integral
    feedback, on ``lam`` or else this vehicle's lambda (``hevmpc.dp.study.nmpc_lambda``: derived
    and cached for a vehicle without a lambda file)."""
    from hevmpc.dp.study import nmpc_lambda

    origin = "given"
    if lam is None:
        lam, origin = nmpc_lambda(vehicle, None)
    nmpc = c_nmpc.python_nmpc(vehicle, settings, lam)
    f = nmpc.settings.full
    info = _nmpc_description(nmpc, settings, origin)
    info["python_policy"] = "hevmpc.policies.nmpc.NmpcPolicy, full operation, solver sqp (qrqp), rescue none"
    info |= {
        "operation": "full",
        "candidates": f.candidates,
        "engine_torque_points": f.engine_torque_points,
        "switches": f.switches,
        "lambda_integral_gain": f.lambda_integral_gain,
        "lambda_offset_limit_g": f.lambda_offset_limit_g,
        "full_solver": (
            f"the settings' [full] solver {f.solver!r} is CasADi's sqp or its generated C "
            "(sqp-c): the same NLP and iterations; the Python reference runs CasADi's sqp"
        ),
        "sqp_iterations": "summed over the NLPs of a step (one a solved schedule)",
    }
    return _assemble(
        "nmpc",
        c_nmpc.nmpc_full_files(nmpc),
        Layout(nmpc.horizon, c_nmpc.nmpc_full_state_doubles(nmpc)),
        nmpc,
        NMPC_TOLERANCE,
        info,
    )


def _full_controller(
    name: str,
    vehicle: Vehicle,
    policy_dir: Path | None,
    nmpc_settings: NmpcSettings | None,
    nmpc_lambda: EquivalenceFactor | None,
) -> Controller:
    """The full-operation ports: the rule, the DNN-MPC and the NMPC."""
    if name == "rule":
        rule = c_rule.python_rule(vehicle)
        return _assemble(
            name,
            c_rule.rule_full_controller_files(rule),
            Layout(DEFAULT_HORIZON, 0),
            rule,
            EXACT_TOLERANCE,
            {
                "python_policy": "hevmpc.policies.rule.RulePolicy, full operation (default_strategies.toml "
                "[rule.full])",
                "operation": "full",
            },
        )
    if name == "dnn":
        if policy_dir is None:
            raise InputError("strategy dnn needs a trained policy folder (--policy DIR)")
        if not is_full_policy(policy_dir):
            raise InputError(
                f"{policy_dir}: a paper-operation policy (no {MODE_DIR}/ network) on the full-operation "
                f"vehicle {vehicle.params.name!r}; train one on a full-operation dataset"
            )
        neural = c_dnn.python_dnn(vehicle, policy_dir)
        assert isinstance(neural, FullNeuralPolicy)
        horizon = max(DEFAULT_HORIZON, neural.preview_steps)
        return _assemble(
            name,
            c_dnn.dnn_full_files(neural, horizon),
            Layout(horizon, c_dnn.DNN_FULL_STATE_DOUBLES),
            neural,
            EXACT_TOLERANCE,
            {
                "python_policy": "hevmpc.policies.neural_full.FullNeuralPolicy",
                "operation": "full",
                "policy_dir": str(policy_dir),
                "features": list(neural.split.network.features),
                "hidden_layers": neural.split.network.hidden_layers,
                "mode_features": list(neural.mode.features),
                "mode_hidden_layers": neural.mode.hidden_layers,
                "network": "hevmpc export --format c (hevmpc_policy.c, hevmpc_mode.c)",
            },
        )
    if name == "nmpc":
        return _full_nmpc(vehicle, nmpc_settings or default_nmpc_settings(), nmpc_lambda)
    raise InputError(f"unknown PIL strategy {name!r} (known: {', '.join(STRATEGIES)})")


def controller(
    name: str,
    vehicle: Vehicle,
    policy_dir: Path | None = None,
    nmpc_settings: NmpcSettings | None = None,
    *,
    nmpc_lambda: EquivalenceFactor | None = None,
) -> Controller:
    """The C controller of strategy ``name`` (rule, dnn or nmpc) with its Python reference policy;
    the full-operation ports on a full-operation vehicle. The NMPC runs on ``nmpc_lambda`` if
    given, else on its default (paper: the policy's; full: the vehicle's, ``nmpc_lambda``)."""
    if is_full(vehicle):
        return _full_controller(name, vehicle, policy_dir, nmpc_settings, nmpc_lambda)
    if name == "rule":
        rule = c_rule.python_rule(vehicle)
        return _assemble(
            name,
            c_rule.rule_controller_files(rule),
            Layout(DEFAULT_HORIZON, 0),
            rule,
            EXACT_TOLERANCE,
            {"python_policy": "hevmpc.policies.rule.RulePolicy (default_strategies.toml)"},
        )
    if name == "dnn":
        if policy_dir is None:
            raise InputError("strategy dnn needs a trained policy folder (--policy DIR)")
        neural = c_dnn.python_dnn(vehicle, policy_dir)
        if not isinstance(neural, NeuralPolicy):
            raise InputError(
                f"{policy_dir}: a full-operation policy ({MODE_DIR}/ network) needs a full-operation "
                f"vehicle, not {vehicle.params.name!r}"
            )
        horizon = max(DEFAULT_HORIZON, neural.features.preview_length)
        return _assemble(
            name,
            c_dnn.dnn_files(neural, horizon),
            Layout(horizon, 0),
            neural,
            EXACT_TOLERANCE,
            {
                "python_policy": "hevmpc.policies.neural.NeuralPolicy",
                "policy_dir": str(policy_dir),
                "features": list(neural.network.features),
                "hidden_layers": neural.network.hidden_layers,
                "network": "hevmpc export --format c (hevmpc_policy.c)",
            },
        )
    if name == "nmpc":
        settings = nmpc_settings or default_nmpc_settings()
        nmpc = c_nmpc.python_nmpc(vehicle, settings, nmpc_lambda)
        return _assemble(
            name,
            c_nmpc.nmpc_files(nmpc),
            Layout(nmpc.horizon, c_nmpc.nmpc_state_doubles(nmpc)),
            nmpc,
            NMPC_TOLERANCE,
            _nmpc_description(nmpc, settings, nmpc.lambda_origin),
        )
    raise InputError(f"unknown PIL strategy {name!r} (known: {', '.join(STRATEGIES)})")
