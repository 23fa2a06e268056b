"""Forecast step cost: one forecaster call (the next N steps' speed and acceleration from the
samples seen so far), timed per step with ``perf_counter_ns`` over a drive.

Goal (issue 17): the ``markov`` forecast at most 20 us median per step (N = 10), ``nn`` 50 us. Also reported:
the whole forecast preview of the drive (every step's forecast plus the demand, shaft speeds and
limits through ``Vehicle.demand_from_speed``, done once before the closed loop), per step.

``--study`` prints instead the measurements of docs/preview.md: the forecasts' speed RMSE by
horizon step on the built-in trained and untrained drives and the standard cycles (pooled over
each set's steps), and the NMPC (N = 10) with each preview on route-untrained-01, -02 and UDDS:
fuel against the DP held to the run's own final SOC, violations and fallbacks. ``--figure PNG``
writes the RMSE table as the forecast-quality figure (``docs/figures/forecast_rmse.png``), without
the closed-loop runs.

    .venv/bin/python benchmarks/bench_forecast.py [--cycle route-untrained-01] [--horizon 10]
                                                  [--repeats 3] [--study] [--figure PNG]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.registry import resolve_cycle
from hevmpc.policies.base import PREVIEW_FIELDS
from hevmpc.preview import (
    ConstantForecaster,
    DecayForecaster,
    Forecaster,
    forecast_preview,
    make_forecaster,
    pooled_rmse_mps,
    shipped_predictor,
)
from hevmpc.preview.predictor import route_of
from hevmpc.vehicle.vehicle import Vehicle

GOAL_MARKOV_US = 20.0


def step_costs_us(forecaster: Forecaster, cycle: Cycle, horizon: int) -> np.ndarray:
    """Each step's forecast call, with the route position on a route drive (as the simulator)."""
    speed = cycle.speed_mps
    dt = float(cycle.sample_time_s)
    position = np.concatenate([[0.0], np.cumsum(cycle.mean_speed_mps) * dt])
    on_route = route_of(cycle) is not None
    forecaster.reset()
    out = np.empty(len(speed) - 1)
    for k in range(len(speed) - 1):
        seen = speed[: k + 2]
        pos = float(position[k + 1]) if on_route else None
        t0 = time.perf_counter_ns()
        forecaster.forecast(seen, horizon, dt, pos)
        out[k] = (time.perf_counter_ns() - t0) / 1000.0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycle", default="route-untrained-01")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--study", action="store_true", help="RMSE and closed-loop tables instead")
    parser.add_argument("--figure", type=Path, help="write the RMSE figure to this PNG instead")
    args = parser.parse_args()
    if args.figure is not None:
        rmse_figure(args.horizon, args.figure)
        return
    if args.study:
        study(args.horizon)
        return
    vehicle = Vehicle.default()
    cycle = resolve_cycle(args.cycle)
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}")
    print(f"{cycle.name}: {cycle.n_steps} steps, N = {args.horizon}, best of {args.repeats} drives")
    print(f"{'forecaster':<18} {'median_us':>9} {'p99_us':>8} {'preview_us_per_step':>20}")
    kinds: list[tuple[str, Forecaster | None]] = [
        ("constant", ConstantForecaster()),
        ("decay", DecayForecaster()),
        ("markov", shipped_predictor()),
        ("markov (sampled)", shipped_predictor(sample=True, seed=0)),
        ("nn", make_forecaster("nn")),
    ]
    verdict = ""
    for label, forecaster in kinds:
        assert forecaster is not None
        runs = [step_costs_us(forecaster, cycle, args.horizon) for _ in range(args.repeats)]
        best = min(runs, key=lambda r: float(np.median(r)))
        whole = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            forecast_preview(vehicle, cycle, forecaster, args.horizon, PREVIEW_FIELDS)
            whole.append((time.perf_counter() - t0) / cycle.n_steps * 1e6)
        median = float(np.median(best))
        print(
            f"{label:<18} {median:>9.2f} {float(np.percentile(best, 99)):>8.2f} "
            f"{statistics.median(whole):>20.1f}"
        )
        if label == "markov":
            verdict = (
                f"markov median {median:.2f} us: {'within' if median <= GOAL_MARKOV_US else 'ABOVE'} the goal"
            )
    print(f"{verdict} of {GOAL_MARKOV_US:g} us")


