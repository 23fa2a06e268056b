"""Typed, validated NMPC settings read from ``default_nmpc.toml``.

Every number the NMPC uses that is not the vehicle's or the equivalence factor's lives in that
file: the default horizon and solver, the SOC-bound penalty, the wall-time cap, and each
solver's tolerances and iteration limits. A wrong or unknown key is an error naming it.
"""

from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from hevmpc.settings_io import read_settings_text, validate_toml

SolverName = Literal["ipopt", "fatrop", "sqp", "sqp-c"]
SOLVER_NAMES: tuple[str, ...] = ("ipopt", "fatrop", "sqp", "sqp-c")
ModelName = Literal["polynomial", "smooth"]
MODEL_NAMES: tuple[str, ...] = ("polynomial", "smooth")


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SocBoundSettings(_Frozen):
    """How the predicted SOC is kept above the lower bound."""

    mode: Literal["soft", "hard"]
    """How the predicted SOC is kept above soc_lower + ``lower_backoff``: ``soft``, by a
    quadratic penalty below it (and a hard floor ``max_violation`` further down); ``hard``, as a
    bound on every predicted SOC (infeasible when no split can keep it, and the step falls back)."""
    penalty_g: float = Field(gt=0)
    """Soft mode: grams of fuel per unit SOC squared below the floor. With |lambda| ~ 300 g, a
    weight of 1e7 lets the plan dip 1.5e-5 below the floor at most when it can avoid it."""
    max_violation: float = Field(ge=0)
    """Soft mode: how far below the floor the plan may go at all; both modes: margin of the
    states' upper box above soc_upper (the model caps SOC there, the margin keeps a capped state
    off its bound)."""
    lower_backoff: float = Field(ge=0)
    """The NMPC keeps its predicted SOC this far above soc_lower: the polynomial model's
    battery power differs from the plant's maps, and the plant's bound must not be met."""


class SmoothModelSettings(_Frozen):
    """Settings of the ``smooth`` prediction model."""

    smoothing: float = Field(gt=0, lt=0.5)
    """Fraction of each map cell over which the B-spline rounds the plant's bilinear kinks
    (CasADi's ``smooth_linear_frac``): more is smoother for the solver, further from the plant."""
    battery: Literal["polynomial", "spline"]
    """Vc(SOC), R(SOC): the control model's polynomials or splines of the plant's tables."""


class IpoptSettings(_Frozen):
    """IPOPT's options."""

    tolerance: float = Field(gt=0)
    """IPOPT ``tol``: convergence tolerance on the scaled NLP error."""
    max_iterations: int = Field(ge=1)
    mu_init: float = Field(gt=0)
    """Initial barrier parameter: small, since the warm start is already close."""
    warm_start_multipliers: bool
    """Warm-start the bound and constraint multipliers too (``warm_start_init_point``)."""
    linear_solver: str
    """IPOPT's sparse linear solver (``mumps`` ships with CasADi)."""


class FatropSettings(_Frozen):
    """fatrop's options."""

    tolerance: float = Field(gt=0)
    """fatrop ``tolerance``: convergence tolerance on the scaled NLP error."""
    max_iterations: int = Field(ge=1)
    mu_init: float = Field(gt=0)
    """Initial barrier parameter."""
    bound_push: float = Field(gt=0)
    """How far the initial point is pushed inside its bounds (IPOPT's ``bound_push``)."""


class SqpSettings(_Frozen):
    """``sqp`` and ``sqp-c``: CasADi's sqpmethod, run by CasADi or as compiled C."""

    qpsol: Literal["qrqp", "hpipm"]
    """QP solver of each SQP iteration: ``qrqp`` (CasADi's sparse active set) or ``hpipm``
    (interior point on the stage structure). qpOASES is left out: it prints a banner that no
    option silences."""
    max_iterations: int = Field(ge=1)
    qp_max_iterations: int = Field(ge=1)
    """Iteration limit of each qrqp QP (active-set changes). On an indefinite QP qrqp can cycle
    to its limit; a low one makes such a step fail fast (and go to the rescue solver)."""
    tol_pr: float = Field(gt=0)
    """Primal infeasibility tolerance."""
    tol_du: float = Field(gt=0)
    """Dual infeasibility tolerance."""
    warm_start_multipliers: bool
    """Start from the shifted previous multipliers too (the QP's active set)."""
    rescue: Literal["none", "ipopt", "fatrop"]
    """Solver that re-solves a step from the same initial guess when the SQP's answer is not
    accepted (the smooth model is nonconvex: qrqp can cycle on an indefinite QP). The total time
    of both still counts against ``max_solve_time_s``."""


