"""DNN-MPC in full-hybrid operation: a mode network and a split network (docs/learn.md, "Full
operation").

The NMPC's decision in full operation is partly discrete (engine on or off) and continuous (the
split, u > 1 charging). One regression of both would average an engine-off and an engine-on
answer where the NMPC's choice flips (behaviour cloning fails on such bimodal targets), so the
policy folder holds two networks trained on the same samples and inputs, the current engine
state among them (``engine_on_time_s``: how long the engine has run, so that the start a
request would cost is visible):

- the *mode* network (``mode/`` in the policy folder) regresses the NMPC plan's engine state
  (1 on, 0 off; least squares, its output a score) or classifies it (``[training] mode_loss =
  "logistic"``: its outputs logits, ``policy.json``'s ``mode_output`` "logit"; the thresholds are
  then probabilities, compared as their logits): a stopped engine is asked on when its first
  output's score is at least ``start_at``, a running one off below ``stop_below``
  (``ModeThresholds``: ``policy.json``'s ``mode_thresholds``, which a DAgger training calibrates in
  closed loop; else ``START_AT``, ``STOP_BELOW``); with a ``mode_soc_gain`` k it reads the SOC
  as soc_ref + (1 + k) (SOC - soc_ref) (off by default; it holds the charge tighter at some fuel);
- the *split* network (the folder itself, a ``NeuralPolicy``) is trained on the engine-on samples
  only and gives the engine torque (u = Te / Td: u itself is unbounded where Td is small and the
  engine charges). The engine-on time input is clamped into its training range.

Safety layer, per step: standstill, engine off; braking (not in the networks' data: the NMPC is
recorded where the demand is positive), ECMS's break-even rule: a running engine idles on until
its idle fuel would reach a start's (10 s; the thresholds' ``braking_idle_share`` of it), then
stops (without it every braking phase stopped the engine and cost a start: twice the NMPC's
starts); traction, the mode is made feasible (the
engine stays on while the minimum on-time forbids a stop, and comes on where the motor alone
cannot meet the demand within its torque and the battery's power bounds), and with the engine on
u is kept within max(0, 1 - Tm_max/Td) .. min(Te_max, Td + Tgen)/Td and, if the battery could not
take the motor's power there, moved to the nearest admissible engine torque on a grid. Inputs
outside either network's training ranges (the split network's guard, box or distance) hand the
step to the full-operation rule, counted as in the paper mode. Each forced mode is counted
(``mode_overrides``).

Back ends (``backend=``, else ``$HEVMPC_DNN_BACKEND``, else ``"auto"``, as ``NeuralPolicy``'s):
``"numpy"`` runs the steps above in Python and NumPy; ``"c"`` in one call a step into the PIL's
port of this policy, compiled in-process (``hevmpc.policies.neural_full_compiled``: the same
decisions, the same counts); ``"auto"`` is C where it builds, NumPy otherwise. ``describe()``
says which runs, and why.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.ecms import FullCandidates
from hevmpc.policies.features import FeatureExtractor
from hevmpc.policies.network import Network
from hevmpc.policies.neural import BACKEND_ENV, BACKENDS, NeuralPolicy
from hevmpc.policies.neural_full_compiled import (
    BRAKING,
    KEPT_ON,
    OFF,
    ON,
    OUTCOME_MASK,
    OVERRIDE,
    PROJECTION,
    STANDSTILL,
    STATE_BYTES,
    TAKE_OVER,
    CompiledFullStep,
    load_full_compiled,
)
from hevmpc.policies.rule import RulePolicy
from hevmpc.vehicle.plant import TIME_TOLERANCE_S
from hevmpc.vehicle.vehicle import Vehicle

MODE_DIR = "mode"
"""The mode network's folder inside a full-operation policy folder."""
ON_THRESHOLD = 0.5
"""The score that separates on from off in training's agreement figure."""
MODE_OUTPUT_KEY = "mode_output"
"""``policy.json``'s entry of what the mode network gives: ``score`` (least squares; none named:
the same) or ``logit`` (trained on the cross-entropy)."""
MODE_OUTPUTS = ("score", "logit")
MODE_SOC_GAIN_KEY = "mode_soc_gain"
"""``policy.json``'s SOC gain k on the mode network's input (absent: 0, none): the network reads
soc_ref + (1 + k) (SOC - soc_ref) for the SOC (``battery.soc_reference``), so it answers a
deviation as the NMPC would answer one 1 + k times larger and holds the charge tighter at some
fuel; the split network, the guards' plant and the safety layer see the true SOC
(``[training] mode_soc_gain``; docs/learn.md, "Where the last J1711 miss comes from")."""
SOC_FEATURE = "soc"
MODE_THRESHOLDS_KEY = "mode_thresholds"
"""``policy.json``'s entry of the mode thresholds a training chose (``start_at``, ``stop_below``)."""
START_AT = 0.7
"""A stopped engine is asked on when the mode network's first output is at least this (a policy
whose ``policy.json`` names no ``mode_thresholds``)."""
STOP_BELOW = 0.9
"""A running engine (past its minimum on-time) is asked off when the output is below this. The
NMPC stops a running engine on 3 % of the steps it could, and there the network's score has a
median of 0.86 (against 1.01 where it runs on): at 0.5 the engine hardly stopped and charged
(route-trained-01 +17.3 %, 7 starts against the NMPC's 16). Measured (start / stop thresholds,
gap to the DP on route-trained-01 and -untrained-01): 0.5 / 0.5 +17.3 / +13.2 %, 0.5 / 0.9
+8.0 / +5.4 %, 0.7 / 0.9 +7.6 / +4.2 %, 0.85 / 0.9 +7.8 / +4.1 %, 0.7 / 0.95 +7.8 / +6.4 %,
0.85 / 0.95 +7.2 / +4.4 % (docs/learn.md, "Full operation")."""
BRAKING_IDLE_SHARE = 1.0
"""Uncalibrated, a running engine idles through braking for the whole break-even time (ECMS's
break-even rule for an unknown stop length)."""
SPLIT_TARGET = "engine_torque_nm"
"""What the split network gives: the engine torque Te (u = Te / Td)."""
ENGINE_TIME_FEATURE = "engine_on_time_s"
"""Clamped into its training range before either network or guard sees it: past the longest
run in the data only "running for long" matters."""
ENGINE_TORQUE_POINTS = 41
"""Engine torques on which an inadmissible engine-on split is moved to the nearest admissible."""
_STANDSTILL = Decision(0.0, engine_on=False)
_BRAKING = Decision(0.0)
_KEPT_ON = Decision(0.0, engine_on=True)
_OFF = Decision(0.0, engine_on=False)
_OUTCOMES = {STANDSTILL: _STANDSTILL, BRAKING: _BRAKING, KEPT_ON: _KEPT_ON, OFF: _OFF}


