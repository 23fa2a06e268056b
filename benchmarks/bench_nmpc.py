"""NMPC per-step decision time of each model and solver at several horizons, and the fuel.

For every prediction model (``polynomial``: the paper's Eq. 2; ``smooth``: B-splines of the
plant's maps), solver (IPOPT, fatrop, SQP in CasADi, ``sqp-c``: the same SQP as C compiled on the
host) and horizon N, runs the NMPC through ``simulate`` on a cycle (default WLTC class 3) and
reports the per-step decision time the simulator measures (``compute_us``: solve plus the
policy's own work, the seed included): median, p99 and max, plus the bare solver call's median,
the SOC-corrected fuel, SQP steps the rescue solver answered, fallbacks and constraint
violations. Per model the fuel must agree across solvers (they solve the same NLP to their
tolerance); the script says so.

``do-mpc`` (if installed: ``pip install do-mpc``) is the same problem in do-mpc 5: a discrete
model on the NMPC's own stage function (SOC(k+1), fuel, battery power), the same stage cost,
battery-power row, SOC box and time-varying u bounds (as nonlinear constraints; do-mpc's bounds
are constant), the preview as time-varying parameters, and IPOPT with the NMPC's IPOPT settings
(tolerance, mu_init, warm start of the multipliers, which do-mpc passes on by itself), called
through ``make_step`` as a do-mpc user would: its time includes do-mpc's own bookkeeping. Every
solver's median is also given as do-mpc's median over it (``x do-mpc``), same model and N, same
run.

Goals: median below ~1 ms at N = 10 with the default model and solver (and, from the issue
before, below 0.5 ms with max below 5 ms at N = 20 on the polynomial model); ``sqp-c`` at least
15 times faster than do-mpc at N = 10 on the smooth model. The defaults in ``default_nmpc.toml``
are chosen from this table and the fuel against the DP (docs/nmpc.md). Timings depend on what
else runs on the machine: the load average is printed with the table; ``--repeats`` runs each
configuration again, in turn with the others, and takes the median over all its steps.

    .venv/bin/python benchmarks/bench_nmpc.py [--cycle wltc3] [--models polynomial smooth]
        [--horizons 10 20 30] [--solvers ipopt fatrop sqp sqp-c do-mpc] [--repeats 1] [--jit]
        [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.nmpc import NmpcPolicy
from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS, NmpcProblem, StageData
from hevmpc.policies.nmpc_settings import MODEL_NAMES, SOLVER_NAMES, NmpcSettings, default_nmpc_settings
from hevmpc.sim.simulator import simulate
from hevmpc.vehicle.vehicle import Vehicle

FUEL_AGREEMENT = 1e-4
"""Relative difference in SOC-corrected fuel up to which solvers count as agreeing."""
DO_MPC = "do-mpc"
REFERENCE = DO_MPC
"""The column every solver's median is compared with (``x do-mpc``)."""


