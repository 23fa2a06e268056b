"""NMPC (hevmpc.policies.nmpc): settings, lambda, stage data, N = 1 against ECMS, fault paths.

Observations are built the way the simulator builds them (``preview_windows``), so faults can
be injected into a single step's preview.
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Any

import numpy as np
import pytest

from hevmpc.cycles.cycle import Cycle
from hevmpc.cycles.standard import standard_cycle
from hevmpc.errors import InputError
from hevmpc.policies import nmpc as nmpc_module
from hevmpc.policies.base import Observation, Preview
from hevmpc.policies.ecms import EcmsPolicy
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.nmpc import NmpcPolicy, load_equivalence_factor
from hevmpc.policies.nmpc_problem import STAGE_PARAMETERS, StageData
from hevmpc.policies.nmpc_settings import NmpcSettings, default_nmpc_settings, load_nmpc_settings
from hevmpc.policies.nmpc_solver import NmpcSolver
from hevmpc.policies.rule import RulePolicy
from hevmpc.policies.settings import default_settings
from hevmpc.sim.simulator import preview_windows
from hevmpc.vehicle.smooth_model import smooth_model

HORIZON = 10
G_PER_KG = 1000.0


def udds_head(seconds: int) -> Cycle:
    udds = standard_cycle("udds")
    return Cycle.from_arrays(f"udds-{seconds}", udds.time_s[: seconds + 1], udds.speed_mps[: seconds + 1])


def with_changes(settings: NmpcSettings, **sections: dict[str, object]) -> NmpcSettings:
    """``settings`` with some fields of its sections (or top-level fields, section "") changed."""
    top = dict(sections.pop("top", {}))
    for name, changes in sections.items():
        top[name] = getattr(settings, name).model_copy(update=changes)
    return settings.model_copy(update=top)


class Steps:
    """Observations of a cycle at a chosen SOC, as the simulator makes them."""

    def __init__(self, vehicle, cycle: Cycle, horizon: int) -> None:
        self.demand = vehicle.demand(cycle)
        self.windows = preview_windows(self.demand, horizon)

    def obs(self, k: int, soc: float, windows: dict[str, np.ndarray] | None = None) -> Observation:
        d = self.demand
        return Observation(
            k,
            soc,
            float(d.speed_mps[k]),
            float(d.accel_mps2[k]),
            float(d.demand_torque_nm[k]),
            float(d.motor_speed_radps[k]),
            float(d.engine_speed_radps[k]),
            float(d.engine_max_torque_nm[k]),
            float(d.motor_max_torque_nm[k]),
            bool(d.moving[k]),
            Preview(windows or self.windows, k),
        )

    def driving(self) -> list[int]:
        d = self.demand
        return [int(k) for k in np.flatnonzero(d.moving & (d.demand_torque_nm > 0))]


@pytest.fixture(scope="module")
def steps(vehicle) -> Steps:
    return Steps(vehicle, udds_head(300), HORIZON)


@pytest.fixture(scope="module")
def policy(vehicle) -> NmpcPolicy:
    return NmpcPolicy(vehicle, horizon=HORIZON)


# -- settings and lambda ---------------------------------------------------------------------------


def test_default_settings_load_and_a_typo_names_its_key(tmp_path):
    s = default_nmpc_settings()
    assert s.horizon == 10 and s.solver in {"ipopt", "fatrop", "sqp"}
    source = resources.files("hevmpc.policies").joinpath("default_nmpc.toml").read_text()
    copy = tmp_path / "copy.toml"
    copy.write_text(source)
    assert load_nmpc_settings(copy) == s
    bad = tmp_path / "bad.toml"
    bad.write_text(source.replace("mu_init = 1e-7", "mu_inti = 1e-7", 1))
    with pytest.raises(InputError, match=r"mu_inti: unknown key"):
        load_nmpc_settings(bad)
    with pytest.raises(InputError, match="cannot read"):
        load_nmpc_settings(tmp_path / "absent.toml")


def test_lambda_prefers_the_packaged_default_study(vehicle):
    lam, origin = load_equivalence_factor(vehicle)
    packaged = resources.files("hevmpc.dp").joinpath("default_lambda.json")
    if packaged.is_file():
        assert origin == "default_lambda.json"
        with resources.as_file(packaged) as path:
            assert lam == EquivalenceFactor.from_json(path)
    else:
        assert origin == "ecms-derived"


def test_lambda_falls_back_to_the_ecms_factor_and_says_so(vehicle, monkeypatch):
    monkeypatch.setattr(nmpc_module, "DEFAULT_LAMBDA_FILE", "no_such_lambda.json")
    lam, origin = load_equivalence_factor(vehicle)
    assert origin == "ecms-derived"
    b = vehicle.params.battery
    s0 = default_settings().ecms.equivalence_factor
    lhv_g = vehicle.params.engine.lower_heating_value_jpkg / G_PER_KG
    expected = -s0 * b.capacity_as * float(vehicle.control_model.voc_v(b.soc_reference)) / lhv_g
    assert lam.lambda0 == pytest.approx(expected) and lam.ka == 0.0 and lam.kb == 0.0
    assert lam.source["derived_from"] == "ecms.equivalence_factor"
    p = NmpcPolicy(vehicle, horizon=2)
    assert p.describe()["lambda_origin"] == "ecms-derived"


def test_lambda_file_is_used(vehicle, tmp_path):
    path = tmp_path / "lambda.json"
    EquivalenceFactor("quadratic", -300.0, -1000.0, 0.6).to_json(path)
    p = NmpcPolicy(vehicle, horizon=2, lambda_file=path)
    d: dict[str, Any] = p.describe()
    assert d["lambda_origin"] == f"file:{path}"
    assert d["lambda"]["lambda0"] == -300.0 and d["lambda"]["ka"] == -1000.0


@pytest.mark.parametrize("horizon", [10, 20, 30])
def test_the_horizon_is_the_length_of_the_plan_and_of_the_preview_it_reads(vehicle, horizon):
    p = NmpcPolicy(vehicle, horizon=horizon)
    steps = Steps(vehicle, udds_head(120), horizon)
    k = steps.driving()[5]
    result = p.step(steps.obs(k, 0.6))
    assert result.source == "nmpc" and result.solution is not None
    assert result.solution.u.shape == (horizon,) and result.solution.soc.shape == (horizon + 1,)
    # the plan spans the whole preview: u is pinned to 0 on its steps without traction
    idle = ~(steps.windows["moving"][k] & (steps.windows["demand_torque_nm"][k] > 0))
    assert idle.any() and np.all(result.solution.u[idle] == 0.0)
    # a preview of another length is refused, not cut or padded
    with pytest.raises(ValueError, match="simulate with the same horizon"):
        p.step(Steps(vehicle, udds_head(120), horizon - 1).obs(k, 0.6))


@pytest.mark.parametrize("model", ["polynomial", "smooth"])
def test_the_settings_choose_the_model(vehicle, model, tmp_path):
    settings = default_nmpc_settings().model_copy(update={"model": model})
    p = NmpcPolicy(vehicle, horizon=2, settings=settings)
    expected = vehicle.control_model if model == "polynomial" else smooth_model(vehicle)
    assert p.problem.model is expected and p.problem.model_name == model
    d: dict[str, Any] = p.describe()
    assert d["model"] == model and d["settings"]["model"] == model
    assert d["model_fit"]["fuel_rate_gps"]["rmse"] == expected.quality["fuel_rate_gps"].rmse
    source = resources.files("hevmpc.policies").joinpath("default_nmpc.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(source.replace('model = "', 'model = "map', 1))
    with pytest.raises(InputError, match=r"^.*bad.toml: model: "):
        load_nmpc_settings(bad)


# -- stage data -------------------------------------------------------------------------------------


def test_stage_data_bounds_and_regeneration(steps):
    k = next(k for k in range(len(steps.demand.speed_mps) - HORIZON) if steps.windows["moving"][k].all())
    stage = StageData.from_preview(Preview(steps.windows, k), HORIZON, 1e-6)
    w = {name: steps.windows[name][k] for name in steps.windows}
    td = w["demand_torque_nm"]
    drive = td > 0
    assert np.array_equal(stage.driving, drive)
    row = {name: stage.parameters[i] for i, name in enumerate(STAGE_PARAMETERS)}
    assert np.allclose(row["drive_torque_nm"], np.where(drive, td, 0.0))
    assert np.allclose(
        row["motor_only_torque_nm"], np.where(drive, 0.0, np.maximum(td, -w["motor_max_generator_torque_nm"]))
    )
    ub = np.minimum(1.0, w["engine_max_torque_nm"] / np.where(drive, td, 1.0))
    lb = np.maximum(0.0, 1.0 - w["motor_max_torque_nm"] / np.where(drive, td, 1.0))
    assert np.allclose(stage.u_upper[drive], ub[drive]) and np.allclose(stage.u_lower[drive], lb[drive])
    # where u has no effect it is free on [0, 1] (pinned by a tiny cost, not by equal bounds)
    assert np.all(stage.u_lower[~drive] == 0.0) and np.all(stage.u_upper[~drive] == 1.0)
    assert np.all(stage.u_upper - stage.u_lower >= 1e-6 - 1e-15) and stage.finite


def test_stage_data_rejects_a_preview_of_another_length(steps):
    with pytest.raises(ValueError, match="simulate with the same horizon"):
        StageData.from_preview(Preview(preview_windows(steps.demand, 5), 0), HORIZON, 1e-6)


# -- N = 1 is the instantaneous minimisation (ECMS) --------------------------------------------------


@pytest.mark.parametrize("model", ["polynomial", "smooth"])
def test_n1_is_the_instantaneous_minimisation_of_ecms(vehicle, steps, model):
    """With N = 1 the NMPC minimises fuel + lambda dSOC over one step: ECMS's cost on the same
    model at the matching factor s = -lambda LHV / (C Vc(SOC)). The NMPC's continuous optimum is
    never worse than ECMS's grid optimum, and better by at most what one grid cell can change the
    cost. The smooth model is nonconvex in u: the seed puts the solve in the best basin."""
    settings = default_nmpc_settings().model_copy(update={"model": model})
    lam = EquivalenceFactor("quadratic", -320.0, 0.0, 0.6)
    nmpc = NmpcPolicy(vehicle, horizon=1, equivalence_factor=lam, settings=settings)
    m = nmpc.problem.model
    assert nmpc.problem.model_name == model
    one = Steps(vehicle, udds_head(300), 1)
    lhv_g = vehicle.params.engine.lower_heating_value_jpkg / G_PER_KG
    dt = vehicle.sample_time_s
    base = default_settings().ecms.model_copy(update={"model": "polynomial", "soc_feedback_gain": 0.0})
    grid = base.split_grid_points
    fine = np.linspace(0.0, 1.0, 4001)
    checked = 0
    for k in steps.driving()[::7]:
        for soc in (0.5, 0.6, 0.7):
            obs = one.obs(k, soc)
            s = -lam(soc) * lhv_g / (m.capacity_as * float(m.voc_v(soc)))
            ecms = EcmsPolicy(vehicle, base.model_copy(update={"equivalence_factor": s}))
            ecms.model = m  # type: ignore[assignment]  # ECMS on the NMPC's model
            td, we, wm = obs.demand_torque_nm, obs.engine_speed_radps, obs.motor_speed_radps

            def cost(u, td=td, we=we, wm=wm, soc=soc):
                u = np.asarray(u, dtype=float)
                pb = m.battery_power_w((1.0 - u) * td, wm)
                return m.fuel_rate_gps(u * td, we) * dt + lam(soc) * (
                    m.soc_next(np.full_like(u, soc), pb) - soc
                )

            feasible = (fine * td <= obs.engine_max_torque_nm) & ((1 - fine) * td <= obs.motor_max_torque_nm)
            feasible &= m.battery_power_w((1 - fine) * td, wm) <= m.power_limit_w
            nmpc.reset()
            u_nmpc = nmpc.decide(obs).u
            u_ecms = ecms.decide(obs).u
            j_nmpc, j_ecms = float(cost(u_nmpc)), float(cost(u_ecms))
            j_fine = cost(fine)
            best = int(np.argmin(np.where(feasible, j_fine, np.inf)))
            cell = np.abs(fine - fine[best]) <= 1.0 / (grid - 1)
            resolution = float(np.max(np.abs(j_fine[cell & feasible] - j_fine[best])))
            assert j_nmpc <= j_ecms + 1e-6
            assert j_ecms - j_nmpc <= resolution + 1e-6
            assert j_nmpc <= float(j_fine[best]) + 1e-6
            checked += 1
    assert checked >= 30


# -- faults: each path injected ----------------------------------------------------------------------


def first_solved(policy: NmpcPolicy, steps: Steps, soc: float = 0.6) -> int:
    policy.reset()
    k = steps.driving()[5]
    result = policy.step(steps.obs(k, soc))
    assert result.reason == "ok" and not result.fallback
    return k


def test_iteration_limit_falls_back_to_the_shifted_plan_then_to_the_rule(vehicle, steps):
    policy = NmpcPolicy(vehicle, horizon=HORIZON)
    k = first_solved(policy, steps)
    assert policy.last_step is not None and policy.last_step.solution is not None
    plan = policy.last_step.solution.u.copy()
    limited = with_changes(
        policy.settings,
        ipopt={"max_iterations": 1},
        fatrop={"max_iterations": 1},
        sqp={"max_iterations": 1, "rescue": "none"},  # a warm-started rescue may converge in one
    )
    policy.solver = NmpcSolver(policy.problem, limited)  # inject the fault into the running policy
    sources = []
    for j in range(1, HORIZON):
        step = policy.step(steps.obs(k + j, 0.6))
        assert step.fallback and step.reason not in {"ok", "non-finite-input"}
        sources.append(step.source)
        if step.source == "shifted-plan":
            assert step.u == pytest.approx(float(plan[j]), abs=1e-9)
    # the plan stays feasible here (the SOC is mid-range), so it is followed to its end
    assert sources == ["shifted-plan"] * (HORIZON - 1)
    # the plan is used up after N - 1 steps: the rule decides
    step = policy.step(steps.obs(k + HORIZON, 0.6))
    assert step.fallback and step.source == "rule"
    assert step.u == RulePolicy(vehicle).decide(steps.obs(k + HORIZON, 0.6)).u
    assert sum(policy.fallback_reasons.values()) == HORIZON


def test_the_rescue_solver_answers_when_the_sqp_fails(vehicle, steps):
    """An SQP step that is not accepted is solved again by the rescue solver from the same guess;
    without a rescue the same step falls back."""
    one_iteration = with_changes(default_nmpc_settings(), sqp={"max_iterations": 1})
    policy = NmpcPolicy(vehicle, horizon=HORIZON, settings=one_iteration, solver="sqp")
    assert policy.solver.rescue_name == "fatrop"
    alone = NmpcPolicy(
        vehicle,
        horizon=HORIZON,
        settings=with_changes(one_iteration, sqp={"max_iterations": 1, "rescue": "none"}),
        solver="sqp",
    )
    rescued = 0
    last = ""
    for k in steps.driving()[:8]:
        obs = steps.obs(k, 0.6)
        policy.reset()
        alone.reset()
        step = policy.step(obs)
        plain = alone.step(obs)
        assert not step.fallback and step.solution is not None and step.solution.accepted
        last = step.solution.rescued_from
        if last:
            rescued += 1
            assert plain.fallback and plain.reason == last
    assert rescued > 0
    # counted per drive: reset forgets the earlier steps' rescues
    assert policy.describe()["rescues"] == ({last: 1} if last else {})


def test_the_seed_takes_the_cheapest_candidate(vehicle, steps):
    """Cold start: each driving stage's guess is the grid's cheapest split from the SOC the
    previous stages' seeds lead to."""
    policy = NmpcPolicy(vehicle, horizon=HORIZON)
    solver = policy.solver
    k = steps.driving()[5]
    stage = StageData.from_preview(Preview(steps.windows, k), HORIZON, 1e-6)
    w = solver.initial_guess(0.6, stage)
    grid = np.linspace(0.0, 1.0, policy.settings.seed_split_points)
    lam = policy.problem.equivalence_factor
    for j in range(HORIZON):
        soc = float(w[2 * j])
        solver._seed_stage(w, j, stage)
        if not stage.driving[j]:
            assert w[2 * j + 1] == 0.0
            continue
        u = stage.u_lower[j] + (stage.u_upper[j] - stage.u_lower[j]) * grid
        costs = []
        for uu in u:
            nxt, fuel, power = (float(x) for x in solver.stage(soc, uu, stage.parameters[:, j]))
            costs.append(fuel + lam(soc) * (nxt - soc) if power <= policy.problem.power_limit_w else np.inf)
        assert w[2 * j + 1] == pytest.approx(u[int(np.argmin(costs))])
        assert w[2 * j + 2] == pytest.approx(
            float(solver.stage(soc, w[2 * j + 1], stage.parameters[:, j])[0])
        )


