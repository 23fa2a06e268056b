"""Typed, validated training settings read from ``default_train.toml`` (and a user's --config)."""

from __future__ import annotations

import functools
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hevmpc.errors import InputError


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class InputSettings(_Frozen):
    """``[inputs]``: the features the network reads."""

    features: Literal["paper", "all"] | list[str]
    """Which of the dataset's features the network reads: "paper" (SOC and the previewed
    accelerations, Eq. 9a), "all" (every feature in dataset.json) or a list of names."""


class SplitSettings(_Frozen):
    """``[split]``: the shares of the drives held out for validation and test."""

    validation_fraction: float = Field(gt=0.0, lt=1.0)
    """Share of the drives held out for early stopping and the choice of structure."""
    test_fraction: float = Field(gt=0.0, lt=1.0)
    """Share of the drives held out for the final error, never seen while training."""


class StructureSettings(_Frozen):
    """``[structure]``: the hidden layers tried, from the first structure by growth steps."""

    initial_hidden: tuple[int, ...] = Field(min_length=1)
    """Neurons of the hidden layers of the first structure (paper: {5, 5, 3})."""
    growth_step: tuple[int, ...] = Field(min_length=1)
    """Neurons added to each hidden layer per growth step."""
    max_growth: int = Field(ge=0)
    """How many times the structure grows (paper: 4, so 5 structures)."""
    trainings_per_structure: int = Field(ge=1)
    """Independent trainings (fresh initial weights) per structure; the best by validation counts."""
    stop_when_no_improvement: bool
    """Stop growing once a structure's best validation error does not beat the best so far."""
    mode_hidden: tuple[int, ...] | None = None
    """Full operation: the mode network trains exactly these hidden layers (no search); None:
    the same search as the split network (a study's extra seeds fix each network's structure)."""

    @model_validator(mode="after")
    def _same_depth(self) -> StructureSettings:
        if len(self.initial_hidden) != len(self.growth_step):
            raise ValueError("initial_hidden and growth_step need one entry per hidden layer")
        if min(self.initial_hidden) < 1 or min(self.growth_step) < 0:
            raise ValueError("initial_hidden needs >= 1 neuron and growth_step >= 0 per layer")
        return self

    def structures(self) -> list[tuple[int, ...]]:
        """The hidden-layer sizes visited: initial + j * step for j = 0 .. max_growth."""
        return [
            tuple(n + j * s for n, s in zip(self.initial_hidden, self.growth_step, strict=True))
            for j in range(self.max_growth + 1)
        ]


class LmSettings(_Frozen):
    """``[training.lm]``: Levenberg-Marquardt's damping and stopping rules."""

    mu_initial: float = Field(gt=0.0)
    """Initial damping mu of (J'J + mu I) dx = J'e."""
    mu_increase: float = Field(gt=1.0)
    """Factor on mu after a step that does not lower the training error."""
    mu_decrease: float = Field(gt=0.0, lt=1.0)
    """Factor on mu after a step that does."""
    mu_max: float = Field(gt=0.0)
    """Training stops when mu exceeds this."""
    patience: int = Field(ge=1)
    """Epochs without a new best validation error before stopping (MATLAB's max_fail)."""
    min_gradient: float = Field(ge=0.0)
    """Training stops when the gradient's norm falls below this."""
    chunk_rows: int = Field(ge=1)
    """Samples per Jacobian block; memory is chunk_rows x horizon x parameters doubles."""


class AdamSettings(_Frozen):
    """``[training.adam]``: Adam's step size, batch size and early stopping."""

    learning_rate: float = Field(gt=0.0)
    batch_size: int = Field(ge=1)
    patience: int = Field(ge=1)
    """Epochs without a new best validation error before stopping."""


class TrainingSettings(_Frozen):
    """``[training]``: the optimiser, its budget, seed and threads."""

    optimizer: Literal["lm", "adam"]
    """Levenberg-Marquardt (the paper's) or Adam."""
    max_epochs: int = Field(ge=1)
    """Upper bound on epochs per training (an LM epoch is one accepted step on all the data)."""
    seed: int = Field(ge=0)
    """Root of every random choice: the split and each training's initial weights and batches."""
    threads: int = Field(ge=1)
    """torch intra-op threads while training (restored afterwards). The matrices are small: on a
    busy 2-core machine one thread ran 20x faster than two, whose workers spin and contend."""
    first_action_weight: float = Field(default=1.0, gt=0.0)
    """Weight of u(k), the only output the closed loop applies, in the training loss (the others
    weigh 1): its normalised target is scaled by sqrt(weight), which the stored normalisation
    undoes, so the network and its format are unchanged (docs/learn.md, DAgger and accuracy)."""
    mode_loss: Literal["squared", "logistic"] = "squared"
    """Full operation's mode network: ``squared`` regresses the plan's engine state (its output a
    score), ``logistic`` classifies it (outputs logits, the binary cross-entropy of their sigmoids;
    the policy's thresholds are then probabilities; docs/learn.md, "The mode network's loss")."""
    mode_soc_gain: float = Field(default=0.0, ge=0.0)
    """Full operation: the SOC gain k on the mode network's input, written into ``policy.json``
    (``mode_soc_gain``) before DAgger's rollouts and the calibration run it: the network reads
    soc_ref + (1 + k) (SOC - soc_ref), holding the charge tighter at some fuel; 0 (the default):
    none (docs/learn.md, "Where the last J1711 miss comes from")."""
    lm: LmSettings
    adam: AdamSettings


