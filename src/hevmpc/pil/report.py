"""The results of a PIL run: per strategy (``StrategyResult``) and whole (``PilReport``), and
their files, ``pil.json`` and one ``trace_STRATEGY.csv`` per strategy (docs/pil.md, Output).

Per strategy the summary gives the time per step on the target (emulated: QEMU's wall time on
this machine, not a real Cortex-A9's), the executed instructions (exact) and an estimate in ms
for a 1.5 GHz Cortex-A9 at an assumed IPC, and whether the decisions equal the host build's and
the Python policy's on every step: u to the strategy's tolerance and the requested engine state
exactly (full operation; every paper controller leaves it to the plant).
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.pil.counting import METHOD, Counts
from hevmpc.pil.policy import PilPolicy
from hevmpc.pil.protocol import ENGINE_NAMES, REASONS, SOURCES, FloatArray

PIL_JSON = "pil.json"
CLOCK_HZ = 1.5e9
"""The paper's MicroAutoBox III: ARM Cortex-A9 at 1.5 GHz."""
ASSUMED_IPC = 1.0
"""Instructions per cycle assumed for the millisecond estimate (an assumption, not a measurement)."""
TIMING_NOTE = {
    "cortex-a9": (
        "emulated: wall time inside the controller process around the controller call "
        "(clock_gettime CLOCK_MONOTONIC) while qemu-arm -cpu cortex-a9 emulates it on this host; "
        "not the speed of a real Cortex-A9"
    ),
    "host": (
        "native: wall time inside the host build around the controller call (clock_gettime CLOCK_MONOTONIC)"
    ),
}


def _stats(values: FloatArray, prefix: str, median: bool = False) -> dict[str, float]:
    if values.size == 0:
        return {}
    out = {
        f"{prefix}_min": float(np.min(values)),
        f"{prefix}_mean": float(np.mean(values)),
        f"{prefix}_max": float(np.max(values)),
    }
    if median:
        out[f"{prefix}_median"] = float(np.median(values))
    return out


def _max_difference(a: FloatArray, b: FloatArray) -> float | None:
    """Largest |a - b|, NaN equal to NaN; None if ``b`` covers fewer steps."""
    if b.size != a.size or a.size == 0:
        return None
    both_nan = np.isnan(a) & np.isnan(b)
    diff = np.where(both_nan, 0.0, np.abs(a - b))
    return float(np.max(np.where(np.isnan(diff), np.inf, diff)))