class DoMpcPolicy(Policy):
    """The NMPC's problem (``NmpcProblem``) in do-mpc: the same stage function, cost and bounds;
    IPOPT with the NMPC's IPOPT settings; one ``make_step`` per decision."""

    name = DO_MPC

    def __init__(self, vehicle: Vehicle, problem: NmpcProblem, settings: NmpcSettings) -> None:
        import do_mpc

        super().__init__(vehicle)
        self.problem, self.settings = problem, settings
        n = problem.horizon
        stage = problem.stage_function()
        model = do_mpc.model.Model("discrete", "SX")
        soc = model.set_variable("_x", "soc")
        u = model.set_variable("_u", "u")
        p = model.set_variable("_tvp", "p", shape=(len(STAGE_PARAMETERS), 1))
        lo = model.set_variable("_tvp", "u_lower")
        hi = model.set_variable("_tvp", "u_upper")
        soc_next, fuel_g, power = stage(soc, u, p)
        idle = 1 - p[STAGE_PARAMETERS.index("driving")]
        cost = fuel_g + problem.equivalence_factor(soc) * (soc_next - soc)
        cost += problem.idle_split_weight_g * idle * u * u
        sb = problem.soc_bounds
        floor = problem.soc_lower + sb.lower_backoff
        if problem.soft:
            shortfall = ca.fmax(floor - soc_next, 0)
            cost += sb.penalty_g * shortfall * shortfall
        model.set_expression("stage_cost", cost)
        model.set_expression("battery_power", power / problem.power_limit_w)
        model.set_expression("above_u_upper", u - hi)
        model.set_expression("below_u_lower", lo - u)
        model.set_rhs("soc", soc_next)
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        o = settings.ipopt
        mpc.settings.n_horizon = n
        mpc.settings.t_step = problem.sample_time_s
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": o.tolerance,
            "ipopt.max_iter": o.max_iterations,
            "ipopt.mu_init": o.mu_init,
            "ipopt.warm_start_init_point": "yes" if o.warm_start_multipliers else "no",
            "ipopt.linear_solver": o.linear_solver,
        }
        mpc.set_objective(lterm=model.aux["stage_cost"], mterm=ca.SX(0))
        mpc.bounds["lower", "_x", "soc"] = floor - (sb.max_violation if problem.soft else 0.0)
        mpc.bounds["upper", "_x", "soc"] = problem.soc_upper + sb.max_violation
        mpc.bounds["lower", "_u", "u"] = 0.0
        mpc.bounds["upper", "_u", "u"] = 1.0
        # do-mpc's constraints take the model's expressions as set up (its own symbols)
        mpc.set_nl_cons("battery_power", model.aux["battery_power"], ub=1.0)
        mpc.set_nl_cons("u_upper", model.aux["above_u_upper"], ub=0.0)
        mpc.set_nl_cons("u_lower", model.aux["below_u_lower"], ub=0.0)
        self._tvp = mpc.get_tvp_template()
        # the template's flat layout, so that a step fills it with one assignment (an entry at a
        # time costs ~1 ms a step in casadi.tools: that would be this wrapper's cost, not do-mpc's)
        self._index = {
            name: np.array([np.ravel(self._tvp.f["_tvp", k, name]) for k in range(n + 1)])
            for name in ("p", "u_lower", "u_upper")
        }
        self._values = np.zeros(self._tvp.master.shape[0])
        mpc.set_tvp_fun(lambda t_now: self._tvp)
        mpc.setup()
        self._mpc = mpc
        solve = mpc.solve

        def timed_solve() -> None:
            t0 = time.perf_counter()
            solve()
            self._solve_s.append(time.perf_counter() - t0)
            self.iterations.append(int(mpc.solver_stats["iter_count"]))

        mpc.solve = timed_solve  # type: ignore[method-assign]
        self.iterations: list[int] = []
        """IPOPT iterations of every solve."""
        self._x0 = np.zeros((1, 1))
        self._solve_s: list[float] = []
        self._started = False

    @property
    def preview_steps(self) -> int:
        return self.problem.horizon

    def reset(self) -> None:
        self._started = False

    def decide(self, obs: Observation) -> Decision:
        n = self.problem.horizon
        stage = StageData.from_preview(obs.preview, n, self.settings.min_split_interval)
        last = [*range(n), n - 1]  # do-mpc's template has N + 1 entries: the last repeats
        v, i = self._values, self._index
        v[i["p"]] = stage.parameters[:, last].T
        v[i["u_lower"][:, 0]] = stage.u_lower[last]
        v[i["u_upper"][:, 0]] = stage.u_upper[last]
        self._tvp.master = ca.DM(v)
        self._x0[0, 0] = obs.soc
        if not self._started:
            self._mpc.x0 = self._x0
            self._mpc.set_initial_guess()
            self._started = True
        u = float(self._mpc.make_step(self._x0)[0, 0])
        ok = bool(self._mpc.solver_stats["success"])
        return Decision(min(max(u, 0.0), 1.0), not ok)

    def solve_times_s(self) -> list[float]:
        """Wall time of each ``MPC.solve`` (the IPOPT call) since the last call."""
        times, self._solve_s = self._solve_s, []
        return times


def do_mpc_available() -> bool:
    try:
        import do_mpc  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class Run:
    """One configuration: its policy, built once, and what its closed loops measured."""

    model: str
    solver: str
    horizon: int
    policy: Policy
    build_s: float
    describe: dict[str, Any]
    compute_us: list[np.ndarray] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)
    rescues: int = 0
    summary: dict[str, Any] = field(default_factory=dict)


def build(vehicle: Vehicle, model: str, solver: str, horizon: int, jit: bool) -> Run:
    settings = default_nmpc_settings().model_copy(update={"jit": jit, "model": model})
    t0 = time.perf_counter()
    if solver == DO_MPC:
        problem = NmpcPolicy(vehicle, horizon=horizon, settings=settings, solver="sqp").problem
        policy: Policy = DoMpcPolicy(vehicle, problem, settings)
        return Run(model, solver, horizon, policy, time.perf_counter() - t0, {"solver": DO_MPC})
    nmpc = NmpcPolicy(vehicle, horizon=horizon, settings=settings, solver=solver)  # type: ignore[arg-type]
    run = Run(model, solver, horizon, nmpc, time.perf_counter() - t0, nmpc.solver.describe())
    inner = nmpc.solver.solve

    def timed(*args: Any, **kwargs: Any) -> Any:
        solution = inner(*args, **kwargs)
        run.solve_s.append(solution.solve_time_s)
        return solution

    nmpc.solver.solve = timed  # type: ignore[method-assign]
    return run


