"""The full-operation NMPC's engine-state schedule by one mixed-integer NLP a step
(``[full] search = "bonmin"``), or by its relaxation and sum-up rounding (``"relaxed"``).

The default search (``nmpc_full.ScheduleSearch``) enumerates the schedules with at most one
switch and screens them on the maps. This one poses the whole horizon as one mixed-integer NLP
and hands it to CasADi's bonmin (nonlinear branch and bound over IPOPT): per step k a binary
engine state e_k, the split u_k, the SOC; the engine-on stage is the NLP's (``NmpcProblem.
stage_function``) with the engine's torque u_k Td e_k and the motor's the rest, so e_k = 0 is the
motor alone and e_k = 1 the paper's stage with u's full-operation bounds (e_k lo <= u_k <= e_k hi).
A start s_k >= e_k - e_(k-1) (relaxed to [0, 1]: its cost makes it integral) costs its fuel, an
engine on while braking its idling; the engine is off at standstill, on where the motor alone
cannot drive, and a start holds it on for the minimum on-time while the car moves (and a running
engine for the steps it still owes). Any number of switches is admissible. The schedule it finds
is handed back as the only candidate, so the policy solves that schedule's NLP as usual (warm
start, acceptance, fallbacks): the search differs, nothing else. Where bonmin fails (it throws
where a random restart point makes the model NaN) or its schedule is not the plant's, the step
takes the screened search's schedules, counted in ``rescues``.

``relaxed`` solves the same NLP with e_k in [0, 1] by IPOPT and rounds it step by step
(``dwell_sum_up_rounding``: the sum-up rounding of Sager et al. with the plant's dwell rules).

Both are alternatives measured against the screened enumeration (docs/nmpc.md, "Full operation"),
Python only: the C generation and the PIL port the screened search.
"""

from __future__ import annotations

import math
import os
import sys
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from hevmpc.policies.base import Observation
from hevmpc.policies.nmpc_full import Schedule, ScheduleSearch
from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS, FloatArray, NmpcProblem, StageData
from hevmpc.vehicle.vehicle import Vehicle

BONMIN_OPTIONS: dict[str, Any] = {
    "algorithm": "B-BB",  # nonlinear branch and bound: the one of bonmin's meant for nonconvex NLPs
    "random_generator_seed": 1,  # its random restarts (``[full] bonmin_resolves``): repeatable
    "print_level": 0,  # its IPOPT subproblems'
    "sb": "yes",
}
"""bonmin's options through CasADi. Its node log ignores them: ``_quiet`` silences it."""


