"""Strategies: everything that maps an observation to a torque split.

Strategies are found by name; heavy ones (NMPC with CasADi, the network) are imported only when
asked for.
"""

from __future__ import annotations

import importlib

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy, Preview
from hevmpc.vehicle.vehicle import Vehicle

_REGISTRY: dict[str, str] = {
    "rule": "hevmpc.policies.rule:RulePolicy",
    "ecms": "hevmpc.policies.ecms:EcmsPolicy",
    "aecms": "hevmpc.policies.aecms:AecmsPolicy",
    "nmpc": "hevmpc.policies.nmpc:NmpcPolicy",
    "dnn": "hevmpc.policies.neural_full:dnn_policy",
    "dp": "hevmpc.dp.policy:dp_policy",
}


def policy_names() -> list[str]:
    """The strategies ``make_policy`` knows, in the report's order."""
    return list(_REGISTRY)


def make_policy(name: str, vehicle: Vehicle, **options: object) -> Policy:
    """Build a strategy by name: ``rule``, ``ecms``, ``aecms``, ``nmpc`` (``horizon``, ``lambda_file``),
    ``dnn`` (``policy_dir``, ``horizon``) or ``dp`` (``cycle``, ``soc0``)."""
    try:
        target = _REGISTRY[name]
    except KeyError:
        raise InputError(f"unknown strategy {name!r} (known: {', '.join(policy_names())})") from None
    module_name, attr = target.split(":")
    factory = getattr(importlib.import_module(module_name), attr)
    return factory(vehicle, **options)


__all__ = ["Decision", "Observation", "Policy", "Preview", "make_policy", "policy_names"]
