"""``--strategy dp``: the DP optimum replayed through the one simulator.

The policy solves the DP of the cycle it is given once, at construction, and at each step
re-minimises the one-step Bellman equation at the actual SOC against the stored cost-to-go
(more accurate than reading the split off the grid). On the plant model the replay is then the
DP's own forward pass, step for step; on the control-oriented model it is that model's optimum
applied to the plant.
"""

from __future__ import annotations

import math

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.model import TRACTION
from hevmpc.dp.settings import DpSettings
from hevmpc.dp.solver import NO_DECISION, DpProblem, DpResult
from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.vehicle.vehicle import Vehicle

_NO_EFFECT = Decision(0.0)
"""Braking and standstill: the plant ignores u."""
_ENGINE_ONLY = Decision(1.0, fallback=True)


class DpPolicy(Policy):
    """Replays the DP optimum of one cycle in the simulator (it refuses another cycle)."""

    name = "dp"

    def __init__(
        self,
        vehicle: Vehicle,
        cycle: Cycle | None = None,
        soc0: float | None = None,
        settings: DpSettings | None = None,
        *,
        problem: DpProblem | None = None,
        result: DpResult | None = None,
    ) -> None:
        super().__init__(vehicle)
        if problem is None:
            if cycle is None:
                raise InputError("the dp strategy needs the cycle it optimises (--cycle)")
            problem = DpProblem(vehicle, cycle, settings)
        self.problem = problem
        self.result = result if result is not None else problem.solve(soc0)
        r = self.result
        self._kind = problem.tables.kind.tolist()
        self._td = problem.tables.demand_torque_nm.tolist()
        self._split = problem.tables.split.tolist()
        self._rows = [
            (r.cost_to_go_g[k], float(r.boundary_soc[k]), float(r.boundary_cost_g[k]))
            for k in range(len(r.cost_to_go_g))
        ]

    def decide(self, obs: Observation) -> Decision:
        """The split minimising the one-step Bellman equation at the actual SOC against the stored
        cost-to-go; engine only (a fallback) where no split is feasible. A step that differs from the
        solved cycle raises ``InputError``."""
        k = obs.step
        if k >= len(self._kind) or not math.isclose(
            obs.demand_torque_nm, self._td[k], rel_tol=1e-9, abs_tol=1e-9
        ):
            raise InputError(
                f"the dp strategy was solved for cycle {self.problem.cycle.name!r}; "
                f"step {k} of the simulated cycle differs from it"
            )
        if self._kind[k] != TRACTION:
            return _NO_EFFECT
        j_next = self.problem.interpolant(*self._rows[k + 1])
        index, _ = self.problem.best_split(k, obs.soc, j_next)
        if index == NO_DECISION:
            return _ENGINE_ONLY
        return Decision(self._split[k][index])

    def describe(self) -> dict[str, object]:
        """Name, cycle, target SOC and the DP's settings without those of the lambda fit."""
        s = self.problem.settings
        return {
            "name": self.name,
            "cycle": self.problem.cycle.name,
            "soc_target": self.result.soc_target,
            **s.model_dump(
                exclude={
                    "lambda_form",
                    "lambda_method",
                    "lambda_restoring_slope_g",
                    "lambda_fit_soc_range",
                    "lambda_min_valid_fraction",
                }
            ),
        }


def dp_policy(
    vehicle: Vehicle, cycle: Cycle | None = None, soc0: float | None = None, **options: object
) -> Policy:
    """``--strategy dp`` for any vehicle: the paper operation's ``DpPolicy``, or ``FullDpPolicy``
    (SOC x engine state) for a vehicle in full operation."""
    if vehicle.params.operation.mode == "full":
        from hevmpc.dp.full import FullDpPolicy

        return FullDpPolicy(vehicle, cycle, soc0, **options)  # type: ignore[arg-type]
    return DpPolicy(vehicle, cycle, soc0, **options)  # type: ignore[arg-type]
