"""DNN-MPC: the trained network that imitates the NMPC (paper Section III), with a safety layer.

Per step, for positive demand while moving:

1. The feature vector is built from the observation in policy.json's order (SOC, previewed
   accelerations, ...).
2. Out-of-distribution guard: a feature outside the training data's ``input_ranges`` widened by
   ``ood_margin`` of each range's width (policy.json, default 10 %) means the network would
   extrapolate; the rule (``RulePolicy``) decides instead and the step counts as a fallback.
   With the Mahalanobis detector (policy.json ``ood.method = "mahalanobis"``, or ``ood=`` here),
   an input inside the box whose squared Mahalanobis distance from the training inputs (in the
   normalised space, ``Network.distance_sq``) exceeds the calibrated threshold falls back too: a
   combination of inputs the data never held. ``fallbacks_by_cause`` counts box and distance.
3. The network's u(k) (the first of its N outputs; the rest is the plan the NMPC would follow),
   evaluated in NumPy with the normalisation folded into the first and last layer.
4. Safety layer: clip to [0, 1]; keep the engine and motor within their torque limits
   (u <= Te_max / Td, u >= 1 - Tm_max / Td); then, if the battery power by the control-oriented
   model (paper Eq. 2b) exceeds its limit or the next SOC by Eq. 3 leaves [soc_lower, soc_upper],
   move u towards the limit that relieves it, by bisection, to the nearest admissible split.

Braking and standstill need no decision (the plant regenerates or idles): u = 1 without calling
the network, as the rule does.

Back ends (``backend=``, else ``$HEVMPC_DNN_BACKEND``, else ``"auto"``): ``"numpy"`` runs the
steps above in NumPy; ``"c"`` in one call a step into C compiled in-process
(``hevmpc.policies.neural_compiled``: the exported network, the guards and the safety layer, the
same decisions to 1e-12); ``"auto"`` is C when it builds (a C compiler and the interpreter's
headers), NumPy otherwise. ``describe()`` says which runs, and why.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hevmpc.errors import InputError
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.features import FeatureExtractor
from hevmpc.policies.network import Network
from hevmpc.policies.neural_compiled import BOX, IDLE, CompiledGuards, CompiledStep, load_compiled
from hevmpc.policies.rule import RulePolicy
from hevmpc.vehicle.vehicle import Vehicle

_ENGINE_ONLY = Decision(1.0)
DEFAULT_OOD_MARGIN = 0.1
_BISECTION_STEPS = 50
_BISECTION_GAP = 1e-12
_SOC_GRID_POINTS = 201
_SOC_STEP_SAFETY = 1.5
"""Factor on the largest one-step SOC change at the power limit, for the interior fast path."""
BACKENDS = ("auto", "numpy", "c")
BACKEND_ENV = "HEVMPC_DNN_BACKEND"
"""The back end when the constructor names none (default ``"auto"``)."""


@dataclass(frozen=True)
class SafetyLimits:
    """The numbers of the safety layer (module docstring, step 4), as ``safe_split`` uses them."""

    battery_power_coefficients: tuple[float, ...]
    """b0..b5 of the battery power Pb(Tm, wm) = b0 + b1 Tm + b2 wm + b3 Tm^2 + b4 Tm wm + b5 wm^2
    in W (paper Eq. 2b, the control-oriented model)."""
    power_limit_w: float
    """|Pb| above it is inadmissible."""
    soc_lower: float
    soc_upper: float
    """The next SOC (paper Eq. 3) must stay within [soc_lower, soc_upper]."""
    soc_safe_lower: float
    soc_safe_upper: float
    """Strictly between these, one step within the power limit cannot leave the SOC window: only
    the power limit is checked."""
    bisection_steps: int
    bisection_gap: float
    """The bisection towards the relieving limit stops after that many steps or that gap."""


class NeuralPolicy(Policy):
    """DNN-MPC (``--strategy dnn``): the trained network's first split, through the safety layer;
    inputs outside the training ranges fall back to the rule."""

    name = "dnn"

    @property
    def preview_steps(self) -> int:
        """The previewed steps its features read (at least ``horizon`` when given)."""
        return self._preview_steps

    def __init__(
        self,
        vehicle: Vehicle,
        policy_dir: str | Path | None = None,
        horizon: int | None = None,
        ood_margin: float | None = None,
        fallback: Policy | None = None,
        allow_other_vehicle: bool = False,
        ood: str | None = None,
        backend: str | None = None,
    ) -> None:
        super().__init__(vehicle)
        if policy_dir is None:
            raise InputError("strategy dnn needs a trained policy folder (--policy DIR)")
        self.policy_dir = Path(policy_dir)
        self.network = Network.load(self.policy_dir)
        made_for = (self.network.info.get("vehicle") or {}).get("content_sha256")
        if made_for is not None and made_for != vehicle.content_hash and not allow_other_vehicle:
            raise InputError(
                f"{self.policy_dir}: policy trained for another vehicle "
                f"({self.network.info['vehicle'].get('name', '?')}, {str(made_for)[:12]}) than "
                f"{vehicle.params.name!r} ({vehicle.content_hash[:12]}); train one for it, or force it"
            )
        self.features = FeatureExtractor(self.network.features)
        if horizon is not None and horizon < self.features.preview_length:
            raise InputError(
                f"horizon {horizon}: the policy in {self.policy_dir} reads a preview of "
                f"{self.features.preview_length} steps"
            )
        self._preview_steps = max(int(horizon or 0), self.features.preview_length, 1)
        margin = self.network.info.get("ood_margin", DEFAULT_OOD_MARGIN) if ood_margin is None else ood_margin
        if not margin >= 0:
            raise InputError(f"ood_margin {margin}: must be non-negative")
        self.ood_margin = float(margin)
        lo, hi = self.network.widened_ranges(self.ood_margin)
        self._lo, self._hi = lo.tolist(), hi.tolist()
        self._fallback = fallback or RulePolicy(vehicle)
        self._build_fast_path()
        self._build_ood_detector(ood)
        self._build_battery_model()
        self.fallbacks = 0
        """Steps decided by the rule because an input was out of range (since the last reset)."""
        self.fallbacks_by_cause = {"box": 0, "distance": 0}
        """The fallbacks by what flagged them: a feature outside the box, or the distance."""
        self._projections = 0
        self._c_counts = bytearray(8)
        """The compiled step's projections (one int64, native byte order)."""
        self._build_backend(backend)

    @property
    def projections(self) -> int:
        """Steps where the safety layer moved u for the battery's power or SOC bounds."""
        return self._projections + int.from_bytes(self._c_counts, sys.byteorder, signed=True)

    @projections.setter
    def projections(self, value: int) -> None:
        self._projections = int(value)
        self._c_counts[:] = bytes(8)

    @property
    def input_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(lower, upper) per feature, in ``features.names`` order: the training data's input
        ranges widened by ``ood_margin``; a feature outside them makes the rule decide."""
        return tuple(self._lo), tuple(self._hi)

    @property
    def safety_limits(self) -> SafetyLimits:
        """The safety layer's limits and the constants of its bisection."""
        return SafetyLimits(
            battery_power_coefficients=self._b,
            power_limit_w=self._p_max,
            soc_lower=self._soc_lower,
            soc_upper=self._soc_upper,
            soc_safe_lower=self._soc_safe_lo,
            soc_safe_upper=self._soc_safe_hi,
            bisection_steps=_BISECTION_STEPS,
            bisection_gap=_BISECTION_GAP,
        )

    # -- network ---------------------------------------------------------------------------------

    def _build_fast_path(self) -> None:
        """Folded layers with the bias as an extra column, so one layer is one dot and one tanh."""
        weights, biases = self.network.folded()
        n_in = self.network.n_inputs
        self._x_buffer = np.ones(n_in + 1)
        self._x = self._x_buffer[:n_in]
        self._hidden: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        previous = self._x_buffer
        for w, b in zip(weights[:-1], biases[:-1], strict=True):
            buffer = np.ones(w.shape[0] + 1)
            self._hidden.append((np.ascontiguousarray(np.column_stack([w, b])), previous, buffer[:-1]))
            previous = buffer
        self._last_input = previous
        self._u0_row = np.ascontiguousarray(np.append(weights[-1][0], biases[-1][0]))

    def network_u0(self, x: np.ndarray) -> float:
        """The network's u(k) for raw features ``x`` (no safety layer)."""
        if x is not self._x:
            self._x[:] = x
        for w, src, dst in self._hidden:
            np.dot(w, src, out=dst)
            np.tanh(dst, out=dst)
        return float(np.dot(self._u0_row, self._last_input))

    def network_output(self, x: np.ndarray) -> np.ndarray:
        """The whole sequence u(k) .. u(k+N-1) for raw features (rows), no safety layer."""
        return self.network.forward(x)

    def _build_ood_detector(self, ood: str | None) -> None:
        recorded = self.network.info.get("ood")
        method = ood or (recorded.get("method") if isinstance(recorded, dict) else None) or "box"
        if method not in ("box", "mahalanobis"):
            raise InputError(f"ood {method!r}: 'box' or 'mahalanobis'")
        self.ood_method = method
        self._distance: np.ndarray | None = None
        self._distance_out = np.empty(0)
        self.distance_threshold = float("inf")
        if method == "mahalanobis":
            threshold = recorded.get("threshold") if isinstance(recorded, dict) else None
            if self.network.ood_mean is None or threshold is None:
                raise InputError(
                    f"{self.policy_dir}: ood 'mahalanobis' needs a policy trained with its detector"
                )
            self._distance = np.ascontiguousarray(self.network.folded_distance())
            self._distance_out = np.empty(self._distance.shape[0])
            self.distance_threshold = float(threshold)

    @property
    def distance_guard(self) -> tuple[np.ndarray, float] | None:
        """([A | a], threshold) with the squared distance |A x + a|^2 of raw features x, or None
        for the box alone."""
        if self._distance is None:
            return None
        return self._distance.copy(), self.distance_threshold

    def distance_sq(self, x: np.ndarray) -> float:
        """Squared Mahalanobis distance of raw features ``x`` (the per-step path's form)."""
        if self._distance is None:
            raise InputError("the policy's ood detector is the box alone")
        if x is not self._x:
            self._x[:] = x
        np.dot(self._distance, self._x_buffer, out=self._distance_out)
        return float(np.dot(self._distance_out, self._distance_out))

    # -- back end ----------------------------------------------------------------------------------

    def _build_backend(self, backend: str | None) -> None:
        requested = backend or os.environ.get(BACKEND_ENV) or "auto"
        if requested not in BACKENDS:
            raise InputError(f"backend {requested!r}: one of {', '.join(BACKENDS)}")
        self.backend_requested = requested
        self._step: CompiledStep | None = None
        self._step_decide: Callable[[Observation, bytearray], Decision | float | int] | None = None
        self.backend = "numpy"
        """The back end in use: ``"c"`` or ``"numpy"``."""
        self.compiled = "not requested"
        """Where the compiled step came from (``cache:PATH``, ``built:PATH``) or why there is none."""
        if requested == "numpy":
            return
        guards = CompiledGuards(
            features=self.features,
            lower=tuple(self._lo),
            upper=tuple(self._hi),
            distance=self._distance,
            distance_threshold=self.distance_threshold,
            limits=self.safety_limits,
            model=self._model,
        )
        step, self.compiled = load_compiled(self.network, guards)
        if step is None:
            if requested == "c":
                raise InputError(f"backend 'c' unavailable ({self.compiled}); use backend 'numpy' or 'auto'")
            return
        self.backend = "c"
        self._step, self._step_decide = step, step.decide

    def __getstate__(self) -> dict[str, object]:
        """Pickles without the compiled step (an extension module another process cannot import
        by name); unpickling loads it again (from the cache)."""
        state = self.__dict__.copy()
        state["_step"] = state["_step_decide"] = None
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        """Restore the state and the back end as requested."""
        self.__dict__.update(state)
        self._build_backend(self.backend_requested)

    # -- safety layer ----------------------------------------------------------------------------

    def _build_battery_model(self) -> None:
        model = self.vehicle.control_model
        self._model = model
        self._b = tuple(float(c) for c in model.battery_power_coefficients)
        self._p_max = float(model.power_limit_w)
        self._soc_lower = float(model.soc_lower)
        self._soc_upper = float(model.soc_upper)
        # largest one-step SOC change within the power limit; away from the bounds by more than
        # this, only the power limit can bind
        soc = np.linspace(self._soc_lower, self._soc_upper, _SOC_GRID_POINTS)
        change = max(
            float(np.max(np.abs(model.soc_next(soc, np.full_like(soc, p)) - soc)))
            for p in (self._p_max, -self._p_max)
        )
        step = _SOC_STEP_SAFETY * change
        self._soc_safe_lo = self._soc_lower + step
        self._soc_safe_hi = self._soc_upper - step

    def _battery_violation(self, u: float, soc: float, td: float, wm: float) -> int:
        """+1: discharges too hard (raise u); -1: charges too hard (lower u); 0: admissible."""
        b = self._b
        tm = (1.0 - u) * td
        pb = b[0] + b[1] * tm + b[2] * wm + b[3] * tm * tm + b[4] * tm * wm + b[5] * wm * wm
        if pb > self._p_max:
            return 1
        if pb < -self._p_max:
            return -1
        if self._soc_safe_lo < soc < self._soc_safe_hi:
            return 0
        soc_next = self._model.soc_next(soc, pb)
        if soc_next < self._soc_lower:
            return 1
        if soc_next > self._soc_upper:
            return -1
        return 0

    def safe_split(self, u: float, obs: Observation) -> float:
        """The admissible split nearest to ``u`` (see the module docstring, step 4)."""
        td = obs.demand_torque_nm
        if td <= 0.0 or not obs.moving:
            return 1.0
        if u != u:  # NaN: engine only
            u = 1.0
        u_hi = min(1.0, obs.engine_max_torque_nm / td)
        u_lo = max(0.0, 1.0 - obs.motor_max_torque_nm / td)
        if u_lo > u_hi:  # demand beyond both machines: engine at full load, the plant does the rest
            u_lo = u_hi
        u = min(max(u, u_lo), u_hi)
        soc, wm = obs.soc, obs.motor_speed_radps
        direction = self._battery_violation(u, soc, td, wm)
        if direction == 0:
            return u
        self.projections += 1
        bound = u_hi if direction > 0 else u_lo
        if self._battery_violation(bound, soc, td, wm) != 0:
            return bound  # nothing admissible: the least bad split; the plant protects itself
        bad, good = u, bound
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (bad + good)
            if self._battery_violation(mid, soc, td, wm) == 0:
                good = mid
            else:
                bad = mid
            if abs(good - bad) < _BISECTION_GAP:
                break
        return good

    # -- policy ----------------------------------------------------------------------------------

    def reset(self) -> None:
        """Zero the fallback and projection counts and reset the fallback rule."""
        self.fallbacks = 0
        self.fallbacks_by_cause = {"box": 0, "distance": 0}
        self.projections = 0  # both counts, the compiled step's too
        self._fallback.reset()

    def out_of_range(self, x: np.ndarray) -> bool:
        """True if a feature lies outside the widened training ranges (or is not finite)."""
        # a plain loop: any() over a generator costs more on the per-step path
        for v, lo, hi in zip(x.tolist(), self._lo, self._hi, strict=True):  # noqa: SIM110
            if not lo <= v <= hi:
                return True
        return False

    def ood_cause(self, x: np.ndarray) -> str | None:
        """Why the features ``x`` are out of distribution (``box``, ``distance``), or None."""
        if self.out_of_range(x):
            return "box"
        if self._distance is not None and self.distance_sq(x) > self.distance_threshold:
            return "distance"
        return None

    def decide(self, obs: Observation) -> Decision:
        """The network's u(k), or the rule's (a fallback) if a feature is out of range, through the
        safety layer. Braking and standstill: engine only, without the network."""
        step = self._step_decide
        if step is not None:  # the compiled step: the network's decision, or why there is none
            result = step(obs, self._c_counts)
            if result.__class__ is Decision:
                return result  # type: ignore[return-value]
            if result.__class__ is float:
                return Decision(result)  # type: ignore[arg-type]
            if result == IDLE:
                return _ENGINE_ONLY
            self.fallbacks += 1
            self.fallbacks_by_cause["box" if result == BOX else "distance"] += 1
            assert self._step is not None
            u = self._step.safe_split(self._fallback.decide(obs).u, obs, self._c_counts)
            return Decision(u, fallback=True)
        if not obs.moving or obs.demand_torque_nm <= 0.0:
            return _ENGINE_ONLY
        x = self.features(obs, self._x)
        cause = self.ood_cause(x)
        if cause is not None:
            self.fallbacks += 1
            self.fallbacks_by_cause[cause] += 1
            return Decision(self.safe_split(self._fallback.decide(obs).u, obs), fallback=True)
        return Decision(self.safe_split(self.network_u0(x), obs))

    def describe(self) -> dict[str, object]:
        """The policy folder, the network's features and structure, the training data's hash, the counts."""
        info = self.network.info
        data = info.get("training_data", {})
        return {
            "name": self.name,
            "policy_dir": str(self.policy_dir),
            "features": list(self.network.features),
            "horizon": self.network.horizon,
            "hidden_layers": self.network.hidden_layers,
            "ood_margin": self.ood_margin,
            "ood": self.ood_method,
            "ood_distance_threshold": None if self._distance is None else self.distance_threshold,
            "training_data_hash": data.get("hash") if isinstance(data, dict) else None,
            "out_of_range_fallbacks": self.fallbacks,
            "fallbacks_box": self.fallbacks_by_cause["box"],
            "fallbacks_distance": self.fallbacks_by_cause["distance"],
            "safety_projections": self.projections,
            "fallback_strategy": self._fallback.name,
            "backend": self.backend,
            "backend_requested": self.backend_requested,
            "compiled": self.compiled,
        }
