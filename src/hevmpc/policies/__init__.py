"""Strategies: everything that maps an observation to a torque split."""

from __future__ import annotations

from collections.abc import Callable

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy, Preview
from hevmpc.policies.ecms import EcmsPolicy
from hevmpc.policies.rule import RulePolicy
from hevmpc.vehicle.vehicle import Vehicle

PolicyFactory = Callable[..., Policy]
_REGISTRY: dict[str, PolicyFactory] = {"rule": RulePolicy, "ecms": EcmsPolicy}


def register_policy(name: str, factory: PolicyFactory) -> None:
    _REGISTRY[name] = factory


def policy_names() -> list[str]:
    return sorted(_REGISTRY)


def make_policy(name: str, vehicle: Vehicle, **options: object) -> Policy:
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise InputError(f"unknown strategy {name!r} (known: {', '.join(policy_names())})") from None
    return factory(vehicle, **options)


__all__ = ["Decision", "Observation", "Policy", "Preview", "make_policy", "policy_names", "register_policy"]
