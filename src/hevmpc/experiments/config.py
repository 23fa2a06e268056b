"""Typed study configuration: every setting of `hevmpc run`.

The values live in ``default_study.toml`` only; here is their shape, checked on load."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from hevmpc.settings_io import read_settings_text, validate_toml


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DrivesConfig(_Section):
    """``[drives]``: the route drives the study generates."""

    route: str
    """Built-in route name or route file."""
    n_drives: int = Field(ge=2)
    """Number of drives, trained and untrained together."""
    untrained_fraction: float = Field(gt=0, lt=1)
    """Share of drives drawn from the shifted (untrained) conditions."""
    seed: int


class DpConfig(_Section):
    """``[dp]``: the DP grid and where the NMPC's lambda comes from."""

    soc_points: int = Field(ge=11)
    split_points: int = Field(ge=3)
    lambda_form: Literal["quadratic", "quadratic_linear"]
    """Form of the averaged-profile fit on the averaged drive (the paper's recipe)."""
    lambda_method: Literal["costate", "average_drive"]
    """The NMPC's lambda: ``costate`` (median co-state over the trained drives' DP optima, plus the
    restoring slope of ``default_dp.toml``) or ``average_drive`` (the fit above)."""


class NmpcConfig(_Section):
    """``[nmpc]``: the prediction horizon in steps (also the preview every strategy is given)."""

    horizon: int = Field(ge=1, le=60)


class CollectConfig(_Section):
    """``[collect]``: the NMPC-labelled dataset collected on the trained drives."""

    soc0: list[float]
    """Initial SOCs of the closed-loop NMPC runs over the trained drives."""
    soc_range: tuple[float, float]
    """[low, high] of the drawn SOCs (extra episodes and resets): the window the network covers."""
    soc_reset_steps: int | None = Field(default=None, ge=1)
    """Restart each run every this many steps at a SOC drawn from ``soc_range`` (absent: never)."""
    speed_scales: list[float]
    """Each trained drive is also collected at speed x f, time x sqrt(f), for every f here (the
    standard cycles' speeds; ``hevmpc.data.collect.scaled_drive``)."""
    min_samples: int = Field(ge=1)
    workers: int = Field(ge=1)
    seed: int


class TrainConfig(_Section):
    """``[train]``: the network's inputs, training budget and seed."""

    features: Literal["paper", "all"]
    """The network's inputs: the paper's (SOC, previewed accelerations) or all the dataset has."""
    quick: bool
    """Small structure search and few epochs."""
    ood: Literal["box", "mahalanobis"]
    """The policy's out-of-distribution detector (``default_train.toml`` ``[policy] ood``)."""
    seed: int
    dagger_rounds: int | None = Field(default=None, ge=0)
    """DAgger rounds after the first training, on the trained drives (``hevmpc.learn.dagger``);
    None: ``default_train.toml``'s ``[dagger] rounds`` (1). The quick budget keeps its own."""
    dagger_keep: Literal["last", "best"] | None = None
    """The DAgger round kept as the policy (``[dagger] keep``); None: ``default_train.toml``'s."""
    mode_loss: Literal["squared", "logistic"] | None = None
    """Full operation: the mode network's loss (``[training] mode_loss``); None: ``default_train.toml``'s."""
    mode_soc_gain: float | None = Field(default=None, ge=0.0)
    """Full operation: the SOC gain on the mode network's input (``[training] mode_soc_gain``);
    None: ``default_train.toml``'s (0, none)."""
    choose_seed: bool = False
    """The study's policy is the best of ``seed``'s and ``[ablation] dnn_seeds``' networks by their
    DAgger rollouts on the trained drives (``hevmpc.learn.dagger.best_policy``: the most
    charge-sustaining, then the least fuel), the others the seeds' spread; False: ``seed``'s."""

    @model_validator(mode="after")
    def _check_choice(self) -> TrainConfig:
        if self.choose_seed and self.dagger_rounds == 0:
            raise ValueError(
                "choose_seed compares the seeds by their DAgger rollouts: dagger_rounds = 0 has none"
            )
        return self