@dataclass
class StrategyResult:
    """The PIL run of one strategy: per-step records and the verdicts."""

    name: str
    target: str
    status: str
    """``ok``, ``crashed``, ``stalled`` or ``protocol``."""
    tolerance: float
    describe: dict[str, object]
    policy: PilPolicy | None = None
    message: str = ""
    output: str = ""
    counts: Counts | None = None
    count_error: str = ""
    has_host_shadow: bool = False

    @property
    def steps(self) -> int:
        """Number of steps the controller answered."""
        return len(self.policy.records) if self.policy else 0

    def u(self) -> FloatArray:
        """The target's u at each step (empty if it never ran)."""
        return self.policy.u() if self.policy else np.empty(0)

    def host_u(self) -> FloatArray:
        """The host build's u at each step; the target's own when the target is the host."""
        if not self.policy:
            return np.empty(0)
        return self.policy.shadow_u("host") if self.has_host_shadow else self.u()

    def python_u(self) -> FloatArray:
        """The Python policy's u at each step it answered."""
        return self.policy.shadow_u("python") if self.policy else np.empty(0)

    def host_difference(self) -> float | None:
        """Largest difference of the target's u from the host build's; None unless both cover every step."""
        return _max_difference(self.u(), self.host_u())

    def python_difference(self) -> float | None:
        """Largest difference of the target's u from the Python policy's; None unless both cover all steps."""
        return _max_difference(self.u(), self.python_u())

    def engine_mismatches(self, shadow: str) -> int | None:
        """Steps whose requested engine state differs from shadow ``shadow``'s (``host`` or
        ``python``); None unless both cover every step."""
        if not self.policy:
            return None
        mine = self.policy.engine()
        other = mine if shadow == "host" and not self.has_host_shadow else self.policy.shadow_engine(shadow)
        if other.size != mine.size or mine.size == 0:
            return None
        return int(np.count_nonzero(mine != other))

    def matches_host(self) -> bool:
        """Whether the run ended ``ok`` and its decisions equal the host build's at every step (u
        to ``tolerance``, the engine state exactly)."""
        d = self.host_difference()
        ok = self.status == "ok" and d is not None and d <= self.tolerance
        return ok and self.engine_mismatches("host") == 0

    def matches_python(self) -> bool:
        """Whether the run ended ``ok`` and its decisions equal the Python policy's at every step
        (u to ``tolerance``, the engine state exactly)."""
        d = self.python_difference()
        ok = self.status == "ok" and d is not None and d <= self.tolerance
        return ok and self.engine_mismatches("python") == 0

    def summary(self) -> dict[str, Any]:
        """The strategy's entry in ``pil.json``: status, timing, instructions, agreement, what decided."""
        out: dict[str, Any] = {"status": self.status, "steps": self.steps}
        if self.message:
            out["message"] = self.message
        if self.output:
            out["output"] = self.output
        records = self.policy.records if self.policy else []
        out |= _stats(np.array([r.reply.elapsed_us for r in records]), "us", median=True)
        if self.counts is not None:
            c = self.counts
            out |= _stats(c.total, "instructions")
            out["instructions_steps"] = len(c.steps)
            out["instructions_counted_steps"] = c.steps
            out["instructions_own_mean"] = float(np.mean(c.own)) if c.own.size else None
            out["instructions_library_mean"] = float(np.mean(c.total - c.own)) if c.own.size else None
            out["instructions_replay_identical"] = c.replay_identical
            out["instructions_address_ranges"] = c.ranges.describe()
            scale = 1e3 / (ASSUMED_IPC * CLOCK_HZ)
            out["estimate_ms_cortex_a9_1p5ghz"] = {
                "min": float(np.min(c.total)) * scale,
                "mean": float(np.mean(c.total)) * scale,
                "max": float(np.max(c.total)) * scale,
                "assumption": f"estimate: instructions / ({ASSUMED_IPC:g} instruction per cycle x 1.5 GHz)",
            }
        elif self.count_error:
            out["instructions_error"] = self.count_error
        if self.has_host_shadow and self.policy:
            out |= _stats(self.policy.shadow_us("host"), "host_us", median=True)
        out["matches_host"] = self.matches_host()
        out["max_abs_difference_host"] = self.host_difference()
        out["matches_python"] = self.matches_python()
        out["max_abs_difference_python"] = self.python_difference()
        out["engine_state_mismatches_host"] = self.engine_mismatches("host")
        out["engine_state_mismatches_python"] = self.engine_mismatches("python")
        out["tolerance"] = self.tolerance
        if records:
            names = SOURCES[self.name]
            sources = Counter(names[r.reply.source] for r in records)
            out["fallbacks"] = int(sum(r.reply.fallback for r in records))
            out["decided_by"] = dict(sorted(sources.items()))
            engine = Counter(ENGINE_NAMES[r.reply.engine] for r in records)
            out["engine_requests"] = dict(sorted(engine.items()))
            if self.name == "nmpc":
                reasons = Counter(REASONS[r.reply.reason] for r in records if r.reply.fallback)
                out["fallback_reasons"] = dict(sorted(reasons.items()))
                iterations = np.array(
                    [r.reply.iterations for r in records if names[r.reply.source] == "nmpc"]
                )
                # full operation: summed over the step's NLPs (one a solved schedule)
                out |= _stats(iterations.astype(float), "sqp_iterations")
        out["controller"] = self.describe
        return out

    def trace_rows(self) -> list[dict[str, object]]:
        """One row a step for ``trace_STRATEGY.csv`` (NaN instructions on steps not counted)."""
        if not self.policy:
            return []
        counted = {}
        if self.counts is not None:
            counted = {
                k: (t, o)
                for k, t, o in zip(self.counts.steps, self.counts.total, self.counts.own, strict=True)
            }
        host = self.policy.shadow_u("host") if self.has_host_shadow else None
        python = self.python_u()
        host_engine = self.policy.shadow_engine("host") if self.has_host_shadow else None
        python_engine = self.policy.shadow_engine("python")
        rows = []
        for k, r in enumerate(self.policy.records):
            total, own = counted.get(k, (math.nan, math.nan))
            rows.append(
                {
                    "step": k,
                    "u_target": r.reply.u,
                    "u_host": host[k] if host is not None and k < host.size else r.reply.u,
                    "u_python": python[k] if k < python.size else math.nan,
                    "us_target": r.reply.elapsed_us,
                    "us_host": r.shadows["host"][1] if "host" in r.shadows else r.reply.elapsed_us,
                    "engine_target": ENGINE_NAMES[r.reply.engine],
                    "engine_host": ENGINE_NAMES[
                        host_engine[k] if host_engine is not None and k < host_engine.size else r.reply.engine
                    ],
                    "engine_python": ENGINE_NAMES[python_engine[k]] if k < python_engine.size else "",
                    "fallback": int(r.reply.fallback),
                    "source": SOURCES[self.name][r.reply.source],
                    "reason": REASONS[r.reply.reason] if self.name == "nmpc" else "",
                    "iterations": r.reply.iterations,
                    "instructions": total,
                    "instructions_own": own,
                }
            )
        return rows


