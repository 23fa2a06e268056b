"""Scoring a policy of the environment: per drive its fuel, final SOC, J1711 NEC, the gap to the
DP held to the same final SOC, and the share of the DP's saving over the rule that it captures.

The share compares gaps at each run's own final SOC (SPEC "Fair comparison"): with
``gap = fuel / dp_eq_fuel - 1`` for the policy and for the rule on the same drive from the same
SOC, ``dp_saving_captured_pct = 100 x (1 - gap_policy / gap_rule)``: 100 % is the DP, 0 % the
rule, negative worse than the rule (None where the rule has no gap to close or a reference is
missing).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.reference import DpReference, dp_references
from hevmpc.dp.settings import DpSettings
from hevmpc.envs.env import DEFAULT_SOC0, HevEnergyEnv
from hevmpc.preview import PERFECT, Forecaster
from hevmpc.sim.simulator import DEFAULT_HORIZON, simulate
from hevmpc.vehicle.vehicle import Vehicle


@dataclass(frozen=True)
class CycleScore:
    """One drive's score (``evaluate``)."""

    cycle: str
    fuel_kg: float
    soc_final: float
    nec_pct: float | None
    """SAE J1711 net energy change, % of the fuel energy (``hevmpc.sim.trajectory``)."""
    charge_sustaining: bool
    violations: int
    """Steps the plant overrode the request (``info["violation"]``)."""
    reward: float
    """The episode's return, g."""
    dp_eq_fuel_kg: float | None
    """The DP optimum of the drive from the same SOC, held to the policy's final SOC."""
    vs_dp_eq_pct: float | None
    rule_fuel_kg: float
    rule_vs_dp_eq_pct: float | None
    dp_saving_captured_pct: float | None
    summary: dict[str, Any]
    """The episode's ``summary.json`` keys (``info["summary"]``) with the DP reference's."""


def _gap_pct(fuel_kg: float, reference: DpReference | None) -> float | None:
    return None if reference is None else 100.0 * (fuel_kg / reference.fuel_kg - 1.0)


def _as_action_fn(policy: Any) -> Callable[[np.ndarray], Any]:
    """A callable obs -> action, or a Stable-Baselines3 model (``predict(obs, deterministic=True)``)."""
    predict = getattr(policy, "predict", None)
    if callable(predict):
        return lambda obs: predict(obs, deterministic=True)[0]
    if callable(policy):
        return policy
    raise TypeError(f"policy {policy!r}: neither a callable obs -> action nor a model with .predict")


def evaluate(
    policy: Any,
    cycles: str | Sequence[str | Path | Cycle] = "untrained",
    *,
    vehicle: Vehicle | str | Path = "paper",
    horizon: int = DEFAULT_HORIZON,
    soc0: float = DEFAULT_SOC0,
    dp_settings: DpSettings | None = None,
    preview: str | Forecaster = PERFECT,
) -> list[CycleScore]:
    """Run ``policy`` (a callable obs -> action or an SB3 model) through ``HevEnergyEnv`` on each
    drive of ``cycles`` from ``soc0`` (the observation's preview: ``preview``), and score it
    against the rule and the DP (module docstring)."""
    from hevmpc.policies import make_policy

    env = HevEnergyEnv(vehicle=vehicle, cycles=cycles, horizon=horizon, soc0=soc0, preview=preview)
    act = _as_action_fn(policy)
    rule = make_policy("rule", env.vehicle)
    scores = []
    for i, cycle in enumerate(env.cycles):
        obs, _ = env.reset(options={"cycle": i})
        total, terminated = 0.0, False
        info: dict[str, Any] = {}
        while not terminated:
            obs, reward, terminated, _, info = env.step(np.asarray(act(obs), dtype=float))
            total += reward
        summary = info["summary"]
        rule_run = simulate(cycle, rule, soc0=soc0, vehicle=env.vehicle)
        ref, rule_ref = dp_references(
            env.vehicle, cycle, soc0, [summary["soc_final"], rule_run.soc_final], settings=dp_settings
        )
        gap, rule_gap = _gap_pct(summary["fuel_kg"], ref), _gap_pct(rule_run.fuel_kg, rule_ref)
        captured = None if gap is None or rule_gap is None or rule_gap <= 0 else 100.0 * (1 - gap / rule_gap)
        if ref is not None:
            summary = {**summary, **ref.keys(summary["fuel_kg"])}
        scores.append(
            CycleScore(
                cycle=cycle.name,
                fuel_kg=summary["fuel_kg"],
                soc_final=summary["soc_final"],
                nec_pct=summary["nec_pct"],
                charge_sustaining=summary["charge_sustaining"],
                violations=summary["constraint_violations"],
                reward=total,
                dp_eq_fuel_kg=None if ref is None else ref.fuel_kg,
                vs_dp_eq_pct=gap,
                rule_fuel_kg=rule_run.fuel_kg,
                rule_vs_dp_eq_pct=rule_gap,
                dp_saving_captured_pct=captured,
                summary=summary,
            )
        )
    return scores
