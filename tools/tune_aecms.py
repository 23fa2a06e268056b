"""Tune the adaptive ECMS (``--strategy aecms``) on the default route's trained drives, then
evaluate it, untouched, on drives and cycles it never saw.

The law (``hevmpc.policies.aecms``): s = clamp(s0 + kp e + ki * integral of e dt, s_min, s_max),
e = SOC_ref - SOC. What this script does, in order:

1. Clamp range [s_min, s_max]: the range of s over which s changes any decision. ECMS with a
   constant s is asked for the split at every tenth traction step of the trained drives (run from
   SOC 0.45, 0.6 and 0.75); s_min is the largest s whose splits all equal those of s = 0, s_max the
   smallest whose splits all equal those of s = 10 (grid 0.05). Clamping there changes no
   decision; it only stops the integrator winding up (it holds while s sits at a clamp).
2. The fuel of each (s0, kp, ki) is judged as SPEC "Fair comparison" ranks strategies: against
   the DP held to the run's own final SOC. For each trained drive the DP (plant model, hard final
   SOC) is solved once for final targets 0.53, 0.54, ..., 0.67 from SOC 0.6 and interpolated
   linearly (the DP fuel is smooth and near-linear in the target; a run ending outside the table
   is 2 % NEC away, far from charge-sustaining). The objective is the total excess fuel over the
   trained drives, sum(fuel - dp_fuel(soc_final)): raw fuel alone would reward ending every drive
   as low as J1711 allows, which is spending the battery, not saving fuel.
3. Constraints, on every trained drive: from SOC 0.6, J1711 net energy change |NEC| <= 0.5 %
   (half the standard's 1 %, so unseen drives have room; NEC = 100 C int(Voc dSOC) /
   (fuel_kg LHV)); from SOC 0.45 and 0.75, the final SOC recovers at least half of the start's
   distance to SOC_ref.
4. Search: a coarse grid over s0 x kp x ki, then a compass search (steps halved on failure)
   from the best feasible point.
5. ``--evaluate``: the shipped ``[aecms]`` settings on the trained drives (for the record), the
   untrained built-in drives and udds, hwfet, wltc3, nedc, from SOC 0.6: fuel, final SOC, NEC and
   the gap to the DP solved exactly at the run's final SOC, beside ECMS (``make_policy("ecms")``)
   judged the same way. Nothing here feeds back into the values.

The chosen values are written into ``src/hevmpc/policies/default_strategies.toml`` by hand.

``--vehicle full`` does the same for full-hybrid operation (``[aecms.full]``, ``[rule.full]``,
``[ecms.full]``), on the same six trained drives only: the reference is the full DP
(``hevmpc.dp.full``, the fair reference's settings: 401 x 101, final SOC by a x10 penalty)
solved for targets 0.56 .. 0.64 and interpolated on the DP's own final SOC; the clamp range is the
shipped ``[aecms.full]`` one (not searched); the rule's parameters are searched on a coarse grid
with the same objective and NEC constraint (``--rule``); ECMS's s0 is bisected to end UDDS (its
reference cycle, as in the paper's operation) at the SOC it started from (``--ecms``).

``--vehicle full --oracle`` bounds what the A-ECMS's adaptation of s could ever buy: the oracle
constant-s ECMS, the full-operation A-ECMS with kp = ki = 0 (s = s0 throughout; the start, stop
and braking idle shares and the clamp as shipped) with s0 chosen per drive in hindsight. On the
trained and untrained route drives, udds and wltc3, from SOC 0.6, s0 runs over a coarse grid
(``ORACLE_S0``, widened while the best point is on its edge), then a fine one around the best
(``ORACLE_REFINE_STEP``), then bisections where the NEC jumps across J1711's band; every run is
judged against the full DP held exactly to its own final SOC (``dp_reference``, cached on disk,
not the interpolated table). Per drive: the s0 of least gap, the s0 of least gap among those that
end charge-sustaining (|NEC| <= 1 %), the shipped A-ECMS (its PI law) and the DP's own run
(``make_policy("dp")``, for its starts); a markdown table with the means per set.

    .venv/bin/python tools/tune_aecms.py              # tune (about 5 minutes on one core)
    .venv/bin/python tools/tune_aecms.py --evaluate   # evaluate the shipped values
    .venv/bin/python tools/tune_aecms.py --vehicle full [--rule | --ecms]
    .venv/bin/python tools/tune_aecms.py --vehicle full --evaluate   # docs/strategies.md's table
    .venv/bin/python tools/tune_aecms.py --vehicle full --sweep      # the DP's start-cost sweep
    .venv/bin/python tools/tune_aecms.py --vehicle full --strategy-sweep  # ECMS's and A-ECMS's
    .venv/bin/python tools/tune_aecms.py --vehicle full --oracle     # the oracle constant s
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.registry import resolve_cycle
from hevmpc.cycles.route import list_builtin_drives
from hevmpc.cycles.standard import STANDARD_CYCLE_NAMES
from hevmpc.dp.reference import dp_reference, dp_references
from hevmpc.dp.settings import DpSettings, default_dp_settings, with_overrides
from hevmpc.dp.solver import solve_dp
from hevmpc.policies import make_policy
from hevmpc.policies.aecms import AecmsPolicy
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.ecms import EcmsPolicy
from hevmpc.policies.rule import RulePolicy
from hevmpc.policies.settings import AecmsSettings, RuleFullSettings, default_settings
from hevmpc.sim.simulator import simulate
from hevmpc.sim.trajectory import Trajectory
from hevmpc.vehicle.registry import resolve_vehicle
from hevmpc.vehicle.vehicle import Vehicle

SOC_START = 0.6
RETURN_STARTS = (0.45, 0.75)
RETURN_SHARE = 0.5
"""From each return start the final SOC must close at least this share of the gap to SOC_ref."""
NEC_TUNING_LIMIT_PCT = 0.5
"""Half of J1711's 1 %: the margin left for drives the tuning never saw."""
J1711_LIMIT_PCT = 1.0
DP_TARGETS = np.round(np.arange(0.53, 0.6701, 0.01), 3)
CLAMP_GRID = np.round(np.arange(0.0, 10.0001, 0.05), 3)
CLAMP_STEP_STRIDE = 10
"""Every tenth traction step (some 900) keeps the clamp search to a minute."""
COARSE_S0 = np.round(np.arange(1.8, 2.601, 0.1), 3)
COARSE_KP = (2.5, 5.0, 10.0, 20.0, 40.0)
COARSE_KI = (0.0, 0.003, 0.01, 0.03)
COMPASS_STEPS = (0.05, 0.5, 0.003)
"""Initial compass steps: s0 (linear), log2 kp, ki (linear, 1/s)."""
COMPASS_MIN_S0_STEP = 0.005