@dataclass
class PilReport:
    """A PIL run of one or more strategies on one cycle and target."""

    target: str
    cycle: str
    steps: int
    toolchains: dict[str, Any]
    strategies: dict[str, StrategyResult] = field(default_factory=dict)
    count_steps: int = 0
    not_ported: dict[str, str] = field(default_factory=dict)
    """Strategies asked for but without a port for the vehicle's operation, and why."""
    operation: str = "paper"
    """The vehicle's operation (``paper`` or ``full``): which ports ran."""

    @property
    def matches_host(self) -> bool:
        """Whether there is a strategy and every one matches its host build."""
        return bool(self.strategies) and all(s.matches_host() for s in self.strategies.values())

    @property
    def matches_python(self) -> bool:
        """Whether there is a strategy and every one matches its Python policy."""
        return bool(self.strategies) and all(s.matches_python() for s in self.strategies.values())

    def instruction_ratios(self) -> dict[str, float]:
        """Mean instructions per step of one strategy over another's (``nmpc/dnn``, ``nmpc/rule``,
        ``dnn/rule``), for the pairs both counted on the same steps (the same run length and
        ``count_steps``: ``select_steps`` picks the same ones)."""
        counted = {
            name: s.counts
            for name, s in self.strategies.items()
            if s.counts is not None and s.counts.total.size and s.counts.total.mean() > 0
        }
        ratios = {}
        for a, b in (("nmpc", "dnn"), ("nmpc", "rule"), ("dnn", "rule")):
            ca, cb = counted.get(a), counted.get(b)
            if ca is not None and cb is not None and list(ca.steps) == list(cb.steps):
                ratios[f"{a}/{b}"] = float(np.mean(ca.total) / np.mean(cb.total))
        return ratios

    def to_json(self) -> dict[str, Any]:
        """The content of ``pil.json``: the verdicts, each strategy's summary, how timing and counts work."""
        emulated = self.target != "host"
        return {
            "target": self.target,
            "cycle": self.cycle,
            "steps": self.steps,
            "operation": self.operation,
            "matches_host": self.matches_host,
            "matches_python": self.matches_python,
            "strategies": {name: s.summary() for name, s in self.strategies.items()},
            "instructions_mean_ratio": self.instruction_ratios(),
            "not_ported": dict(self.not_ported),
            "emulated": emulated,
            "timing": TIMING_NOTE[self.target],
            "instructions": METHOD if emulated else "not counted on the host",
            "count_steps": self.count_steps if emulated else 0,
            "matches_host_means": (
                "the target's decision equals the host build's on every step, to the tolerance"
                if emulated
                else "the target is the host build"
            ),
            "matches_python_means": (
                "the target's decision equals the Python policy's on every step, to the tolerance"
            ),
            "toolchains": self.toolchains,
        }

    def save(self, directory: Path) -> None:
        """``pil.json`` and the per-step traces into ``directory``."""
        (directory / PIL_JSON).write_text(json.dumps(self.to_json(), indent=2) + "\n")
        for name, result in self.strategies.items():
            rows = result.trace_rows()
            if not rows:
                continue
            with open(directory / f"trace_{name}.csv", "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
                writer.writeheader()
                for row in rows:
                    writer.writerow(
                        {k: format(v, ".17g") if isinstance(v, float) else v for k, v in row.items()}
                    )