def test_infeasible_bounds_fall_back_to_the_rule(vehicle, steps):
    # a hard SOC floor above the current SOC: no split can meet it
    impossible = with_changes(default_nmpc_settings(), soc_bounds={"mode": "hard", "lower_backoff": 0.3})
    policy = NmpcPolicy(vehicle, horizon=HORIZON, settings=impossible)
    for k in steps.driving()[:5]:
        obs = steps.obs(k, 0.6)
        step = policy.step(obs)
        assert step.fallback and step.source == "rule" and step.reason != "ok"
        assert step.solution is not None and not step.solution.accepted
        assert step.u == RulePolicy(vehicle).decide(obs).u
    assert policy.decide(steps.obs(steps.driving()[6], 0.6)).fallback


def test_nan_in_the_preview_falls_back_without_solving(vehicle, steps, policy):
    k = first_solved(policy, steps)
    windows = dict(steps.windows)
    torque = np.array(windows["demand_torque_nm"])
    torque[k + 1, 3] = np.nan  # a glitch three steps ahead in the next step's preview
    windows["demand_torque_nm"] = torque
    step = policy.step(steps.obs(k + 1, 0.6, windows))
    assert step.fallback and step.reason == "non-finite-input" and step.solution is None
    assert 0.0 <= step.u <= 1.0 and math.isfinite(step.u)
    # NaN SOC too
    step = policy.step(steps.obs(k + 2, math.nan))
    assert step.fallback and step.reason == "non-finite-input" and 0.0 <= step.u <= 1.0
    # and the policy recovers
    assert not policy.step(steps.obs(k + 3, 0.6)).fallback