class EvaluateConfig(_Section):
    """``[evaluate]``: the strategies compared, the standard cycles beside the drives, the initial SOC."""

    strategies: list[Literal["rule", "ecms", "aecms", "nmpc", "dnn", "dp"]]
    standard_cycles: list[str]
    soc0: float
    dp_reference: bool
    """Give every run its DP held to the run's own final SOC (``dp_eq_fuel_kg``, ``vs_dp_eq_pct``),
    on the ``[dp]`` grid; the report ranks by it."""


class AblationConfig(_Section):
    """Variants of the NMPC and the DNN run on every drive beside the study's own, so the value
    of preview, of the prediction model, of the lambda and the training seed's spread are
    measured (the report's ablation table)."""

    nmpc_horizons: list[int]
    """Horizons N besides ``[nmpc] horizon``."""
    nmpc_models: list[Literal["polynomial", "smooth"]]
    """Prediction models besides the NMPC settings' default."""
    nmpc_paper_lambda: bool
    """Also the NMPC with the paper's Eq. 7 fit on the averaged drive (``lambda_quadratic.json``)."""
    dnn_seeds: list[int]
    """Training seeds besides ``[train] seed``, each on the structure the main training chose."""


PreviewKind = Literal["constant", "decay", "markov", "nn"]
"""A causal forecaster of the preview (``hevmpc.preview``; docs/preview.md): ``perfect``, the
study's own evaluation, is the reference every row of the preview table is set against."""


class PreviewConfig(_Section):
    """``[preview]``: the study's NMPC and DNN (those of ``[evaluate] strategies``) again on the
    route drives with a forecast instead of the true future (the report's preview table, beside
    the perfect preview and the A-ECMS, which reads no preview)."""

    forecasters: list[PreviewKind]
    """Forecast kinds run (empty: no preview stage). ``decay``, ``markov`` and ``nn`` are fitted
    on the study's trained drives (``hevmpc predict fit``); ``constant`` needs nothing."""
    drive_sets: list[Literal["trained", "untrained"]] = Field(min_length=1)
    """The route drives run on each forecast (all drives of each set listed)."""
    nn_iterations: int = Field(ge=1)
    """Full-batch Adam iterations of the ``nn`` fit (the shipped network's: 3,000)."""
    dnn_trained_on: list[PreviewKind] = Field(default_factory=list)
    """Forecasts (of ``forecasters``) the DNN is also trained on: the study's collection and
    training again, the NMPC previewing that forecast, and the network run with it (the preview
    table's "DNN trained on it" rows); [] trains none, as the quick budget does, and so does an
    empty ``forecasters`` (no preview stage); a kind not among non-empty ``forecasters`` is refused."""

    @model_validator(mode="after")
    def _check_unique(self) -> PreviewConfig:
        lists: tuple[tuple[str, list[str]], ...] = (
            ("forecasters", list(self.forecasters)),
            ("drive_sets", list(self.drive_sets)),
            ("dnn_trained_on", list(self.dnn_trained_on)),
        )
        for key, values in lists:
            doubled = sorted({k for k in values if values.count(k) > 1})
            if doubled:
                raise ValueError(f"{key}: {', '.join(doubled)} listed twice")
        missing = [k for k in self.dnn_trained_on if k not in self.forecasters]
        if missing and self.forecasters:  # none: no preview stage, nothing to train for it
            raise ValueError(f"dnn_trained_on: {', '.join(missing)} not among the forecasters")
        return self


class PilConfig(_Section):
    """``[pil]``: the processor-in-the-loop stage."""

    enabled: bool
    """Run the processor-in-the-loop stage (needs arm-linux-gnueabihf-gcc and qemu-arm)."""
    target: Literal["host", "cortex-a9"]
    cycle: str
    steps: int = Field(ge=1)
    """The first steps of the cycle."""
    count_steps: int = Field(ge=0)
    """Steps whose executed instructions are counted."""