def trained_drive_names() -> list[str]:
    return [str(d["name"]) for d in list_builtin_drives() if str(d["name"]).startswith("route-trained-")]


def untrained_drive_names() -> list[str]:
    return [str(d["name"]) for d in list_builtin_drives() if str(d["name"]).startswith("route-untrained-")]


def nec_pct(vehicle: Vehicle, trajectory: Trajectory) -> float:
    """SAE J1711 net energy change of a run, from its summary when it has one."""
    summary = trajectory.summary()
    if summary.get("nec_pct") is not None:
        return float(summary["nec_pct"])
    grid = np.linspace(trajectory.soc_initial, trajectory.soc_final, 65)
    energy_j = vehicle.battery.capacity_as * float(np.trapezoid(vehicle.battery.voc(grid), grid))
    return 100.0 * energy_j / (trajectory.fuel_kg * vehicle.params.engine.lower_heating_value_jpkg)


def hard_dp_settings() -> DpSettings:
    return with_overrides(default_dp_settings(), final_soc_method="hard")


# -- 1. clamp range -------------------------------------------------------------------------------


class _Recorder(EcmsPolicy):
    """ECMS that keeps the traction observations it was asked about."""

    def __init__(self, vehicle: Vehicle) -> None:
        super().__init__(vehicle)
        self.seen: list[Observation] = []

    def decide(self, obs: Observation) -> Decision:
        if obs.moving and obs.demand_torque_nm > 0:
            self.seen.append(obs)
        return super().decide(obs)


def decision_relevant_range(vehicle: Vehicle, drives: Sequence[Cycle]) -> tuple[float, float]:
    observations: list[Observation] = []
    for drive, soc0 in itertools.product(drives, (RETURN_STARTS[0], SOC_START, RETURN_STARTS[1])):
        recorder = _Recorder(vehicle)
        simulate(drive, recorder, soc0=soc0)
        observations += recorder.seen[::CLAMP_STEP_STRIDE]
    base = default_settings().ecms.model_copy(update={"soc_feedback_gain": 0.0})
    splits = np.array(
        [
            [p.decide(o).u for o in observations]
            for p in (
                EcmsPolicy(vehicle, base.model_copy(update={"equivalence_factor": float(s)}))
                for s in CLAMP_GRID
            )
        ]
    )
    same_as_low = np.all(splits == splits[0], axis=1)
    same_as_high = np.all(splits == splits[-1], axis=1)
    print(f"clamp range from {len(observations)} traction steps of {len(drives)} drives x 3 starts")
    return float(CLAMP_GRID[same_as_low].max()), float(CLAMP_GRID[same_as_high].min())


# -- 2. DP fuel at a final SOC --------------------------------------------------------------------


class DpFuelTable:
    """DP fuel (kg) of each drive from SOC 0.6 as a function of the final SOC it is held to."""

    def __init__(self, vehicle: Vehicle, drives: dict[str, Cycle]) -> None:
        settings = hard_dp_settings()
        self.fuel_kg = {
            name: np.array(
                [
                    solve_dp(vehicle, cycle, soc0=SOC_START, soc_target=float(t), settings=settings).fuel_kg
                    for t in DP_TARGETS
                ]
            )
            for name, cycle in drives.items()
        }

    def __call__(self, name: str, soc_final: float) -> float:
        if not DP_TARGETS[0] <= soc_final <= DP_TARGETS[-1]:
            return math.nan
        return float(np.interp(soc_final, DP_TARGETS, self.fuel_kg[name]))


# -- 3. one candidate -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Candidate:
    s0: float
    kp: float
    ki: float


@dataclass
class Score:
    candidate: Candidate
    fuel_kg: float
    excess_kg: float
    """Sum over the trained drives of fuel - DP fuel at the run's final SOC."""
    nec_pct: list[float]
    feasible: bool
    returns: list[float] | None = None
    """Per return start and drive: share of the start's distance to SOC_ref closed."""

    @property
    def total_gap_pct(self) -> float:
        return 100.0 * self.excess_kg / (self.fuel_kg - self.excess_kg)