def test_wall_time_cap(vehicle, steps):
    capped = with_changes(default_nmpc_settings(), top={"max_solve_time_s": 1e-9})
    for solver in ("ipopt", "sqp"):
        policy = NmpcPolicy(vehicle, horizon=HORIZON, settings=capped, solver=solver)
        step = policy.step(steps.obs(steps.driving()[5], 0.6))
        assert step.fallback and step.reason in {"time-cap", "Maximum_WallTime_Exceeded"}


def test_a_solution_outside_its_bounds_or_not_finite_is_refused(steps, policy):
    """The acceptance check on its own: a 'successful' answer beyond a bound or with a NaN."""
    stage = StageData.from_preview(Preview(steps.windows, steps.driving()[5]), HORIZON, 1e-6)
    good = policy.solver.solve(0.6, stage)
    assert good.accepted
    s = policy.solver
    lbx, ubx = s._lbx.copy(), s._ubx.copy()
    lbx[0] = ubx[0] = 0.6
    lbx[1::2], ubx[1::2] = stage.u_lower, stage.u_upper
    g = np.zeros(2 * HORIZON)
    assert s._check(good.primal, lbx, ubx, g, 0.0) == "ok"
    beyond = good.primal.copy()
    beyond[1] = stage.u_upper[0] + 0.1
    assert s._check(beyond, lbx, ubx, g, 0.0) == "out-of-bounds"
    assert s._check(good.primal, lbx, ubx, g + 2.0, 0.0) == "out-of-bounds"
    beyond[1] = np.nan
    assert s._check(beyond, lbx, ubx, g, 0.0) == "non-finite"
    assert s._check(good.primal, lbx, ubx, g, 1e3) == "time-cap"