@dataclass(frozen=True)
class ModeThresholds:
    """Where the mode network's score and the braking idle turn the engine on and off."""

    start_at: float = START_AT
    """A stopped engine is asked on at a score of at least this."""
    stop_below: float = STOP_BELOW
    """A running engine (past its minimum on-time) is asked off at a score below this."""
    braking_idle_share: float = BRAKING_IDLE_SHARE
    """A running engine idles on through braking for this share of the break-even time (the
    idle fuel of a start), then stops."""

    @classmethod
    def of_policy(cls, meta: dict[str, object]) -> ModeThresholds:
        """A full-operation policy's, from its ``policy.json`` (``meta``): its
        ``mode_thresholds``, else the defaults (a key it does not name keeps its default)."""
        chosen = meta.get(MODE_THRESHOLDS_KEY)
        if not isinstance(chosen, dict):
            return cls()
        try:
            values = {f.name: float(chosen[f.name]) for f in fields(cls) if f.name in chosen}
        except (TypeError, ValueError) as exc:
            raise InputError(f"policy.json: {MODE_THRESHOLDS_KEY} needs numbers ({exc})") from None
        if not 0.0 <= values.get("braking_idle_share", 0.0) <= 1.0:
            raise InputError(f"policy.json: {MODE_THRESHOLDS_KEY}.braking_idle_share must lie in [0, 1]")
        return cls(**values)


def on_output(threshold: float, output: str) -> float:
    """A threshold on the mode score (a probability where ``output`` is ``logit``) as the value
    of the network's output it is compared with: the logit of it there (0 and 1: -inf and inf)."""
    if output != "logit":
        return threshold
    if threshold <= 0.0:
        return -math.inf
    if threshold >= 1.0:
        return math.inf
    return math.log(threshold / (1.0 - threshold))


def is_full_policy(policy_dir: str | Path) -> bool:
    """Whether a policy folder holds a full-operation policy (a mode network beside the split)."""
    return (Path(policy_dir) / MODE_DIR).is_dir()