class Tuner:
    def __init__(
        self, vehicle: Vehicle, drives: dict[str, Cycle], base: AecmsSettings, dp: DpFuelTable
    ) -> None:
        self.vehicle, self.drives, self.base, self.dp = vehicle, drives, base, dp
        self.scores: dict[Candidate, Score] = {}

    def settings(self, c: Candidate) -> AecmsSettings:
        update = {"equivalence_factor": c.s0, "soc_feedback_gain": c.kp, "soc_integral_gain_per_s": c.ki}
        return self.base.model_copy(update=update)

    def score(self, c: Candidate) -> Score:
        if c in self.scores:
            return self.scores[c]
        policy = AecmsPolicy(self.vehicle, self.settings(c))
        fuel = excess = 0.0
        necs = []
        for name, cycle in self.drives.items():
            t = simulate(cycle, policy, soc0=SOC_START)
            fuel += t.fuel_kg
            excess += t.fuel_kg - self.dp(name, t.soc_final)
            necs.append(nec_pct(self.vehicle, t))
        feasible = math.isfinite(excess) and max(abs(n) for n in necs) <= NEC_TUNING_LIMIT_PCT
        score = Score(c, fuel, excess if math.isfinite(excess) else math.inf, necs, feasible)
        self.scores[c] = score
        return score

    def returns_toward_reference(self, score: Score) -> bool:
        """The secondary check, run only on a point that would become the best."""
        if score.returns is None:
            policy = AecmsPolicy(self.vehicle, self.settings(score.candidate))
            soc_ref = self.vehicle.params.battery.soc_reference
            score.returns = [
                1.0 - abs(simulate(cycle, policy, soc0=soc0).soc_final - soc_ref) / abs(soc0 - soc_ref)
                for soc0, cycle in itertools.product(RETURN_STARTS, self.drives.values())
            ]
        return min(score.returns) >= RETURN_SHARE

    def better(self, score: Score, best: Score | None) -> bool:
        if not score.feasible or (best is not None and score.excess_kg >= best.excess_kg):
            return False
        return self.returns_toward_reference(score)

    def grid(self, candidates: Iterable[Candidate]) -> Score | None:
        best = None
        for c in candidates:
            s = self.score(c)
            if self.better(s, best):
                best = s
        return best

    def compass(self, start: Score, min_s0_step: float = COMPASS_MIN_S0_STEP) -> Score:
        best = start
        steps = list(COMPASS_STEPS)
        while steps[0] >= min_s0_step:
            c = best.candidate
            trials = []
            for sign in (1.0, -1.0):
                trials.append(Candidate(round(c.s0 + sign * steps[0], 6), c.kp, c.ki))
                trials.append(Candidate(c.s0, round(c.kp * 2.0 ** (sign * steps[1]), 6), c.ki))
                trials.append(Candidate(c.s0, c.kp, round(max(c.ki + sign * steps[2], 0.0), 6)))
            moved = False
            for t in trials:
                s = self.score(t)
                if self.better(s, best):
                    best, moved = s, True
            if not moved:
                steps = [x / 2.0 for x in steps]
        return best


def report(score: Score, names: Sequence[str]) -> None:
    c = score.candidate
    print(f"  s0 = {c.s0:.6g}  kp = {c.kp:.6g}  ki = {c.ki:.6g} /s")
    print(
        f"  total fuel {score.fuel_kg * 1e3:.2f} g, "
        f"excess over the equal-final-SOC DP {score.excess_kg * 1e3:.2f} g"
    )
    print(
        f"  gap of the total {score.total_gap_pct:.3f} %, "
        f"NEC range [{min(score.nec_pct):+.3f}, {max(score.nec_pct):+.3f}] %"
    )
    for name, n in zip(names, score.nec_pct, strict=True):
        print(f"    {name}: NEC {n:+.3f} %")
    if score.returns is not None:
        print(f"  return share from 0.45 / 0.75: min {min(score.returns):.3f}")


def tune(vehicle: Vehicle) -> None:
    t0 = time.perf_counter()
    names = trained_drive_names()
    drives = {name: resolve_cycle(name) for name in names}
    print(f"tuning on {', '.join(names)}")
    s_min, s_max = decision_relevant_range(vehicle, list(drives.values()))
    print(f"decision-relevant range of s: [{s_min}, {s_max}]  ({time.perf_counter() - t0:.0f} s)")
    base = default_settings().aecms.model_copy(
        update={
            "equivalence_factor_min": s_min,
            "equivalence_factor_max": s_max,
            "tuning_drives": tuple(names),
        }
    )
    dp = DpFuelTable(vehicle, drives)
    print(
        f"DP table: {len(DP_TARGETS)} final SOCs x {len(drives)} drives  ({time.perf_counter() - t0:.0f} s)"
    )
    tuner = Tuner(vehicle, drives, base, dp)
    coarse = tuner.grid(
        Candidate(float(s0), kp, ki) for s0, kp, ki in itertools.product(COARSE_S0, COARSE_KP, COARSE_KI)
    )
    if coarse is None:
        sys.exit("no coarse-grid point meets the constraints")
    print(f"coarse grid: {len(tuner.scores)} points  ({time.perf_counter() - t0:.0f} s)")
    report(coarse, names)
    best = tuner.compass(coarse, FULL_COMPASS_MIN_S0_STEP)
    print(f"after the compass search: {len(tuner.scores)} points  ({time.perf_counter() - t0:.0f} s)")
    report(best, names)
    feasible = [s for s in tuner.scores.values() if math.isfinite(s.excess_kg)]
    lowest_fuel = min(
        (s for s in feasible if max(abs(n) for n in s.nec_pct) <= J1711_LIMIT_PCT), key=lambda s: s.fuel_kg
    )
    print("for comparison, the lowest raw fuel within J1711's 1 % among the points tried (not chosen):")
    report(lowest_fuel, names)


# -- 5. evaluation --------------------------------------------------------------------------------