def measure(run: Run, cycle: Cycle) -> None:
    """One closed loop of ``run``'s policy on ``cycle``, added to its figures."""
    trajectory = simulate(cycle, run.policy, horizon=run.horizon)
    run.compute_us.append(np.asarray(trajectory["compute_us"]))
    policy = run.policy
    if isinstance(policy, NmpcPolicy):
        run.rescues += sum(policy.solver.rescues.values())
    elif isinstance(policy, DoMpcPolicy):
        run.solve_s += policy.solve_times_s()
    run.summary = trajectory.summary()


def row(run: Run) -> dict[str, Any]:
    us = np.concatenate(run.compute_us)
    s = run.summary
    return {
        "model": run.model,
        "solver": run.solver,
        "runs": run.describe["solver"],
        "compiled": run.describe.get("compiled", ""),
        "horizon": run.horizon,
        "steps": int(us.size),
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
        "solve_median_us": float(np.median(run.solve_s) * 1e6),
        "build_s": run.build_s,
        "fuel_kg_soc_corrected": s["fuel_kg_soc_corrected"],
        "soc_final": s["soc_final"],
        "rescues": run.rescues / len(run.compute_us),
        "fallbacks": s["fallbacks"],
        "constraint_violations": s["constraint_violations"],
    }


def main() -> None:
    solver_choices = [*SOLVER_NAMES, DO_MPC]
    default_solvers = [*SOLVER_NAMES, *([DO_MPC] if do_mpc_available() else [])]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycle", default="wltc3")
    parser.add_argument("--models", nargs="+", default=list(MODEL_NAMES), choices=MODEL_NAMES)
    parser.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 30])
    parser.add_argument("--solvers", nargs="+", default=default_solvers, choices=solver_choices)
    parser.add_argument("--repeats", type=int, default=1, help="closed-loop runs per configuration, in turn")
    parser.add_argument("--jit", action="store_true", help="compile the NLP to C (needs gcc)")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    vehicle = Vehicle.default()
    cycle = standard_cycle(args.cycle)
    runs = [
        build(vehicle, model, solver, n, args.jit)
        for model in args.models
        for n in args.horizons
        for solver in args.solvers
    ]
    load_before = os.getloadavg()
    for _ in range(args.repeats):
        for run in runs:
            measure(run, cycle)
    load = os.getloadavg()
    rows = [row(run) for run in runs]
    for r in rows:
        reference = [
            q
            for q in rows
            if (q["model"], q["horizon"], q["solver"]) == (r["model"], r["horizon"], REFERENCE)
        ]
        r["speedup_vs_do_mpc"] = reference[0]["median_us"] / r["median_us"] if reference else None
    defaults = default_nmpc_settings()
    print(
        f"{args.cycle}, {os.cpu_count()} cores, load average {load_before[0]:.1f} before, "
        f"{load[0]:.1f} {load[1]:.1f} {load[2]:.1f} after, repeats={args.repeats}, jit={args.jit}, "
        f"default model {defaults.model!r}, solver {defaults.solver!r}"
    )
    header = (
        f"| {'model':<10} | {'solver':<7} | {'N':>3} | {'median us':>9} | {'x do-mpc':>8} | {'p99 us':>8} | "
        f"{'max us':>8} | {'solve med us':>12} | {'build s':>7} | {'fuel kg (corr.)':>15} | {'rescues':>7} | "
        f"{'fallbacks':>9} | {'violations':>10} |"
    )
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for r in rows:
        ratio = f"{r['speedup_vs_do_mpc']:.1f}" if r["speedup_vs_do_mpc"] is not None else "-"
        name = r["solver"] if r["runs"] == r["solver"] else f"{r['solver']}>{r['runs']}"
        print(
            f"| {r['model']:<10} | {name:<7} | {r['horizon']:>3} | {r['median_us']:>9.0f} | {ratio:>8} | "
            f"{r['p99_us']:>8.0f} | {r['max_us']:>8.0f} | {r['solve_median_us']:>12.0f} | "
            f"{r['build_s']:>7.2f} | "
            f"{r['fuel_kg_soc_corrected']:>15.6f} | {r['rescues']:>7.0f} | {r['fallbacks']:>9} | "
            f"{r['constraint_violations']:>10} |"
        )
    for r in rows:
        if r["runs"] != r["solver"]:
            print(f"{r['solver']} ran as {r['runs']}: {r['compiled']}")
    for model in args.models:
        for n in args.horizons:
            fuels = [r["fuel_kg_soc_corrected"] for r in rows if r["horizon"] == n and r["model"] == model]
            spread = (max(fuels) - min(fuels)) / statistics.mean(fuels)
            verdict = "agree" if spread <= FUEL_AGREEMENT else "DISAGREE"
            print(
                f"{model}, N = {n}: closed-loop fuel across solvers {verdict} (relative spread {spread:.1e})"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "cycle": args.cycle,
                    "load_average": load,
                    "jit": args.jit,
                    "repeats": args.repeats,
                    "rows": rows,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