def _previews() -> list[tuple[str, Forecaster | None]]:
    return [
        ("perfect", None),
        ("constant", ConstantForecaster()),
        ("decay", DecayForecaster()),
        ("markov", shipped_predictor()),
        ("markov-sampled", shipped_predictor(sample=True, seed=0)),
        ("nn", make_forecaster("nn")),
    ]


SETS = {
    "trained (route-trained-01..06)": [f"route-trained-{i:02d}" for i in range(1, 7)],
    "untrained (route-untrained-01..02)": ["route-untrained-01", "route-untrained-02"],
    "standard (udds, hwfet, wltc3)": ["udds", "hwfet", "wltc3"],
}
"""The drive sets of the RMSE table (the shipped chain, network and tau were fitted on the first)."""


def rmse_by_set(horizon: int) -> dict[str, dict[str, list[float]]]:
    """Each forecaster's speed RMSE by horizon step, pooled over each set's steps."""
    out: dict[str, dict[str, list[float]]] = {}
    for label, names in SETS.items():
        cycles = [resolve_cycle(n) for n in names]
        out[label] = {}
        for kind, forecaster in _previews()[1:]:
            assert forecaster is not None
            out[label][kind.replace("markov-sampled", "markov, sampled")] = pooled_rmse_mps(
                forecaster, cycles, horizon
            )
    return out


def rmse_figure(horizon: int, path: Path) -> None:
    """The RMSE table as the forecast-quality figure (``hevmpc.reports.figures.forecast_rmse``)."""
    from hevmpc.reports.figures import forecast_rmse

    path.parent.mkdir(parents=True, exist_ok=True)
    forecast_rmse(
        rmse_by_set(horizon),
        f"Forecast quality, N = {horizon}: shipped markov and nn, fitted on route-trained-01..06",
        path,
    )
    print(f"wrote {path}")


def study(horizon: int) -> None:
    from hevmpc.dp.reference import dp_reference
    from hevmpc.policies import make_policy
    from hevmpc.sim.simulator import simulate

    print(f"speed RMSE (m/s) by horizon step j = 1 .. {horizon - 1} (j = 0 is exact), N = {horizon}")
    for label, by_kind in rmse_by_set(horizon).items():
        print(label)
        for kind, rmse in by_kind.items():
            print(f"  {kind:<15} " + " ".join(f"{x:5.2f}" for x in rmse[1:]))
    vehicle = Vehicle.default()
    policy = make_policy("nmpc", vehicle, horizon=horizon)
    print(f"NMPC, N = {horizon}: fuel against the DP at the run's own final SOC")
    print(
        f"{'cycle':<20} {'preview':<15} {'fuel_kg':>8} {'soc_final':>9} {'vs_dp_eq_%':>10} "
        f"{'vs_perfect_%':>12} {'violations':>10} {'fallbacks':>9}"
    )
    for name in ("route-untrained-01", "route-untrained-02", "udds"):
        cycle = resolve_cycle(name)
        perfect_fuel = None
        for kind, forecaster in _previews():
            trajectory = simulate(cycle, policy, horizon=horizon, preview=forecaster or "perfect")
            s = trajectory.summary()
            ref = dp_reference(vehicle, cycle, trajectory.soc_initial, trajectory.soc_final)
            vs_dp = ref.keys(trajectory.fuel_kg)["vs_dp_eq_pct"] if ref else float("nan")
            if kind == "perfect":
                perfect_fuel = (trajectory.fuel_kg, vs_dp)
            assert perfect_fuel is not None
            print(
                f"{name:<20} {kind:<15} {s['fuel_kg']:>8.4f} {s['soc_final']:>9.4f} {vs_dp:>+10.2f} "
                f"{vs_dp - perfect_fuel[1]:>+12.2f} {s['constraint_violations']:>10d} {s['fallbacks']:>9d}"
            )


if __name__ == "__main__":
    main()