def evaluate(vehicle: Vehicle) -> None:
    settings = hard_dp_settings()
    upper = vehicle.params.battery.soc_upper
    sets = {
        "trained (tuning set)": trained_drive_names(),
        "untrained": untrained_drive_names(),
        "standard": list(STANDARD_CYCLE_NAMES),
    }
    print(f"{'cycle':20} {'strategy':8} {'fuel g':>8} {'SOC end':>8} {'NEC %':>7} {'DP g':>8} {'gap %':>7}")
    for label, names in sets.items():
        gaps: dict[str, list[float]] = {"aecms": [], "ecms": []}
        necs: dict[str, list[float]] = {"aecms": [], "ecms": []}
        fuel: dict[str, float] = {"aecms": 0.0, "ecms": 0.0}
        for name in names:
            cycle = resolve_cycle(name)
            for strategy in ("aecms", "ecms"):
                t = simulate(cycle, make_policy(strategy, vehicle), soc0=SOC_START)
                nec = nec_pct(vehicle, t)
                necs[strategy].append(nec)
                fuel[strategy] += t.fuel_kg
                if t.soc_final > upper - 0.01:
                    print(f"{name:20} {strategy:8} final SOC {t.soc_final:.3f} near soc_upper: DP skipped")
                    continue
                dp = solve_dp(vehicle, cycle, soc0=SOC_START, soc_target=t.soc_final, settings=settings)
                gap = 100.0 * (t.fuel_kg / dp.fuel_kg - 1.0)
                gaps[strategy].append(gap)
                print(
                    f"{name:20} {strategy:8} {t.fuel_kg * 1e3:8.2f} {t.soc_final:8.4f} {nec:+7.3f} "
                    f"{dp.fuel_kg * 1e3:8.2f} {gap:+7.3f}"
                )
        for strategy in ("aecms", "ecms"):
            print(
                f"  {label}, {strategy}: mean gap {np.mean(gaps[strategy]):+.3f} % "
                f"(max {np.max(gaps[strategy]):+.3f}), NEC [{min(necs[strategy]):+.3f}, "
                f"{max(necs[strategy]):+.3f}] %, fuel {fuel[strategy] * 1e3:.1f} g"
            )


# -- full-hybrid operation ------------------------------------------------------------------------

FULL_DP_TARGETS = (0.57, 0.60, 0.63)
FULL_NEC_LIMIT_PCT = 1.0
"""The full rule: J1711's own 1 % on every trained drive (engine runs charge in blocks, so a
drive's end falls at a random phase of the SOC swing)."""
FULL_AECMS_NEC_LIMIT_PCT = NEC_TUNING_LIMIT_PCT
"""The full A-ECMS: the paper tuning's half of J1711 on every trained drive, the margin for the
drives the tuning never saw (before the stop hysteresis no grid point held it and the limit was
1 %; tuned to 1 %, the law ended UDDS at NEC -1.4 %)."""
FULL_COARSE_S0 = (2.4, 2.8, 3.2)
FULL_COARSE_KP = (5.0, 10.0, 20.0)
FULL_COARSE_KI = (0.005,)
FULL_START_SHARES = (0.2, 0.5)
"""``start_fuel_share``: the minimum on-time's share and a half of a start's fuel (all of it was
the worst share of the earlier grid at every point)."""
FULL_STOP_RESTART_SHARES = (0.0, 0.1, 0.2)
"""``stop_restart_share``: no stop hysteresis, a tenth and a fifth of a start's fuel."""
FULL_BRAKING_IDLE_SHARES = (0.5, 1.0)
"""``braking_idle_share``: half of and the whole break-even idle."""
FULL_COMPASS_MIN_S0_STEP = 0.05
"""One round of compass steps (s0 0.05, kp x 2^0.5, ki 0.003) around the best grid point."""
FULL_RULE_GRID: dict[str, tuple[Any, ...]] = {
    "electric_launch_speed_kph": (15.0, 30.0),
    "engine_on_speed_kph": (60.0, 90.0),
    "engine_off_torque_fraction": (0.35,),
    "min_torque_fraction": (0.3,),
    "charge_torque_nm": (50.0, 100.0),
    "soc_band": ((0.5, 0.7), (0.55, 0.65)),
}
"""The rule's coarse grid (``soc_band``: soc_low, soc_high)."""


class FullDpFuelTable(DpFuelTable):
    """Full-operation DP fuel (kg) of each drive from SOC 0.6 against the DP's own final SOC."""

    def __init__(self, vehicle: Vehicle, drives: dict[str, Cycle]) -> None:
        self.points: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name, cycle in drives.items():
            # the fair reference's own solves, cached on disk ($HEVMPC_CACHE_DIR)
            runs = [r for r in dp_references(vehicle, cycle, SOC_START, list(FULL_DP_TARGETS)) if r]
            soc = np.array([r.soc_final for r in runs])
            order = np.argsort(soc)
            self.points[name] = (soc[order], np.array([r.fuel_kg for r in runs])[order])

    def __call__(self, name: str, soc_final: float) -> float:
        soc, fuel = self.points[name]
        slope = (fuel[-1] - fuel[0]) / (soc[-1] - soc[0])
        if soc_final < soc[0] - 0.03 or soc_final > soc[-1] + 0.03:
            return math.nan
        if soc[0] <= soc_final <= soc[-1]:
            return float(np.interp(soc_final, soc, fuel))
        end = 0 if soc_final < soc[0] else -1  # a little beyond the table: its end slope
        return float(fuel[end] + slope * (soc_final - soc[end]))


def drive_score(
    vehicle: Vehicle, drives: dict[str, Cycle], dp: DpFuelTable, policy: Policy
) -> tuple[float, float, list[float]]:
    """(fuel kg, excess over the equal-final-SOC DP kg, NEC % per drive) of a policy on drives."""
    fuel = excess = 0.0
    necs = []
    for name, cycle in drives.items():
        t = simulate(cycle, policy, soc0=SOC_START)
        fuel += t.fuel_kg
        excess += t.fuel_kg - dp(name, t.soc_final)
        necs.append(nec_pct(vehicle, t))
    return fuel, excess, necs