class FullOperationSettings(_Frozen):
    """``[full]``: the engine-state schedules of full-hybrid operation (``hevmpc.policies.nmpc_full``)."""

    solver: SolverName
    """The solver in full operation (several NLPs a step: the compiled SQP by default)."""
    search: Literal["screened", "bonmin", "relaxed"]
    """How the engine-state schedule is found: ``screened`` (the schedules with at most
    ``switches`` switches, screened on the maps, the NLP on the ``candidates`` cheapest:
    ``nmpc_full.ScheduleSearch``), ``bonmin`` (one mixed-integer NLP over the horizon, any
    number of switches: ``nmpc_minlp.MinlpScheduleSearch``) or ``relaxed`` (the same NLP with
    the engine state relaxed to [0, 1] by IPOPT, then sum-up rounding with the dwell rules).
    The last two are Python only: the C port screens."""
    bonmin_resolves: int = Field(ge=0)
    """``search = "bonmin"``: random restarts of each branch-and-bound node's NLP (bonmin's
    num_resolve_at_root and _at_node). Its relaxation is nonconvex: without restarts a node's local
    optimum prunes branches that hold the optimum."""
    candidates: int = Field(ge=0)
    """NLPs solved per step: the cheapest schedules by the screening (0: every schedule, the
    exact enumeration)."""
    engine_torque_points: int = Field(ge=2)
    """Engine torques per step on which the screening prices the engine on."""
    switches: int = Field(ge=1, le=2)
    """Engine-state switches a schedule may make over the horizon (1: one start or one stop;
    2: also a run of the other state in between)."""
    lambda_integral_gain: float = Field(ge=0)
    """g per unit SOC, per unit SOC x s: the integral SOC feedback on lambda. Each drive the
    NMPC adds ``lambda_integral_gain`` x the integral of SOC - SOC_ref over the drive so far to
    lambda(SOC), in its screening and its NLP (0: none). A drive whose power demand differs from
    the route lambda was fitted on drifts with lambda(SOC)'s restoring slope alone; the integral
    moves lambda onto the drive's own, as the A-ECMS's PI law does with its factor."""
    lambda_offset_limit_g: float = Field(ge=0)
    """The integral term's bound, g per unit SOC (either sign); the integral holds while the
    term sits at it and the SOC error would push it further (anti-windup)."""


class NmpcSettings(_Frozen):
    """The NMPC's settings (``default_nmpc.toml``)."""

    horizon: int = Field(ge=1)
    """Default prediction horizon N (steps); the preview must be as long."""
    model: ModelName
    """Prediction model: ``polynomial`` (the paper's Eq. 2 fit, ``vehicle.control_model``) or
    ``smooth`` (cubic B-splines of the plant's maps, ``hevmpc.vehicle.smooth_model``)."""
    solver: SolverName
    """Default solver: ``ipopt`` (the reference), ``fatrop``, ``sqp`` or ``sqp-c`` (the same SQP as
    C compiled on the host, ``hevmpc.policies.nmpc_compiled``; ``sqp`` where no compiler is)."""
    max_solve_time_s: float = Field(gt=0)
    """Wall-time cap per solve. IPOPT stops itself there; a solve of any solver that takes
    longer counts as failed (its answer would come too late) and the step falls back."""
    acceptance_tolerance: float = Field(ge=0)
    """Slack on u and SOC bounds when checking a solver's answer (the solvers' own tolerance)."""
    idle_split_weight_g: float = Field(gt=0)
    """g per unit u^2 on the steps where u has no effect (braking, standstill): pins u to 0 there
    without equal bounds, which would change fatrop's problem structure from step to step."""
    min_split_interval: float = Field(gt=0)
    """Narrowest interval of u (where the demand exceeds engine plus motor, the limits meet)."""
    jit: bool
    """Compile the NLP's functions to C at build time (needs a C compiler; slower build)."""
    seed_split_points: int = Field(ge=0)
    """Candidate splits on which the stage entering the horizon (every stage on a cold start)
    is evaluated by the model before the solve; the best is its initial guess (0: no seed, the
    shifted plan repeats its last split). A nonconvex model needs it to start in the right basin."""
    soc_bounds: SocBoundSettings
    smooth_model: SmoothModelSettings
    ipopt: IpoptSettings
    fatrop: FatropSettings
    sqp: SqpSettings
    full: FullOperationSettings


def _load(text: str, source: str) -> NmpcSettings:
    return validate_toml(NmpcSettings, text, source)


@functools.cache
def default_nmpc_settings() -> NmpcSettings:
    """The packaged NMPC settings (``default_nmpc.toml``), read once."""
    text = resources.files("hevmpc.policies").joinpath("default_nmpc.toml").read_text()
    return _load(text, "default_nmpc.toml")


def labelling_nmpc_settings() -> NmpcSettings:
    """The packaged settings of the NMPC whose solutions label a dataset (``hevmpc collect``,
    DAgger): without the full operation's integral SOC feedback on lambda, whose state the network
    does not see (and a collection's SOC resets would wind), so that the labels are a function of
    the network's inputs."""
    settings = default_nmpc_settings()
    return settings.model_copy(
        update={"full": settings.full.model_copy(update={"lambda_integral_gain": 0.0})}
    )


def load_nmpc_settings(path: str | Path) -> NmpcSettings:
    """NMPC settings from the TOML file at ``path``."""
    return _load(read_settings_text(path, "NMPC settings"), str(path))