class PolicySettings(_Frozen):
    """``[policy]``: how the trained policy guards against inputs outside its training data."""

    ood_margin: float = Field(ge=0.0)
    """Inputs outside input_ranges widened by this share of each range fall back to the rule."""
    ood: Literal["box", "mahalanobis"]
    """The detector the policy uses: ``box`` (the widened ranges alone) or ``mahalanobis`` (the
    box, and the squared Mahalanobis distance from the training inputs above its threshold)."""
    ood_false_alarm_rate: float = Field(gt=0.0, lt=1.0)
    """Share of the validation rows the distance alone flags: its threshold is their quantile."""
    ood_ridge: float = Field(gt=0.0)
    """Added to the covariance's diagonal (normalised units) before inverting it."""


class DaggerSettings(_Frozen):
    """``[dagger]``: rounds of DAgger after the first training (``hevmpc.learn.dagger``)."""

    rounds: int = Field(ge=0)
    """K: roll out the network, label the states it visits with the NMPC, aggregate, retrain;
    K times. 0: the plain training."""
    soc0: list[float] = Field(min_length=1)
    """Initial SOCs of the closed-loop rollouts (every drive from each)."""
    workers: int = Field(ge=1)
    """Worker processes of the rollouts (one drive and SOC a job)."""
    dp_reference: bool
    """Also report each round's gap against the DP held to each rollout's final SOC (the
    points of ``vs_dp_eq_pct``, the network's less the NMPC's): one DP per rollout."""
    keep: Literal["last", "best"]
    """The round whose network is the policy: the last, or the best by its closed-loop rollouts
    (most charge-sustaining, then the least fuel gap; Ross et al.'s choice of the best policy
    of the rounds)."""
    calibrate_mode: bool
    """Full operation: after the last round, choose the mode network's thresholds on the grid
    below by closed-loop rollouts on the same drives and SOCs (``hevmpc.learn.dagger``)."""
    mode_start_at: list[float] = Field(min_length=1)
    """Candidate scores at or above which a stopped engine is asked on."""
    mode_stop_below: list[float] = Field(min_length=1)
    """Candidate scores below which a running engine (past its minimum on-time) is asked off."""
    mode_braking_idle_share: list[Annotated[float, Field(ge=0.0, le=1.0)]] = Field(min_length=1)
    """Candidate shares of the break-even time a running engine idles on through braking."""


class QuickSettings(_Frozen):
    """``[quick]``: the smaller budget of ``--quick`` (``TrainConfig.quick_variant``)."""

    max_epochs: int = Field(ge=1)
    max_growth: int = Field(ge=0)
    trainings_per_structure: int = Field(ge=1)
    dagger_rounds: int = Field(ge=0)
    """DAgger rounds under --quick (at most ``[dagger] rounds``)."""
    calibrate_mode: bool
    """The full operation's mode-threshold calibration under --quick (at most ``[dagger]``'s)."""
    max_train_samples: int = Field(ge=1)
    """Training rows kept (evenly spaced) under --quick."""


class TrainConfig(_Frozen):
    """Every setting of a training (``default_train.toml``, with a user's file merged over it)."""

    inputs: InputSettings
    split: SplitSettings
    structure: StructureSettings
    training: TrainingSettings
    policy: PolicySettings
    dagger: DaggerSettings
    quick: QuickSettings
    max_train_samples: int | None = None
    """Training rows kept (evenly spaced); None keeps all. Set by --quick."""

    @model_validator(mode="after")
    def _fractions(self) -> TrainConfig:
        if self.split.validation_fraction + self.split.test_fraction >= 1.0:
            raise ValueError("split: validation_fraction + test_fraction must be below 1")
        return self

    def quick_variant(self) -> TrainConfig:
        """The same procedure on the --quick budget."""
        q = self.quick
        return self.model_copy(
            update={
                "training": self.training.model_copy(update={"max_epochs": q.max_epochs}),
                "structure": self.structure.model_copy(
                    update={
                        "max_growth": min(q.max_growth, self.structure.max_growth),
                        "trainings_per_structure": q.trainings_per_structure,
                    }
                ),
                "max_train_samples": q.max_train_samples,
                "dagger": self.dagger.model_copy(
                    update={
                        "rounds": min(q.dagger_rounds, self.dagger.rounds),
                        "dp_reference": False,
                        "calibrate_mode": q.calibrate_mode and self.dagger.calibrate_mode,
                    }
                ),
            }
        )

    def with_dagger(self, rounds: int) -> TrainConfig:
        """The same settings with ``dagger.rounds`` replaced."""
        return self.model_copy(update={"dagger": self.dagger.model_copy(update={"rounds": rounds})})

    def with_seed(self, seed: int) -> TrainConfig:
        """The same settings with ``training.seed`` replaced."""
        return self.model_copy(update={"training": self.training.model_copy(update={"seed": seed})})


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _parse(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None


def _validate(data: dict[str, Any], source: str) -> TrainConfig:
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(top level)"
        msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise InputError(f"{source}: {where}: {msg}") from None


@functools.cache
def _default_data() -> dict[str, Any]:
    text = resources.files("hevmpc.learn").joinpath("default_train.toml").read_text()
    return _parse(text, "default_train.toml")


def default_train_config() -> TrainConfig:
    """The settings of the shipped ``default_train.toml``."""
    return _validate(_default_data(), "default_train.toml")


def load_train_config(path: str | Path | None = None) -> TrainConfig:
    """The defaults, with a user's TOML file merged over them (only changed keys needed)."""
    if path is None:
        return default_train_config()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: config file does not exist")
    return _validate(_merge(_default_data(), _parse(path.read_text(), str(path))), str(path))