class FullTuner(Tuner):
    """The A-ECMS search of ``Tuner`` on ``[aecms.full]``, to J1711's 1 % (``FULL_NEC_LIMIT_PCT``)."""

    def score(self, c: Candidate) -> Score:
        if c in self.scores:
            return self.scores[c]
        fuel, excess, necs = drive_score(
            self.vehicle, self.drives, self.dp, AecmsPolicy(self.vehicle, self.settings(c))
        )
        feasible = math.isfinite(excess) and max(abs(n) for n in necs) <= FULL_AECMS_NEC_LIMIT_PCT
        score = Score(c, fuel, excess if math.isfinite(excess) else math.inf, necs, feasible)
        self.scores[c] = score
        print(
            f"  {c}: excess {score.excess_kg * 1e3:.2f} g, max |NEC| {max(abs(n) for n in necs):.2f} %",
            flush=True,
        )
        return score

    def settings(self, c: Candidate) -> AecmsSettings:
        update = {"equivalence_factor": c.s0, "soc_feedback_gain": c.kp, "soc_integral_gain_per_s": c.ki}
        return self.base.model_copy(update={"full": self.base.full.model_copy(update=update)})


def tune_full(vehicle: Vehicle, what: str) -> None:
    t0 = time.perf_counter()
    if what == "ecms":
        tune_ecms_full(vehicle)
        return
    names = trained_drive_names()
    drives = {name: resolve_cycle(name) for name in names}
    print(f"full operation: tuning {what} on {', '.join(names)}")
    dp = FullDpFuelTable(vehicle, drives)
    print(
        f"full DP table: {len(FULL_DP_TARGETS)} targets x {len(drives)} drives "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    if what == "rule":
        tune_rule_full(vehicle, drives, dp)
        print(f"({time.perf_counter() - t0:.0f} s)")
        return
    shipped = default_settings().aecms
    found: list[tuple[Score, FullTuner]] = []
    shares = itertools.product(FULL_START_SHARES, FULL_STOP_RESTART_SHARES, FULL_BRAKING_IDLE_SHARES)
    for share, restart, idle in shares:
        update = {"start_fuel_share": share, "stop_restart_share": restart, "braking_idle_share": idle}
        full = shipped.full.model_copy(update=update)
        tuner = FullTuner(vehicle, drives, shipped.model_copy(update={"full": full}), dp)
        print(f"start_fuel_share = {share}, stop_restart_share = {restart}, braking_idle_share = {idle}")
        score = tuner.grid(
            Candidate(s0, kp, ki)
            for s0, kp, ki in itertools.product(FULL_COARSE_S0, FULL_COARSE_KP, FULL_COARSE_KI)
        )
        if score is not None:
            found.append((score, tuner))
    if not found:
        sys.exit("no coarse-grid point meets the constraints")
    coarse, tuner = min(found, key=lambda f: f[0].excess_kg)
    f = tuner.base.full
    print(
        f"coarse grid: start_fuel_share = {f.start_fuel_share}, stop_restart_share = "
        f"{f.stop_restart_share}, braking_idle_share = {f.braking_idle_share} "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    report(coarse, names)
    best = tuner.compass(coarse, FULL_COMPASS_MIN_S0_STEP)
    print(f"after the compass search: {len(tuner.scores)} points  ({time.perf_counter() - t0:.0f} s)")
    report(best, names)


def tune_rule_full(vehicle: Vehicle, drives: dict[str, Cycle], dp: DpFuelTable) -> None:
    base = default_settings().rule
    keys = list(FULL_RULE_GRID)
    best: tuple[float, RuleFullSettings, float, list[float]] | None = None
    tried = 0
    for values in itertools.product(*FULL_RULE_GRID.values()):
        update: dict[str, Any] = dict(zip(keys, values, strict=True))
        update["soc_low"], update["soc_high"] = update.pop("soc_band")
        full = base.full.model_copy(update=update)
        policy = RulePolicy(vehicle, base.model_copy(update={"full": full}))
        fuel, excess, necs = drive_score(vehicle, drives, dp, policy)
        tried += 1
        feasible = math.isfinite(excess) and max(abs(n) for n in necs) <= FULL_NEC_LIMIT_PCT
        print(
            f"  {update}: excess {excess * 1e3:.2f} g, max |NEC| {max(abs(n) for n in necs):.2f} %",
            flush=True,
        )
        if feasible and (best is None or excess < best[0]):
            best = (excess, full, fuel, necs)
    if best is None:
        sys.exit(f"no rule grid point of {tried} meets the NEC constraint")
    excess, full, fuel, necs = best
    print(f"rule grid: {tried} points; best: {full.model_dump()}")
    print(
        f"  total fuel {fuel * 1e3:.2f} g, excess over the equal-final-SOC DP {excess * 1e3:.2f} g "
        f"({100.0 * excess / (fuel - excess):.2f} %), NEC [{min(necs):+.3f}, {max(necs):+.3f}] %"
    )


def tune_ecms_full(vehicle: Vehicle) -> None:
    base = default_settings().ecms
    cycle = resolve_cycle(base.full.reference_cycle)
    soc_ref = vehicle.params.battery.soc_reference

    def final_soc_error(s0: float) -> float:
        full = base.full.model_copy(update={"equivalence_factor": s0})
        policy = EcmsPolicy(vehicle, base.model_copy(update={"full": full}))
        return simulate(cycle, policy, soc0=soc_ref).soc_final - soc_ref

    lo, hi = 2.0, 10.0
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if final_soc_error(mid) < 0 else (lo, mid)
    print(f"[ecms.full] s0 = {0.5 * (lo + hi):.4f} ends {cycle.name} at SOC_ref from SOC_ref")


FULL_SWEEP_CYCLES = ("udds", "wltc3", "route-trained-01", "route-untrained-01")
FULL_STRATEGIES = ("rule", "ecms", "aecms", "dp")
START_COST_FACTORS = (0.5, 1.0, 2.0, 4.0)


def evaluate_full(vehicle: Vehicle) -> None:
    """Rule, ECMS, A-ECMS and DP in full operation from SOC 0.6 on the trained drives (for the
    record), the untrained drives and the standard cycles, each against the DP at its own final
    SOC (``hevmpc.dp.reference``, as ``simulate --dp-reference``), with the mean gap per set."""
    sets = {
        "trained (tuning set)": trained_drive_names(),
        "untrained": untrained_drive_names(),
        "standard": list(STANDARD_CYCLE_NAMES),
    }
    print(
        f"{'cycle':20} {'strategy':8} {'fuel g':>8} {'L/100km':>7} {'SOC end':>8} {'NEC %':>7} "
        f"{'vs DP %':>8} {'starts':>6} {'st/km':>6} {'on s':>6} {'viol':>4}"
    )
    for label, names in sets.items():
        gaps: dict[str, list[float]] = {strategy: [] for strategy in FULL_STRATEGIES}
        necs: dict[str, list[float]] = {strategy: [] for strategy in FULL_STRATEGIES}
        per_km: dict[str, list[float]] = {strategy: [] for strategy in FULL_STRATEGIES}
        for name in names:
            cycle = resolve_cycle(name)
            for strategy in FULL_STRATEGIES:
                options: dict[str, object] = {"cycle": cycle, "soc0": SOC_START} if strategy == "dp" else {}
                t = simulate(cycle, make_policy(strategy, vehicle, **options), soc0=SOC_START)
                s = t.summary()
                ref = dp_reference(vehicle, cycle, t.soc_initial, t.soc_final)
                gap = math.nan if ref is None else 100.0 * (t.fuel_kg / ref.fuel_kg - 1.0)
                gaps[strategy].append(gap)
                necs[strategy].append(float(s["nec_pct"]))
                per_km[strategy].append(float(s["engine_starts_per_km"]))
                print(
                    f"{name:20} {strategy:8} {t.fuel_kg * 1e3:8.1f} {s['fuel_l_per_100km']:7.2f} "
                    f"{t.soc_final:8.4f} {s['nec_pct']:+7.2f} {gap:+8.2f} {s['engine_starts']:6d} "
                    f"{s['engine_starts_per_km']:6.2f} {s['engine_on_s']:6.0f} "
                    f"{s['constraint_violations'] + s['overrides']:4d}",
                    flush=True,
                )
        for strategy in FULL_STRATEGIES:
            print(
                f"  {label}, {strategy}: mean vs DP {np.mean(gaps[strategy]):+.2f} % "
                f"(max {np.max(gaps[strategy]):+.2f}), NEC [{min(necs[strategy]):+.2f}, "
                f"{max(necs[strategy]):+.2f}] %, mean starts/km {np.mean(per_km[strategy]):.2f}",
                flush=True,
            )


def start_cost_sweep(vehicle: Vehicle) -> None:
    """The full DP with ``operation.engine_start_fuel_g`` x 0.5, 1, 2, 4 from SOC 0.6."""
    print("DP start-cost sweep (engine_start_fuel_g x factor), from SOC 0.6:")
    grams = vehicle.params.operation.engine_start_fuel_g
    print(
        f"{'cycle':20} {'factor':>6} {'start g':>7} {'fuel g':>8} {'SOC end':>8} {'starts':>6} {'st/km':>6}"
    )
    for name in FULL_SWEEP_CYCLES:
        cycle = resolve_cycle(name)
        for factor in START_COST_FACTORS:
            swept = vehicle.with_params({"operation.engine_start_fuel_g": factor * grams})
            t = simulate(cycle, make_policy("dp", swept, cycle=cycle, soc0=SOC_START), soc0=SOC_START)
            s = t.summary()
            print(
                f"{name:20} {factor:6.1f} {factor * grams:7.2f} {t.fuel_kg * 1e3:8.1f} {t.soc_final:8.4f} "
                f"{s['engine_starts']:6d} {s['engine_starts_per_km']:6.2f}",
                flush=True,
            )


def strategy_start_cost_sweep(vehicle: Vehicle) -> None:
    """ECMS and A-ECMS deciding as if a start cost ``engine_start_fuel_g`` x 0.5, 1, 2, 4 (each
    built on the swept vehicle, their shares and laws unchanged), driven on the real vehicle
    (the real start fuel) on the six trained drives from SOC 0.6: starts per km and the total
    fuel in excess of the DP at each run's own final SOC (``FullDpFuelTable``)."""
    names = trained_drive_names()
    drives = {name: resolve_cycle(name) for name in names}
    dp = FullDpFuelTable(vehicle, drives)
    km = sum(float(np.sum(c.speed_mps)) * vehicle.sample_time_s for c in drives.values()) / 1e3
    grams = vehicle.params.operation.engine_start_fuel_g
    print(f"strategies' start-cost sweep on {', '.join(names)} ({km:.1f} km), from SOC 0.6:")
    print(
        f"{'strategy':8} {'factor':>6} {'starts':>6} {'st/km':>6} {'fuel g':>8} {'excess g':>8} "
        f"{'vs DP %':>7} {'NEC %':>13}"
    )
    for strategy in ("ecms", "aecms"):
        for factor in START_COST_FACTORS:
            swept = vehicle.with_params({"operation.engine_start_fuel_g": factor * grams})
            policy = make_policy(strategy, swept)
            fuel = excess = 0.0
            starts = 0
            necs = []
            for name, cycle in drives.items():
                t = simulate(cycle, policy, soc0=SOC_START, vehicle=vehicle)
                s = t.summary()
                fuel += t.fuel_kg
                excess += t.fuel_kg - dp(name, t.soc_final)
                starts += int(s["engine_starts"])
                necs.append(float(s["nec_pct"]))
            print(
                f"{strategy:8} {factor:6.1f} {starts:6d} {starts / km:6.2f} {fuel * 1e3:8.1f} "
                f"{excess * 1e3:8.1f} {100.0 * excess / (fuel - excess):+7.2f} "
                f"[{min(necs):+.2f}, {max(necs):+.2f}]",
                flush=True,
            )


ORACLE_S0 = np.round(np.arange(2.0, 4.0001, 0.1), 3)
"""The oracle's coarse grid of s0 (``ORACLE_S0_LIMITS`` bound its widening)."""
ORACLE_S0_LIMITS = (1.0, 6.0)
ORACLE_REFINE_STEP = 0.02
ORACLE_REFINE_POINTS = 4
"""The fine grid: this many steps of ``ORACLE_REFINE_STEP`` either side of each best coarse s0."""
ORACLE_BISECTIONS = 10
"""Bisections of s0 across each change of the NEC's sign with no charge-sustaining end (0.02 / 2^10
= 2e-5 apart at the end); they stop at the first charge-sustaining run."""
ORACLE_STANDARD_CYCLES = ("udds", "wltc3")


@dataclass(frozen=True)
class OracleRun:
    """One full-operation run from SOC 0.6, against the DP held to its own final SOC."""

    s0: float
    """The constant s (the shipped law's s0 for the shipped A-ECMS)."""
    fuel_kg: float
    soc_final: float
    gap_pct: float
    """``vs_dp_eq_pct``; nan where the DP cannot reach the run's final SOC."""
    nec_pct: float
    starts: int
    starts_per_km: float

    @property
    def sustaining(self) -> bool:
        return abs(self.nec_pct) <= J1711_LIMIT_PCT


def oracle_policy(vehicle: Vehicle, s0: float) -> AecmsPolicy:
    """The full-operation A-ECMS with s held at ``s0`` (kp = ki = 0, the rest as shipped)."""
    shipped = default_settings().aecms
    update = {"equivalence_factor": s0, "soc_feedback_gain": 0.0, "soc_integral_gain_per_s": 0.0}
    return AecmsPolicy(vehicle, shipped.model_copy(update={"full": shipped.full.model_copy(update=update)}))


def judged_runs(vehicle: Vehicle, cycle: Cycle, policies: Sequence[tuple[float, Policy]]) -> list[OracleRun]:
    """Each (s0, policy) driven from SOC 0.6, then the DP held to each run's final SOC (one
    ``dp_references`` call: the cycle's tables are built once)."""
    runs = [(s0, simulate(cycle, policy, soc0=SOC_START)) for s0, policy in policies]
    refs = dp_references(vehicle, cycle, SOC_START, [t.soc_final for _, t in runs])
    out = []
    for (s0, t), ref in zip(runs, refs, strict=True):
        s = t.summary()
        out.append(
            OracleRun(
                s0=s0,
                fuel_kg=t.fuel_kg,
                soc_final=t.soc_final,
                gap_pct=math.nan if ref is None else float(ref.keys(t.fuel_kg)["vs_dp_eq_pct"]),
                nec_pct=float(s["nec_pct"]),
                starts=int(s["engine_starts"]),
                starts_per_km=float(s["engine_starts_per_km"]),
            )
        )
    return out


def least_gap(runs: Iterable[OracleRun], sustaining: bool = False) -> OracleRun | None:
    """The run of least gap (among the charge-sustaining ones if ``sustaining``)."""
    eligible = [r for r in runs if math.isfinite(r.gap_pct) and (r.sustaining or not sustaining)]
    return min(eligible, key=lambda r: (r.gap_pct, r.s0)) if eligible else None


def oracle_sweep(vehicle: Vehicle, cycle: Cycle) -> dict[float, OracleRun]:
    """The constant-s runs of one cycle: the coarse grid, widened by its step while a best point
    lies on its edge, then the fine grid around the best and the best charge-sustaining s0, then
    bisections where the NEC changes sign between two runs neither of which sustains the charge."""
    runs: dict[float, OracleRun] = {}

    def drive(s0s: Iterable[float]) -> None:
        new = sorted({round(float(s0), 6) for s0 in s0s} - set(runs))
        lo, hi = ORACLE_S0_LIMITS
        new = [s0 for s0 in new if lo - 1e-9 <= s0 <= hi + 1e-9]
        for r in judged_runs(vehicle, cycle, [(s0, oracle_policy(vehicle, s0)) for s0 in new]):
            runs[r.s0] = r

    drive(ORACLE_S0)
    coarse_step = float(ORACLE_S0[1] - ORACLE_S0[0])
    while True:
        edge = min(runs), max(runs)
        bests = [b for b in (least_gap(runs.values()), least_gap(runs.values(), True)) if b is not None]
        wider = {b.s0 + (coarse_step if b.s0 == edge[1] else -coarse_step) for b in bests if b.s0 in edge}
        before = len(runs)
        drive(wider)
        if len(runs) == before:
            break
    centres = {b.s0 for b in (least_gap(runs.values()), least_gap(runs.values(), True)) if b is not None}
    drive(
        c + k * ORACLE_REFINE_STEP
        for c in centres
        for k in range(-ORACLE_REFINE_POINTS, ORACLE_REFINE_POINTS + 1)
    )
    # the final SOC can jump with s0 (an engine run more or less charges in a block): bisect
    # every pair of neighbours whose NEC changes sign with neither end charge-sustaining
    ordered = sorted(runs.values(), key=lambda r: r.s0)
    brackets = [
        (a, b)
        for a, b in itertools.pairwise(ordered)
        if (a.nec_pct < 0.0) != (b.nec_pct < 0.0) and not (a.sustaining or b.sustaining)
    ]
    for a, b in brackets:
        for _ in range(ORACLE_BISECTIONS):
            s0 = 0.5 * (a.s0 + b.s0)
            (mid,) = judged_runs(vehicle, cycle, [(s0, oracle_policy(vehicle, s0))])
            runs[mid.s0] = mid
            if mid.sustaining:
                break
            a, b = (mid, b) if (mid.nec_pct < 0.0) == (a.nec_pct < 0.0) else (a, mid)
    return runs


@dataclass(frozen=True)
class OracleRow:
    """One drive of the oracle's table."""

    name: str
    oracle: OracleRun
    """The constant s0 of least gap."""
    sustaining: OracleRun | None
    """The constant s0 of least gap that ends at |NEC| <= 1 % (None if no s0 does)."""
    aecms: OracleRun
    """The shipped A-ECMS (its PI law)."""
    dp_starts: int
    dp_starts_per_km: float
    """The DP's own run (``make_policy("dp")``, final SOC by its penalty)."""


def _cells(run: OracleRun | None, with_s0: bool = True) -> list[str]:
    if run is None:
        return ["none", "", "", ""] if with_s0 else ["", "", ""]
    cells = [f"{run.gap_pct:+.2f}", f"{run.nec_pct:+.2f}", f"{run.starts} ({run.starts_per_km:.2f})"]
    return [f"{round(run.s0, 5):g}", *cells] if with_s0 else cells


def _mean(values: Iterable[float], sign: bool = False) -> str:
    return f"{np.mean(list(values)):{'+' if sign else ''}.2f}"


def oracle_constant_s(vehicle: Vehicle) -> None:
    """The oracle constant-s ECMS per drive against the shipped A-ECMS and the DP's starts."""
    t0 = time.perf_counter()
    sets = {
        "trained": trained_drive_names(),
        "untrained": untrained_drive_names(),
        "standard": list(ORACLE_STANDARD_CYCLES),
    }
    shipped_s0 = default_settings().aecms.full.equivalence_factor
    rows: dict[str, list[OracleRow]] = {}
    for label, names in sets.items():
        rows[label] = []
        for name in names:
            cycle = resolve_cycle(name)
            runs = oracle_sweep(vehicle, cycle)
            for r in sorted(runs.values(), key=lambda r: r.s0):
                print(
                    f"  {name} s0 {round(r.s0, 5):g}: fuel {r.fuel_kg * 1e3:7.1f} g, "
                    f"SOC end {r.soc_final:.4f}, vs DP {r.gap_pct:+6.2f} %, NEC {r.nec_pct:+6.2f} %, "
                    f"starts {r.starts}",
                    flush=True,
                )
            best = least_gap(runs.values())
            if best is None:
                sys.exit(f"{name}: no constant-s run has a DP reference")
            (aecms,) = judged_runs(vehicle, cycle, [(shipped_s0, make_policy("aecms", vehicle))])
            dp = simulate(cycle, make_policy("dp", vehicle, cycle=cycle, soc0=SOC_START), soc0=SOC_START)
            summary = dp.summary()
            row = OracleRow(
                name,
                best,
                least_gap(runs.values(), sustaining=True),
                aecms,
                int(summary["engine_starts"]),
                float(summary["engine_starts_per_km"]),
            )
            rows[label].append(row)
            print(
                f"{name}: {len(runs)} constant-s runs; best s0 {round(best.s0, 5):g} "
                f"({best.gap_pct:+.2f} %), A-ECMS {aecms.gap_pct:+.2f} %  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    print()
    print(
        "| drive | oracle s0 | vs DP % | NEC % | starts (/km) | sustaining s0 | vs DP % | NEC % "
        "| starts (/km) | A-ECMS vs DP % | NEC % | starts (/km) | DP starts (/km) |"
    )
    print("| --- |" + " ---: |" * 12)
    for row in itertools.chain.from_iterable(rows.values()):
        cells = [row.name, *_cells(row.oracle), *_cells(row.sustaining), *_cells(row.aecms, with_s0=False)]
        print("| " + " | ".join([*cells, f"{row.dp_starts} ({row.dp_starts_per_km:.2f})"]) + " |")
    print()
    print(
        "| set (mean per drive) | oracle vs DP % | starts/km | sustaining vs DP % | starts/km "
        "| A-ECMS vs DP % | starts/km | DP starts/km |"
    )
    print("| --- |" + " ---: |" * 7)
    for label, set_rows in rows.items():
        sustained = [r.sustaining for r in set_rows if r.sustaining is not None]
        missing = len(set_rows) - len(sustained)
        cells = [
            f"{label} ({len(set_rows)})",
            _mean((r.oracle.gap_pct for r in set_rows), sign=True),
            _mean(r.oracle.starts_per_km for r in set_rows),
            _mean((r.gap_pct for r in sustained), sign=True) + (f" ({missing} none)" if missing else ""),
            _mean(r.starts_per_km for r in sustained),
            _mean((r.aecms.gap_pct for r in set_rows), sign=True),
            _mean(r.aecms.starts_per_km for r in set_rows),
            _mean(r.dp_starts_per_km for r in set_rows),
        ]
        print("| " + " | ".join(cells) + " |")
    print(f"\n({time.perf_counter() - t0:.0f} s)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--evaluate", action="store_true", help="evaluate the shipped values")
    parser.add_argument("--vehicle", choices=("paper", "full"), default="paper", help="operation to tune")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--rule", action="store_true", help="full: tune [rule.full] instead")
    group.add_argument("--ecms", action="store_true", help="full: tune [ecms.full]'s s0 instead")
    group.add_argument("--sweep", action="store_true", help="full: the DP's start-cost sweep")
    group.add_argument(
        "--strategy-sweep", action="store_true", help="full: ECMS's and A-ECMS's start-cost sweep"
    )
    group.add_argument(
        "--oracle", action="store_true", help="full: the oracle constant-s ECMS against the A-ECMS"
    )
    args = parser.parse_args(argv)
    if args.vehicle == "full":
        if args.strategy_sweep:
            strategy_start_cost_sweep(resolve_vehicle("full"))
            return
        if args.oracle:
            oracle_constant_s(resolve_vehicle("full"))
            return
        if args.evaluate or args.sweep:
            (start_cost_sweep if args.sweep else evaluate_full)(resolve_vehicle("full"))
            return
        tune_full(resolve_vehicle("full"), "rule" if args.rule else "ecms" if args.ecms else "aecms")
        return
    vehicle = Vehicle.default()
    if args.evaluate:
        evaluate(vehicle)
    else:
        tune(vehicle)


if __name__ == "__main__":
    main()