class FullNeuralPolicy(Policy):
    """DNN-MPC of full operation (``--strategy dnn`` on a full-operation vehicle and policy)."""

    name = "dnn"

    def __init__(
        self,
        vehicle: Vehicle,
        policy_dir: str | Path | None = None,
        horizon: int | None = None,
        ood_margin: float | None = None,
        allow_other_vehicle: bool = False,
        ood: str | None = None,
        backend: str | None = None,
        mode_thresholds: ModeThresholds | None = None,
        mode_soc_gain: float | None = None,
    ) -> None:
        """``mode_thresholds`` replaces the policy's own (a calibration's candidates), as
        ``mode_soc_gain`` does its ``MODE_SOC_GAIN_KEY``."""
        super().__init__(vehicle)
        if vehicle.params.operation.mode != "full":
            raise InputError(
                f"{policy_dir}: a full-operation policy (mode network) needs a full-operation vehicle, "
                f"not {vehicle.params.name!r}"
            )
        rule = RulePolicy(vehicle)
        self.split = NeuralPolicy(
            vehicle,
            policy_dir,
            horizon,
            ood_margin,
            fallback=rule,
            allow_other_vehicle=allow_other_vehicle,
            ood=ood,
            backend="numpy",
        )
        self.policy_dir = self.split.policy_dir
        self.mode = Network.load(self.policy_dir / MODE_DIR)
        self._mode_features = FeatureExtractor(self.mode.features)
        self._mode_x = np.empty(len(self.mode.features))
        lo, hi = self.mode.widened_ranges(self.split.ood_margin)
        self._mode_lo, self._mode_hi = lo, hi
        self._rule = rule
        self._c = FullCandidates(vehicle, ENGINE_TORQUE_POINTS)
        self._dt = float(vehicle.sample_time_s)
        self.mode_output = str(self.split.network.info.get(MODE_OUTPUT_KEY, "score"))
        """What the mode network gives: ``score`` or ``logit`` (``MODE_OUTPUT_KEY``)."""
        if self.mode_output not in MODE_OUTPUTS:
            allowed = ", ".join(MODE_OUTPUTS)
            key = f"policy.json {MODE_OUTPUT_KEY}"
            raise InputError(f"{self.policy_dir}: {key} {self.mode_output!r}: one of {allowed}")
        self.thresholds = mode_thresholds or ModeThresholds.of_policy(self.split.network.info)
        self._on_at = (self.start_at, self.stop_below)
        self._break_even_s = self.thresholds.braking_idle_share * self._c.break_even_idle_s
        self._torque_target = self.split.network.info.get("split_target") == SPLIT_TARGET
        self._split_time = self._time_clamp(self.split.network)
        self._mode_time = self._time_clamp(self.mode)
        self.mode_soc_gain = self._soc_gain(mode_soc_gain)
        """The SOC gain on the mode network's input (``MODE_SOC_GAIN_KEY``; 0: none)."""
        self._mode_soc = self._soc_feedback()
        self._build_backend(backend)
        self.reset()

    @property
    def start_at(self) -> float:
        """A stopped engine is asked on at a mode network output of at least this (``thresholds``,
        on the output: the logit of the probability where ``mode_output`` is ``logit``)."""
        return on_output(self.thresholds.start_at, self.mode_output)

    @property
    def stop_below(self) -> float:
        """A running engine is asked off at a mode network output below this (``thresholds``, on
        the output as ``start_at``)."""
        return on_output(self.thresholds.stop_below, self.mode_output)

    @staticmethod
    def _time_clamp(network: Network) -> tuple[int, float, float]:
        """(index, low, high) of the engine-time input in ``network``'s training range (-1: none)."""
        if ENGINE_TIME_FEATURE not in network.features:
            return -1, 0.0, 0.0
        i = network.features.index(ENGINE_TIME_FEATURE)
        return i, float(network.input_ranges[i, 0]), float(network.input_ranges[i, 1])

    def _soc_gain(self, given: float | None) -> float:
        """``given``, else the policy's ``MODE_SOC_GAIN_KEY`` (absent: 0); a number of at least 0."""
        value: object = self.split.network.info.get(MODE_SOC_GAIN_KEY, 0.0) if given is None else given
        where = f"{self.policy_dir}: policy.json {MODE_SOC_GAIN_KEY}" if given is None else "mode_soc_gain"
        bad = InputError(f"{where} {value!r}: a number of at least 0")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        if not math.isfinite(value) or value < 0.0:
            raise bad
        return float(value)

    def _soc_feedback(self) -> tuple[int, float, float]:
        """(index, reference, scale) of the mode network's SOC input as it reads it:
        reference + scale x (SOC - reference) with scale 1 + gain (index -1: no gain)."""
        if self.mode_soc_gain == 0.0:
            return -1, 0.0, 1.0
        if SOC_FEATURE not in self.mode.features:
            raise InputError(
                f"{self.policy_dir}: mode_soc_gain {self.mode_soc_gain:g}: its mode network reads no SOC"
            )
        reference = float(self.vehicle.params.battery.soc_reference)
        return self.mode.features.index(SOC_FEATURE), reference, 1.0 + self.mode_soc_gain

    @property
    def mode_soc_feedback(self) -> tuple[int, float, float]:
        """(index, reference, scale): the mode network reads reference + scale x (SOC -
        reference) at feature ``index`` (-1: as it is); before its guard, as the C port."""
        return self._mode_soc

    @property
    def mode_input_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(lower, upper) per mode-network feature: its training ranges widened by the split's
        ``ood_margin``; a feature outside them makes the rule decide."""
        return tuple(self._mode_lo.tolist()), tuple(self._mode_hi.tolist())

    @property
    def engine_time_clamps(self) -> dict[str, tuple[int, float, float]]:
        """Per network (``split``, ``mode``): (index, low, high) of its engine-on time input,
        clamped into that range before the network or its guard sees it (index -1: no such input)."""
        return {"split": self._split_time, "mode": self._mode_time}

    @property
    def split_on_engine_torque(self) -> bool:
        """Whether the split network gives the engine torque (u = output / Td), else u itself."""
        return self._torque_target

    @property
    def break_even_idle_s(self) -> float:
        """How long a running engine idles on through braking before it stops (the thresholds'
        share of the time its idle fuel takes to reach a start's)."""
        return self._break_even_s

    @property
    def preview_steps(self) -> int:
        """The previewed steps either network reads."""
        return max(self.split.preview_steps, self._mode_features.preview_length, 1)

    def _build_backend(self, backend: str | None) -> None:
        requested = backend or os.environ.get(BACKEND_ENV) or "auto"
        if requested not in BACKENDS:
            raise InputError(f"backend {requested!r}: one of {', '.join(BACKENDS)}")
        self.backend_requested = requested
        self._step: CompiledFullStep | None = None
        self.backend = "numpy"
        """The back end in use: ``"c"`` or ``"numpy"``."""
        self.compiled = "not requested"
        """Where the compiled step came from (``cache:PATH``, ``built:PATH``) or why there is none."""
        if requested == "numpy":
            return
        step, self.compiled = load_full_compiled(self)
        if step is None:
            if requested == "c":
                raise InputError(f"backend 'c' unavailable ({self.compiled}); use backend 'numpy' or 'auto'")
            return
        self.backend = "c"
        self._step = step

    def __getstate__(self) -> dict[str, object]:
        """Pickles without the compiled step (an extension module another process cannot import
        by name); unpickling loads it again (from the cache)."""
        state = self.__dict__.copy()
        state["_step"] = None
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        """Restore the state and the back end as requested."""
        self.__dict__.update(state)
        self._build_backend(self.backend_requested)

    def reset(self) -> None:
        """Zero the counts of a drive."""
        self.split.reset()
        self._braking_idle_s = 0.0
        self._c_state = bytearray(STATE_BYTES)
        """The compiled step's state: its braking idle, an ``ON`` step's split."""
        self.mode_overrides = 0
        """Traction steps whose engine state the safety layer changed from the network's."""
        self.fallbacks = 0

    def decide(self, obs: Observation) -> Decision:
        """The mode network's engine state and the split network's u, made feasible."""
        step = self._step
        if step is not None:
            result = step.decide(obs, self._c_state)
            if result.__class__ is Decision:
                return result  # type: ignore[return-value]
            if result.__class__ is float:
                return Decision(result, engine_on=True)  # type: ignore[arg-type]
            return self._compiled_outcome(obs, result)  # type: ignore[arg-type]
        if not obs.moving:
            return _STANDSTILL
        if obs.demand_torque_nm <= 0.0:
            # braking: a running engine idles on until its idle fuel would reach a start's (the
            # break-even rule of ECMS in full operation), then stops; a stopped one stays off
            if obs.engine_on_time_s > 0.0:
                self._braking_idle_s += self._dt
                if self._braking_idle_s <= self._break_even_s + TIME_TOLERANCE_S:
                    return _KEPT_ON
            return _BRAKING
        self._braking_idle_s = 0.0
        x, xm = self._features(obs)
        # each network's guard where its output is used: the mode's on every traction step, the
        # split's (trained on engine-on samples only, so narrower) only when the engine is on
        if not bool(((self._mode_lo <= xm) & (xm <= self._mode_hi)).all()):
            return self._take_over(obs, "box")
        score = float(self.mode.forward(xm[None, :])[0, 0])
        running = obs.engine_on_time_s > 0.0
        on = score >= self._on_at[1] if running else score >= self._on_at[0]
        off_ok, _ = self._c.engine_off(obs)  # the motor alone, and the minimum on-time
        if not on and not off_ok:
            self.mode_overrides += 1
            on = True
        if not on:
            return _OFF
        cause = self.split.ood_cause(x)
        if cause is not None:
            return self._take_over(obs, cause)
        out = self.split.network_u0(x)
        u = out / obs.demand_torque_nm if self._torque_target else out
        return Decision(self._safe_split(u, obs), engine_on=True)

    def _features(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """The split network's and the mode network's inputs, the engine-on time clamped, the mode's
        SOC as its gain reads it."""
        x = self.split.features(obs, self.split._x)
        xm = self._mode_features(obs, self._mode_x)
        for vec, (i, lo, hi) in ((x, self._split_time), (xm, self._mode_time)):
            if i >= 0:
                vec[i] = min(max(vec[i], lo), hi)
        i, reference, scale = self._mode_soc
        if i >= 0:
            xm[i] = reference + scale * (xm[i] - reference)
        return x, xm

    def _compiled_outcome(self, obs: Observation, result: int) -> Decision:
        """The decision of a compiled step that is not a plain network split: its counts, then a
        fixed decision, the split it left in the state, or the rule (the guard's cause as the NumPy
        path finds it)."""
        if result & OVERRIDE:
            self.mode_overrides += 1
        if result & PROJECTION:
            self.split.projections += 1
        outcome = result & OUTCOME_MASK
        if outcome == ON:
            return Decision(struct.unpack_from("d", self._c_state, 8)[0], engine_on=True)
        if outcome != TAKE_OVER:
            return _OUTCOMES[outcome]
        x, xm = self._features(obs)
        if not bool(((self._mode_lo <= xm) & (xm <= self._mode_hi)).all()):
            return self._take_over(obs, "box")
        # the split's guard refused it: its box, else its distance (the C's only other test)
        return self._take_over(obs, self.split.ood_cause(x) or "distance")

    def _take_over(self, obs: Observation, cause: str) -> Decision:
        """The full rule decides this step (an input outside a network's guard), counted."""
        self.fallbacks += 1
        self.split.fallbacks_by_cause[cause] += 1
        d = self._rule.decide(obs)
        return Decision(d.u, True, d.engine_on)

    def _safe_split(self, u: float, obs: Observation) -> float:
        """u within the engine-on range, at an engine torque the battery can take (else the
        nearest admissible one on the grid)."""
        td = obs.demand_torque_nm
        te, _, _, ok = self._c.engine_on(obs)
        want = u * td if u == u else float(te[-1])  # NaN: the engine's most
        want = min(max(want, float(te[0])), float(te[-1]))
        motor = float(self.vehicle.motor.power(td - want, obs.motor_speed_radps)) + self._c.accessory_w
        p_lo, p_hi = self._c.plant.power_bounds_w(obs.soc)
        if p_lo <= motor <= p_hi or not ok.any():  # admissible, or nothing is: the plant protects itself
            return want / td
        self.split.projections += 1
        return float(te[int(np.argmin(np.where(ok, np.abs(te - want), np.inf)))]) / td

    def describe(self) -> dict[str, object]:
        """The split network's description, the mode network's and the counts."""
        return {
            **self.split.describe(),
            "operation": "full",
            "mode_network": {
                "policy_dir": str(self.policy_dir / MODE_DIR),
                "features": list(self.mode.features),
                "hidden_layers": self.mode.hidden_layers,
                "output": self.mode_output,
                "on_threshold": ON_THRESHOLD,
                "start_at": self.thresholds.start_at,
                "stop_below": self.thresholds.stop_below,
                "braking_idle_share": self.thresholds.braking_idle_share,
                "soc_gain": self.mode_soc_gain,
            },
            "out_of_range_fallbacks": self.fallbacks,
            "mode_overrides": self.mode_overrides,
            "backend": self.backend,
            "backend_requested": self.backend_requested,
            "compiled": self.compiled,
        }


def dnn_policy(vehicle: Vehicle, policy_dir: str | Path | None = None, **options: object) -> Policy:
    """``--strategy dnn``: the full-operation policy where the folder holds a mode network, else
    the paper operation's ``NeuralPolicy``."""
    if policy_dir is not None and is_full_policy(policy_dir):
        return FullNeuralPolicy(vehicle, policy_dir, **options)  # type: ignore[arg-type]
    return NeuralPolicy(vehicle, policy_dir, **options)  # type: ignore[arg-type]