def test_every_decision_in_the_unit_interval(vehicle, steps, policy):
    hard = NmpcPolicy(
        vehicle, horizon=HORIZON, settings=with_changes(default_nmpc_settings(), soc_bounds={"mode": "hard"})
    )
    for p in (policy, hard):
        p.reset()
        for k in range(0, 290, 3):
            for soc in (0.4, 0.401, 0.6, 0.8):
                u = p.decide(steps.obs(k, soc)).u
                assert 0.0 <= u <= 1.0 and math.isfinite(u)


def test_shipped_lambda_was_made_for_the_default_vehicle(vehicle):
    """The packaged lambda names the default vehicle's content hash (a new vehicle parameter
    changes the hash: rerun tools/make_default_lambda.py)."""
    lam, origin = load_equivalence_factor(vehicle)
    assert origin == "default_lambda.json"
    assert lam.source["vehicle_sha256"] == vehicle.content_hash


def test_lambda_for_another_vehicle_is_refused_and_a_changed_vehicle_gets_its_own(
    vehicle, tmp_path, monkeypatch
):
    from tests.conftest import urban_cycle

    from hevmpc.cycles.route import builtin
    from hevmpc.dp.study import vehicle_lambda

    bigger = vehicle.with_params({"battery.capacity_as": 2 * vehicle.params.battery.capacity_as})
    path = tmp_path / "lambda.json"
    lam, _ = load_equivalence_factor(vehicle)
    lam.to_json(path)
    with pytest.raises(InputError, match="another vehicle"):
        NmpcPolicy(bigger, horizon=2, lambda_file=path)
    with pytest.raises(InputError, match="another vehicle"):  # the packaged default is the default vehicle's
        NmpcPolicy(bigger, horizon=2)
    assert (
        NmpcPolicy(bigger, horizon=2, lambda_file=path, allow_other_vehicle=True).lambda_origin
        == f"file:{path}"
    )
    # the changed vehicle's own lambda: derived (on stand-in drives here) and cached
    monkeypatch.setenv("HEVMPC_CACHE_DIR", str(tmp_path / "cache"))
    drives = [urban_cycle(225, 14.0, "a"), urban_cycle(150, 18.0, "b")]
    monkeypatch.setattr(builtin, "builtin_trained_drives", lambda: drives)
    derived = vehicle_lambda(bigger)
    assert derived.lambda0 < 0 and derived.lambda0 != lam.lambda0
    assert derived.source["vehicle_sha256"] == bigger.content_hash
    assert len(list((tmp_path / "cache" / "lambda").glob("*.json"))) == 1
    monkeypatch.setattr(builtin, "builtin_trained_drives", lambda: pytest.fail("the cache was not used"))
    assert vehicle_lambda(bigger) == derived
    assert (
        NmpcPolicy(bigger, horizon=2, equivalence_factor=derived).problem.describe()["lambda"]["lambda0"]
        == derived.lambda0
    )
