"""hevmpc: optimal energy management of a parallel hybrid electric vehicle.

The public API, loaded on first use (``import hevmpc`` imports neither CasADi nor PyTorch)::

    from hevmpc import Vehicle, standard_cycle, make_policy, simulate, dp_reference

    vehicle = Vehicle.default()
    cycle = standard_cycle("udds")
    trajectory = simulate(cycle, make_policy("nmpc", vehicle))
    reference = dp_reference(vehicle, cycle, trajectory.soc_initial, trajectory.soc_final)
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("hevmpc")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

_EXPORTS: dict[str, str] = {
    # the plant and the drives
    "Vehicle": "hevmpc.vehicle.vehicle",
    "Cycle": "hevmpc.cycles.cycle",
    "standard_cycle": "hevmpc.cycles.standard",
    "resolve_cycle": "hevmpc.cycles.registry",
    # strategies and the one simulator
    "make_policy": "hevmpc.policies",
    "policy_names": "hevmpc.policies",
    "Policy": "hevmpc.policies.base",
    "Observation": "hevmpc.policies.base",
    "Decision": "hevmpc.policies.base",
    "RulePolicy": "hevmpc.policies.rule",
    "EcmsPolicy": "hevmpc.policies.ecms",
    "AecmsPolicy": "hevmpc.policies.aecms",
    "NmpcPolicy": "hevmpc.policies.nmpc",
    "NeuralPolicy": "hevmpc.policies.neural",
    "simulate": "hevmpc.sim.simulator",
    "Trajectory": "hevmpc.sim.trajectory",
    # the optimum and the fair comparison
    "solve_dp": "hevmpc.dp.solver",
    "DpProblem": "hevmpc.dp.solver",
    "DpPolicy": "hevmpc.dp.policy",
    "dp_reference": "hevmpc.dp.reference",
    "EquivalenceFactor": "hevmpc.policies.equivalence",
    "InputError": "hevmpc.errors",
}

__all__ = [
    "AecmsPolicy",
    "Cycle",
    "Decision",
    "DpPolicy",
    "DpProblem",
    "EcmsPolicy",
    "EquivalenceFactor",
    "InputError",
    "NeuralPolicy",
    "NmpcPolicy",
    "Observation",
    "Policy",
    "RulePolicy",
    "Trajectory",
    "Vehicle",
    "__version__",
    "dp_reference",
    "make_policy",
    "policy_names",
    "resolve_cycle",
    "simulate",
    "solve_dp",
    "standard_cycle",
]


def __getattr__(name: str) -> Any:
    """Import a public name's module on first use."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'hevmpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:
    from hevmpc.cycles.cycle import Cycle
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.cycles.standard import standard_cycle
    from hevmpc.dp.policy import DpPolicy
    from hevmpc.dp.reference import dp_reference
    from hevmpc.dp.solver import DpProblem, solve_dp
    from hevmpc.errors import InputError
    from hevmpc.policies import make_policy, policy_names
    from hevmpc.policies.aecms import AecmsPolicy
    from hevmpc.policies.base import Decision, Observation, Policy
    from hevmpc.policies.ecms import EcmsPolicy
    from hevmpc.policies.equivalence import EquivalenceFactor
    from hevmpc.policies.neural import NeuralPolicy
    from hevmpc.policies.nmpc import NmpcPolicy
    from hevmpc.policies.rule import RulePolicy
    from hevmpc.sim.simulator import simulate
    from hevmpc.sim.trajectory import Trajectory
    from hevmpc.vehicle.vehicle import Vehicle