class QuickConfig(_Section):
    """``[quick]``: the values that replace the full budget's in ``StudyConfig.quick_version``."""

    ablations: bool
    """Keep the ablation variants (false: none, to stay within the quick budget)."""
    n_drives: int
    dp_soc_points: int
    dp_split_points: int
    collect_soc0: list[float]
    collect_min_samples: int
    collect_speed_scales: list[float]
    train_quick: bool
    standard_cycles: list[str]
    pil_steps: int
    preview_forecasters: list[PreviewKind]
    """``[preview] forecasters`` on the quick budget."""
    preview_drive_sets: list[Literal["trained", "untrained"]] = Field(min_length=1)
    """``[preview] drive_sets`` on the quick budget."""
    preview_nn_iterations: int = Field(ge=1)
    """``[preview] nn_iterations`` on the quick budget."""


class StudyConfig(_Section):
    """A whole study (``hevmpc run``): the vehicle and one section a stage."""

    vehicle: str = "paper"
    """Built-in vehicle name (``hevmpc vehicle list``) or vehicle file: every stage's vehicle."""
    drives: DrivesConfig
    dp: DpConfig
    nmpc: NmpcConfig
    collect: CollectConfig
    train: TrainConfig
    evaluate: EvaluateConfig
    ablation: AblationConfig
    preview: PreviewConfig
    pil: PilConfig
    quick: QuickConfig
    budget: Literal["full", "quick"] = "full"
    """``quick`` after ``quick_version`` (the report says so)."""

    @model_validator(mode="after")
    def _check_operation(self) -> StudyConfig:
        # the averaged-drive lambda fit is the paper operation's DP; full operation has the co-state
        if self.dp.lambda_method != "costate":
            from hevmpc.errors import InputError
            from hevmpc.vehicle.registry import resolve_vehicle

            try:
                mode = resolve_vehicle(self.vehicle).params.operation.mode
            except InputError:
                return self  # the vehicle's own error comes from the stage that builds it
            if mode == "full":
                raise ValueError(
                    f'dp.lambda_method = "{self.dp.lambda_method}" is the paper operation\'s; '
                    f'vehicle {self.vehicle!r} runs in full operation: use "costate"'
                )
        return self

    def quick_version(self) -> StudyConfig:
        """The same study on the ``[quick]`` budget."""
        q = self.quick
        return self.model_copy(
            update={
                "budget": "quick",
                "drives": self.drives.model_copy(update={"n_drives": q.n_drives}),
                "dp": self.dp.model_copy(
                    update={"soc_points": q.dp_soc_points, "split_points": q.dp_split_points}
                ),
                "collect": self.collect.model_copy(
                    update={
                        "soc0": q.collect_soc0,
                        "min_samples": q.collect_min_samples,
                        "speed_scales": q.collect_speed_scales,
                    }
                ),
                "train": self.train.model_copy(update={"quick": q.train_quick, "dagger_rounds": None}),
                "evaluate": self.evaluate.model_copy(update={"standard_cycles": q.standard_cycles}),
                "pil": self.pil.model_copy(update={"steps": q.pil_steps}),
                "preview": PreviewConfig(
                    forecasters=q.preview_forecasters,
                    drive_sets=q.preview_drive_sets,
                    nn_iterations=q.preview_nn_iterations,
                ),
                "ablation": self.ablation
                if q.ablations
                else AblationConfig(nmpc_horizons=[], nmpc_models=[], nmpc_paper_lambda=False, dnn_seeds=[]),
            }
        )


SHIPPED_STUDIES = {"default": "default_study.toml", "full_hybrid": "full_hybrid.toml"}
"""Studies that ship with the package, by the name ``--config`` takes for them."""


def load_study(path: str | Path | None = None) -> StudyConfig:
    """The study of a TOML file, of a shipped study by name (``SHIPPED_STUDIES``: ``full_hybrid``),
    or of the shipped ``default_study.toml`` when no path is given."""
    name = "default" if path is None else str(path)
    if name in SHIPPED_STUDIES and (path is None or not Path(name).exists()):
        file = SHIPPED_STUDIES[name]
        text = resources.files("hevmpc.experiments").joinpath(file).read_text()
        return validate_toml(StudyConfig, text, file)
    assert path is not None
    return validate_toml(StudyConfig, read_settings_text(path, "study file"), str(path))