@contextmanager
def _quiet() -> Iterator[None]:
    """Standard output closed at the file descriptor (bonmin's node log is C++ printing)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


_DRIVE_TORQUE, _MOTOR_ONLY, _DRIVING, _MOVING, _BRAKING = (
    STAGE_PARAMETERS.index(name)
    for name in ("drive_torque_nm", "motor_only_torque_nm", "driving", "moving", "braking")
)


class MinlpScheduleSearch(ScheduleSearch):
    """The engine-state schedule of one step by bonmin, or by the relaxation and its rounding
    (module docstring)."""

    def __init__(
        self,
        vehicle: Vehicle,
        problem: NmpcProblem,
        engine_torque_points: int,
        min_interval: float,
        resolves: int,
        method: Literal["bonmin", "relaxed"] = "bonmin",
    ) -> None:
        super().__init__(vehicle, problem.model, problem.equivalence_factor, engine_torque_points)
        self.method = method
        self.problem = problem
        self.min_interval = min_interval
        self.resolves = resolves
        self._n = problem.horizon
        self._solver, self._layout = self._build()
        self._x0: FloatArray | None = None
        self.rescues: Counter[str] = Counter()
        """Searches of this drive that fell back to the screened one, by reason."""

    def _build(self) -> tuple[ca.Function, dict[str, slice]]:
        p, n = self.problem, self._n
        stage = p.stage_function()
        lam = p.equivalence_factor
        params = ca.SX.sym("p", len(STAGE_PARAMETERS), n)  # the all-engine-on stage data
        u_lo, u_hi = ca.SX.sym("u_lo", n), ca.SX.sym("u_hi", n)
        on_before, offset = ca.SX.sym("on_before"), ca.SX.sym("lambda_offset_g")
        soc = ca.SX.sym("soc", n + 1)
        u, e, s = ca.SX.sym("u", n), ca.SX.sym("e", n), ca.SX.sym("s", n)
        soc_floor = p.soc_lower + p.soc_bounds.lower_backoff
        cost = ca.SX(0)
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []

        def row(expr: ca.SX, lo: float, hi: float) -> None:
            g.append(expr)
            lbg.append(lo)
            ubg.append(hi)

        for k in range(n):
            col = params[:, k]
            td_on = col[_DRIVE_TORQUE]  # the demand on traction steps, 0 elsewhere
            pk = ca.vertcat(
                *(
                    td_on * e[k]
                    if i == _DRIVE_TORQUE
                    else col[i] + td_on * (1 - e[k])
                    if i == _MOTOR_ONLY
                    else col[i] * e[k]
                    if i == _DRIVING
                    else col[i]
                    for i in range(len(STAGE_PARAMETERS))
                )
            )
            soc_next, fuel_g, power = stage(soc[k], u[k], pk)
            idle = 1 - pk[_DRIVING]
            cost += fuel_g + (lam(soc[k]) + offset) * (soc_next - soc[k])
            cost += p.idle_split_weight_g * idle * u[k] * u[k]
            cost += self.start_fuel_g * s[k] + self.idle_fuel_g * col[_BRAKING] * e[k]
            if p.soft:
                shortfall = ca.fmax(soc_floor - soc[k + 1], 0)
                cost += p.soc_bounds.penalty_g * shortfall * shortfall
            row(soc[k + 1] - soc_next, 0.0, 0.0)
            row(power / p.power_limit_w, -math.inf, 1.0)
            # engine off: u = 0; on: within the engine-on bounds
            row(u[k] - e[k] * u_hi[k], -math.inf, 0.0)
            row(u[k] - e[k] * u_lo[k], 0.0, math.inf)
            row(s[k] - e[k] + (e[k - 1] if k else on_before), 0.0, math.inf)
            # a start at k holds the engine on while the car moves, for the minimum on-time
            chain = ca.SX(1)
            for j in range(k + 1, min(n, k + self.min_on_steps)):
                chain = chain * params[_MOVING, j]
                row(e[j] - s[k] * chain, 0.0, math.inf)
        x = ca.vertcat(soc, u, e, s)
        layout = {"soc": slice(0, n + 1), "u": slice(n + 1, 2 * n + 1), "e": slice(2 * n + 1, 3 * n + 1)}
        layout["s"] = slice(3 * n + 1, 4 * n + 1)
        nlp_p = ca.vertcat(ca.vec(params), u_lo, u_hi, on_before, offset)
        nlp = {"x": x, "p": nlp_p, "f": cost, "g": ca.vertcat(*g)}
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        options: dict[str, Any] = {"expand": True, "print_time": False}
        if self.method == "relaxed":
            options["ipopt"] = {"print_level": 0, "sb": "yes"}
            return ca.nlpsol("nmpc_relaxed", "ipopt", nlp, options), layout
        options["discrete"] = [False] * (2 * n + 1) + [True] * n + [False] * n
        resolves = {"num_resolve_at_root": self.resolves, "num_resolve_at_node": self.resolves}
        options["bonmin"] = BONMIN_OPTIONS | resolves
        return ca.nlpsol("nmpc_minlp", "bonmin", nlp, options), layout

    def schedules(self, obs: Observation, lambda_offset_g: float = 0.0) -> list[Schedule]:
        """bonmin's (or the rounded relaxation's) schedule from ``obs`` as the only candidate; the
        screened search's where it finds none the plant admits."""
        n, pv = self._n, obs.preview
        on_all = StageData.for_schedule(pv, n, self.min_interval, np.ones(n, dtype=bool), lambda_offset_g)
        rules = self.rules(obs)
        moving, driving, hold = rules.moving, rules.driving, rules.hold_steps
        e_lo = np.where(driving & ~rules.off_ok, 1.0, 0.0)
        e_hi = np.where(moving, 1.0, 0.0)
        run = np.cumprod(moving)  # the steps before the car's first stop
        e_lo[: min(hold, n)] = np.maximum(e_lo[: min(hold, n)], run[: min(hold, n)])
        p, lay = self.problem, self._layout
        soc_floor = p.soc_lower + p.soc_bounds.lower_backoff
        lbx = np.zeros(4 * n + 1)
        ubx = np.ones(4 * n + 1)
        lbx[lay["soc"]] = soc_floor - (p.soc_bounds.max_violation if p.soft else 0.0)
        ubx[lay["soc"]] = p.soc_upper
        lbx[0] = ubx[0] = obs.soc
        lbx[lay["u"]], ubx[lay["u"]] = 0.0, np.maximum(on_all.u_upper, 1.0)
        lbx[lay["e"]], ubx[lay["e"]] = e_lo, e_hi
        x0 = self._guess(obs.soc, on_all, e_lo, e_hi)
        params = np.concatenate(
            [
                on_all.parameters.ravel(order="F"),
                np.where(driving, on_all.u_lower, 0.0),
                np.where(driving, on_all.u_upper, 1.0),
                [1.0 if rules.on_now else 0.0, lambda_offset_g],
            ]
        )
        try:
            with _quiet():
                result = self._solver(x0=x0, p=params, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        except RuntimeError:  # bonmin throws where a restart point's model evaluates to NaN
            return self._rescue(obs, lambda_offset_g, f"{self.method}-error")
        stats = self._solver.stats()
        if not stats["success"]:
            return self._rescue(obs, lambda_offset_g, str(stats["return_status"]))
        x = np.asarray(result["x"], dtype=float).ravel()
        self._x0 = x
        if self.method == "relaxed":
            eff = dwell_sum_up_rounding(x[lay["e"]], e_lo, moving, self.min_on_steps, rules.on_now, hold)
        else:
            eff = (x[lay["e"]] > 0.5) & moving
        starts = rules.starts(eff)
        if starts is None:
            return self._rescue(obs, lambda_offset_g, "inadmissible")
        idle_steps = int(np.count_nonzero(eff & ~driving))
        return [Schedule(eff, starts, idle_steps, float(result["f"]))]

    def reset(self) -> None:
        """A new drive: no warm start, no rescues."""
        self._x0 = None
        self.rescues.clear()

    def _rescue(self, obs: Observation, lambda_offset_g: float, reason: str) -> list[Schedule]:
        """Where bonmin finds no schedule the plant admits: the screened search's (counted)."""
        self._x0 = None
        self.rescues[reason] += 1
        return super().schedules(obs, lambda_offset_g)

    def _guess(self, soc: float, on_all: StageData, e_lo: FloatArray, e_hi: FloatArray) -> FloatArray:
        """The last solution shifted by one step, within this step's bounds; a cold start holds
        the SOC, the engine on where it may be, the split in the middle of its bounds."""
        n, lay = self._n, self._layout
        if self._x0 is None:
            x = np.zeros(4 * n + 1)
            x[lay["soc"]] = soc
            x[lay["e"]] = e_hi
            x[lay["u"]] = 0.5 * (on_all.u_lower + on_all.u_upper) * e_hi
        else:
            x = self._x0.copy()
            for part in ("u", "e", "s"):
                v = x[lay[part]]
                x[lay[part]] = np.concatenate([v[1:], v[-1:]])
            v = x[lay["soc"]]
            x[lay["soc"]] = np.concatenate([[soc], v[2:], v[-1:]])
        x[lay["e"]] = np.clip(np.round(x[lay["e"]]), e_lo, e_hi)
        return x


def dwell_sum_up_rounding(
    relaxed: FloatArray,
    must_run: FloatArray,
    moving: NDArray[np.bool_],
    min_on_steps: int,
    on_now: bool,
    hold_steps: int,
) -> NDArray[np.bool_]:
    """Sum-up rounding of a relaxed engine state with the plant's dwell rules: step by step the
    engine runs where the relaxed state's sum so far exceeds the rounded one's by half a step, or
    where it must (``must_run``: the motor alone cannot drive), or where a running engine owes its
    minimum on-time; off at standstill (a stop stops it)."""
    out = np.zeros(relaxed.shape[0], dtype=bool)
    on, ran = on_now, (min_on_steps - hold_steps) if on_now else 0
    deficit = 0.0
    for k in range(relaxed.shape[0]):
        if not moving[k]:
            on, ran = False, 0
            continue
        deficit += float(relaxed[k])
        run = deficit >= 0.5 or must_run[k] >= 1.0 or (on and ran < min_on_steps)
        if run:
            ran = ran + 1 if on else 1
            deficit -= 1.0
        else:
            ran = 0
        on = out[k] = run
    return out
