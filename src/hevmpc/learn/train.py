"""The paper's training procedure (Section III-A, Table I) and the POLICY_DIR it produces.

1. Split the drives into train / validation / test (``split_by_drive``).
2. Normalise inputs and outputs onto [-1, 1] by the training rows' ranges (MATLAB mapminmax).
3. For each structure (``StructureSettings.structures``: {5,5,3} grown by {+5,+5,+3} up to four
   times), run ``trainings_per_structure`` trainings from fresh weights; keep the best by
   validation error. The structure whose best training has the lowest validation error wins.
4. Report the test error of the winner, which took no part in any choice.
5. Fit the out-of-distribution detector (``fit_distance_detector``): the training inputs' mean
   and regularised inverse covariance in the normalised space, and a threshold on the squared
   Mahalanobis distance that ``ood_false_alarm_rate`` of the validation rows exceed.

Randomness: one ``numpy.random.SeedSequence`` per purpose, keyed by position, from the one seed:
``(seed, spawn_key=(0,))`` shuffles the drives, ``(seed, spawn_key=(1, j, r))`` seeds training
``r`` of structure ``j``. The same seed gives the same policy; adding structures does not change
the trainings that were there.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.learn.config import TrainConfig, load_train_config
from hevmpc.learn.dagger import Expert, with_structure
from hevmpc.learn.dataset import Dataset, Split, split_by_drive
from hevmpc.policies.features import paper_features, parse_features
from hevmpc.policies.network import POLICY_JSON, Network, minmax_normalisation
from hevmpc.progress import progress_bar
from hevmpc.vehicle.vehicle import Vehicle

FloatArray = NDArray[np.float64]


def _seed(seed: int, *key: int) -> int:
    sequence = np.random.SeedSequence(seed, spawn_key=key)
    return int(sequence.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def subsample(rows: NDArray[np.int64], limit: int | None) -> NDArray[np.int64]:
    """At most ``limit`` rows, evenly spaced (keeps every drive represented)."""
    if limit is None or rows.size <= limit:
        return rows
    return rows[np.linspace(0, rows.size - 1, limit).round().astype(np.int64)]


@dataclass
class TrainResult:
    """A finished training: the chosen network, the split, the structure search, errors and curves."""

    network: Network
    split: Split
    structure_search: list[dict[str, Any]]
    errors: dict[str, float]
    curves: dict[str, list[float]]
    """Learning curves of the chosen training (MSE in u units per epoch)."""
    test_errors: FloatArray
    """(n_test, horizon) network output minus NMPC label on the test drives (paper Eq. 11)."""
    detector: DistanceDetector | None = None
    """The fitted Mahalanobis detector (its arrays are also the network's ``ood_*``)."""

    @property
    def best_epoch(self) -> int:
        """Epoch of the chosen training's lowest validation error (the parameters kept)."""
        return int(np.argmin(self.curves["validation"]))


@dataclass(frozen=True)
class DistanceDetector:
    """The Mahalanobis detector of a policy (``fit_distance_detector``)."""

    mean: FloatArray
    """Training inputs' mean in the normalised space."""
    precision: FloatArray
    """Inverse of their covariance + ridge * I."""
    threshold: float
    """Squared distance above which an input is out of distribution."""
    info: dict[str, Any]
    """policy.json's ``ood`` entries of the fit (ridge, rates, rows)."""


def fit_distance_detector(
    x_train_n: FloatArray, x_validation_n: FloatArray, ridge: float, false_alarm_rate: float
) -> DistanceDetector:
    """Mean and regularised precision of the normalised training inputs, and the threshold that
    ``false_alarm_rate`` of the (held-out) validation rows exceed."""
    mean = x_train_n.mean(axis=0)
    centred = x_train_n - mean
    covariance = centred.T @ centred / max(len(x_train_n) - 1, 1)
    precision = np.linalg.inv(covariance + ridge * np.eye(covariance.shape[0]))
    precision = 0.5 * (precision + precision.T)

    def distance_sq(x: FloatArray) -> FloatArray:
        z = x - mean
        return np.asarray(np.einsum("ij,jk,ik->i", z, precision, z))

    calibration = distance_sq(x_validation_n) if len(x_validation_n) else distance_sq(x_train_n)
    threshold = float(np.quantile(calibration, 1.0 - false_alarm_rate, method="higher"))
    return DistanceDetector(
        mean=mean,
        precision=precision,
        threshold=threshold,
        info={
            "threshold": threshold,
            "false_alarm_rate": false_alarm_rate,
            "ridge": ridge,
            "calibrated_on": "validation" if len(x_validation_n) else "train",
            "validation_alarm_rate": float(np.mean(calibration > threshold)),
            "train_alarm_rate": float(np.mean(distance_sq(x_train_n) > threshold)),
        },
    )


def training_budget(config: TrainConfig) -> int:
    """Upper bound on epochs over the whole search, for a progress bar."""
    s = config.structure
    return len(s.structures()) * s.trainings_per_structure * config.training.max_epochs


def select_inputs(dataset: Dataset, config: TrainConfig) -> Dataset:
    """The dataset with the features ``config.inputs`` asks for as inputs."""
    spec = config.inputs.features
    if spec == "all":
        return dataset
    names = paper_features(dataset.horizon) if spec == "paper" else list(spec)
    parse_features(names)
    return dataset.with_features(names)


def train_network(
    dataset: Dataset,
    config: TrainConfig,
    *,
    on_epoch: Callable[[int], None] | None = None,
    split_drives: dict[str, list[str]] | None = None,
    loss: str = "squared",
) -> TrainResult:
    """Select the inputs, search the structures, train, and return the chosen network.

    ``on_epoch(n)`` is called with the number of epochs just done (for a progress bar).
    ``split_drives`` (set -> drive names) fixes the split instead of the seed's (``split_like``).
    ``loss`` ``"logistic"``: 0 / 1 targets classified, the network's outputs logits
    (``hevmpc.learn.training``); its errors are then those of the sigmoids.
    """
    from hevmpc.learn.training import torch_threads

    with torch_threads(config.training.threads):
        return _train_network(select_inputs(dataset, config), config, on_epoch, split_drives, loss)


def train_policy(
    data: str | Path,
    out: str | Path,
    *,
    config: TrainConfig | str | Path | None = None,
    quick: bool = False,
    seed: int | None = None,
    features: str | list[str] | None = None,
    force: bool = False,
    progress: bool = False,
    dagger: int | None = None,
    drives: str | Path | Sequence[Cycle] | None = None,
    lambda_file: str | Path | None = None,
    vehicle: Vehicle | str | None = None,
    work_dir: str | Path | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """What `hevmpc train` does: dataset folder in, POLICY_DIR out (whole or not at all).

    ``config`` is a TrainConfig, a TOML file merged over the defaults, or None (defaults);
    ``quick`` applies its [quick] budget, ``seed`` replaces its seed, ``features`` its inputs
    (``"paper"``, ``"all"``, a list or a comma-separated string of names). Returns policy.json.

    DAgger (``hevmpc.learn.dagger``): ``dagger`` replaces ``[dagger] rounds``; with rounds > 0
    ``drives`` (cycles, or a folder: a route-drives folder's trained drives, else its CSVs) are
    rolled out (without them the settings' rounds fall back to 0; an explicit ``dagger`` > 0 is
    an error); the NMPC labelling them is ``vehicle``'s (default: the dataset's, by name) with
    ``lambda_file`` (default: the one the dataset was collected with). Rounds are kept in
    ``work_dir`` (default ``OUT.dagger`` beside the output, removed when done) for a rerun to
    resume; ``log`` gets one line a round.
    """
    from hevmpc.learn.dataset import load_dataset
    from hevmpc.outputs import atomic_output_dir, check_output_dir

    out = Path(out)
    check_output_dir(out, force=force)
    settings = config if isinstance(config, TrainConfig) else load_train_config(config)
    if quick:
        settings = settings.quick_variant()
    if seed is not None:
        if seed < 0:
            raise InputError(f"--seed {seed}: must be non-negative")
        settings = settings.with_seed(seed)
    if features is not None:
        chosen: str | list[str] = features
        if isinstance(features, str) and features not in ("paper", "all"):
            chosen = [name.strip() for name in features.split(",") if name.strip()]
        settings = settings.model_copy(
            update={"inputs": settings.inputs.model_copy(update={"features": chosen})}
        )
    if dagger is not None:
        if dagger < 0:
            raise InputError(f"--dagger {dagger}: must be a non-negative number of rounds")
        settings = settings.with_dagger(dagger)
    dataset = load_dataset(data)
    if settings.dagger.rounds > 0 and drives is None and dagger is None:
        # the settings' default K needs drives, which a dataset does not hold: the plain training
        if log is not None:
            log(f"DAgger: {settings.dagger.rounds} round(s) by default, but no --drives: plain training")
        settings = settings.with_dagger(0)
    if settings.dagger.rounds > 0:
        return _train_with_dagger(
            dataset, settings, out, force, progress, drives, lambda_file, vehicle, work_dir, log
        )
    if dataset.engine_targets is not None:  # full operation: a mode network beside the split's
        return _train_full(dataset, settings, out, force, progress)
    with progress_bar(
        training_budget(settings), label="training", unit="epochs", enabled=progress
    ) as advance:
        result = train_network(dataset, settings, on_epoch=advance)
    with atomic_output_dir(out, force=force) as tmp:
        write_policy(tmp, dataset, settings, result)
    meta: dict[str, Any] = json.loads((out / POLICY_JSON).read_text())
    return meta


@dataclass(frozen=True)
class FullNetworks:
    """Full operation's two trained networks (``full_networks``) and what they were trained on."""

    split_data: Dataset
    split: TrainResult
    mode_data: Dataset
    mode: TrainResult
    mode_config: TrainConfig
    agreement: float
    """Share of the test rows whose engine state the mode network gets right."""


def full_networks(
    dataset: Dataset,
    settings: TrainConfig,
    *,
    split_drives: dict[str, list[str]] | None = None,
    fixed: dict[str, tuple[int, ...]] | None = None,
    on_epoch: Callable[[int], None] | None = None,
) -> FullNetworks:
    """Full operation (``hevmpc.policies.neural_full``): the split network on the engine-on
    samples, the mode network on the plan's engine state of every sample, the same inputs and
    structure search (or each its ``fixed`` hidden layers, ``split`` and ``mode``)."""
    from hevmpc.policies.neural_full import ON_THRESHOLD, on_output

    assert dataset.engine_targets is not None
    on = dataset.engine_targets[:, 0] == 1.0
    if on.all() or not on.any():
        raise InputError(f"{dataset.path}: the engine is {'on' if on.all() else 'off'} in every sample")
    demand = [f"demand_torque_{i}" for i in range(dataset.horizon)]
    missing = [name for name in demand if name not in dataset.features]
    if missing:
        raise InputError(f"{dataset.path}: full operation trains the engine torque: needs input {missing[0]}")
    # the split as engine torque, Te = u Td: u = Te/Td is unbounded where Td is small and the
    # engine charges (the policy divides by the step's Td again)
    td = dataset.inputs[:, [dataset.features.index(name) for name in demand]]
    split_data = replace(dataset, targets=dataset.targets * td).rows(on)
    mode_data = replace(dataset, targets=dataset.engine_targets)
    split_config = settings if fixed is None else with_structure(settings, fixed["split"])
    mode_hidden = settings.structure.mode_hidden if fixed is None else fixed["mode"]
    mode_config = settings if mode_hidden is None else with_structure(settings, mode_hidden)
    result = train_network(split_data, split_config, on_epoch=on_epoch, split_drives=split_drives)
    loss = settings.training.mode_loss
    mode = train_network(mode_data, mode_config, on_epoch=on_epoch, split_drives=split_drives, loss=loss)
    x_test, y_test = select_inputs(mode_data, mode_config).subset(mode.split.test)
    on = mode.network.forward(x_test)[:, 0] >= on_output(ON_THRESHOLD, mode_output(loss))
    agreement = float(np.mean(on == (y_test[:, 0] == 1.0)))
    return FullNetworks(split_data, result, mode_data, mode, mode_config, agreement)


def mode_output(loss: str) -> str:
    """What a mode network trained on ``loss`` gives: a ``score`` (squared) or a ``logit``."""
    return "logit" if loss == "logistic" else "score"


def write_full_policy(folder: Path, settings: TrainConfig, networks: FullNetworks) -> None:
    """A full-operation policy folder: the split network's, with the mode network in ``mode/``."""
    from hevmpc.policies.neural_full import MODE_DIR, MODE_OUTPUT_KEY, MODE_SOC_GAIN_KEY, SPLIT_TARGET

    output = mode_output(settings.training.mode_loss)
    extra = {
        "operation": "full",
        "mode_network": MODE_DIR,
        MODE_OUTPUT_KEY: output,
        MODE_SOC_GAIN_KEY: settings.training.mode_soc_gain,
        "mode_test_agreement": networks.agreement,
        "split_target": SPLIT_TARGET,
    }
    write_policy(folder, networks.split_data, settings, networks.split, extra)
    (folder / MODE_DIR).mkdir()
    on_at = "logit 0 (probability 0.5)" if output == "logit" else "0.5"
    role = {"role": f"engine state: outputs are the plan's engine_on_i (1 on), on when output 0 >= {on_at}"}
    write_policy(folder / MODE_DIR, networks.mode_data, networks.mode_config, networks.mode, role)


def _train_full(
    dataset: Dataset, settings: TrainConfig, out: Path, force: bool, progress: bool
) -> dict[str, Any]:
    """Full operation without DAgger: ``full_networks`` into ``out``."""
    from hevmpc.outputs import atomic_output_dir

    with progress_bar(
        2 * training_budget(settings), label="training (split, mode)", unit="epochs", enabled=progress
    ) as advance:
        networks = full_networks(dataset, settings, on_epoch=advance)
    with atomic_output_dir(out, force=force) as tmp:
        write_full_policy(tmp, settings, networks)
    meta: dict[str, Any] = json.loads((out / POLICY_JSON).read_text())
    return meta


DAGGER_SUFFIX = ".dagger"


def _train_with_dagger(
    dataset: Dataset,
    settings: TrainConfig,
    out: Path,
    force: bool,
    progress: bool,
    drives: str | Path | Sequence[Cycle] | None,
    lambda_file: str | Path | None,
    vehicle: Vehicle | str | None,
    work_dir: str | Path | None,
    log: Callable[[str], None] | None,
) -> dict[str, Any]:
    import shutil

    from hevmpc.learn.dagger import run_dagger, summary
    from hevmpc.outputs import atomic_output_dir

    k = settings.dagger.rounds
    if drives is None:
        raise InputError(f"--dagger {k}: DAgger needs the drives to roll the network out on (--drives DIR)")
    expert = dagger_expert(dataset, vehicle, lambda_file)
    cycles = (
        load_drives(drives, expert.vehicle.sample_time_s) if isinstance(drives, (str, Path)) else list(drives)
    )
    if not cycles:
        raise InputError("--drives: no drives to roll out on")
    scratch = Path(work_dir) if work_dir is not None else out.with_name(out.name + DAGGER_SUFFIX)

    full = dataset.engine_targets is not None
    budget = (2 if full else 1) * training_budget(settings)

    def train(
        data: Dataset,
        config: TrainConfig,
        split: dict[str, list[str]] | None,
        label: str,
        fixed: dict[str, tuple[int, ...]] | None,
    ) -> TrainResult | FullNetworks:
        with progress_bar(budget, label=label, unit="epochs", enabled=progress) as advance:
            if full:
                return full_networks(data, config, split_drives=split, fixed=fixed, on_epoch=advance)
            structure = config if fixed is None else with_structure(config, fixed["split"])
            return train_network(data, structure, on_epoch=advance, split_drives=split)

    def write(folder: Path, data: Dataset, config: TrainConfig, result: Any) -> None:
        if full:
            write_full_policy(folder, config, result)
        else:
            write_policy(folder, data, config, result)

    outcome = run_dagger(dataset, settings, cycles, expert, scratch, train=train, write=write, log=log)
    with atomic_output_dir(out, force=force) as tmp:
        shutil.rmtree(tmp)
        shutil.copytree(outcome.policy_dir, tmp)
        meta = json.loads((tmp / POLICY_JSON).read_text())
        meta["dagger"] = summary(outcome, settings)
        if outcome.calibration is not None:
            from hevmpc.policies.neural_full import MODE_THRESHOLDS_KEY

            meta[MODE_THRESHOLDS_KEY] = outcome.calibration
        (tmp / POLICY_JSON).write_text(json.dumps(meta, indent=2) + "\n")
    shutil.rmtree(scratch, ignore_errors=True)
    result: dict[str, Any] = json.loads((out / POLICY_JSON).read_text())
    return result


def dagger_expert(dataset: Dataset, vehicle: Vehicle | str | None, lambda_file: str | Path | None) -> Expert:
    """The NMPC that labels DAgger's states: ``vehicle`` (default: the dataset's, by its name;
    refused if its content differs from the one that made the data) with ``lambda_file``
    (default: the dataset's collection's, else the vehicle's as ``hevmpc collect`` chooses it)."""
    from hevmpc.dp.study import nmpc_lambda
    from hevmpc.vehicle.registry import resolve_vehicle

    made = dict(dataset.meta.get("vehicle") or {})
    made_hash = made.get("content_sha256")
    if isinstance(vehicle, Vehicle):
        veh = vehicle
    elif vehicle is not None:
        veh = resolve_vehicle(vehicle)
    else:  # the built-in vehicle whose content made the data
        from hevmpc.vehicle.registry import vehicle_names

        known = [v for v in (resolve_vehicle(n) for n in vehicle_names()) if v.content_hash == made_hash]
        if made_hash is not None and not known:
            raise InputError(
                f"{dataset.path}: collected with vehicle {made.get('name', '?')!r}, not a built-in one: "
                "DAgger needs that vehicle (train_policy(vehicle=...))"
            )
        veh = known[0] if known else Vehicle.default()
    if made_hash is not None and made_hash != veh.content_hash:
        raise InputError(
            f"{dataset.path}: collected with vehicle {made.get('name', '?')!r} ({str(made_hash)[:12]}), not "
            f"{veh.params.name!r} ({veh.content_hash[:12]}): DAgger's NMPC must be the one that labelled it"
        )
    if lambda_file is None:
        config = dataset.meta.get("config") or {}
        recorded = (config.get("config") or {}).get("lambda_file") if isinstance(config, dict) else None
        if recorded is not None:
            if not Path(recorded).is_file():
                raise InputError(
                    f"{dataset.path}: collected with the NMPC lambda {recorded}, which is gone "
                    "(give lambda_file)"
                )
            lambda_file = recorded
    factor, _origin = nmpc_lambda(veh, lambda_file)
    # the preview the collection gave the NMPC (a forecast: the network's rollouts get it too)
    collection = (dataset.meta.get("config") or {}).get("config") or {}
    preview, predictor = collection.get("preview", "perfect"), collection.get("predictor")
    if predictor is not None and not Path(predictor).exists():
        raise InputError(f"{dataset.path}: collected with the predictor {predictor}, which is gone")
    return Expert(
        vehicle=veh, equivalence_factor=factor, horizon=dataset.horizon, preview=preview, predictor=predictor
    )


def load_drives(folder: str | Path, sample_time_s: float) -> list[Cycle]:
    """The drives of ``--drives``: a route-drives folder's trained drives, or every cycle CSV of
    a folder by file name; at the vehicle's sample time."""
    from hevmpc.cycles.route.drives import DRIVES_FILE, DriveSet

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder (--drives takes a folder of cycle CSVs or of route drives)")
    if (folder / DRIVES_FILE).exists():
        cycles = DriveSet.from_dir(folder).trained
        if not cycles:
            raise InputError(f"{folder}: none of its route drives is in the trained set")
    else:
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".csv")
        if not files:
            raise InputError(f"{folder}: no cycle files (*.csv) and no {DRIVES_FILE}")
        cycles = [Cycle.from_csv(p, sample_time_s=sample_time_s) for p in files]
    for c in cycles:
        if abs(c.sample_time_s - sample_time_s) > 1e-12:
            raise InputError(
                f"{folder}: drive {c.name!r} has sample time {c.sample_time_s:g} s, "
                f"the vehicle {sample_time_s:g} s"
            )
    return cycles


def split_of(dataset: Dataset, config: TrainConfig) -> Split:
    """The seeded train / validation / test split of ``dataset``'s drives (``split_by_drive``)."""
    return split_by_drive(
        dataset,
        config.split.validation_fraction,
        config.split.test_fraction,
        np.random.default_rng(np.random.SeedSequence(config.training.seed, spawn_key=(0,))),
    )


def split_like(dataset: Dataset, drives: dict[str, list[str]]) -> Split:
    """``dataset``'s rows dealt out as ``drives`` (set -> drive names) says; a drive it does not
    name goes to training (DAgger's samples follow the drive they were visited on)."""
    held = {d for key in ("validation", "test") for d in drives[key]}
    rows = {
        key: np.flatnonzero(np.isin(dataset.drive_id, np.asarray(drives[key], dtype=object))).astype(np.int64)
        for key in ("validation", "test")
    }
    held_ids = np.asarray(sorted(held), dtype=object)
    train = np.flatnonzero(~np.isin(dataset.drive_id, held_ids)).astype(np.int64)
    extra = sorted(set(dataset.drives) - held - set(drives["train"]))
    return Split(
        train=train,
        validation=rows["validation"],
        test=rows["test"],
        drives={**{k: sorted(v) for k, v in drives.items()}, "train": sorted([*drives["train"], *extra])},
    )


def _train_network(
    dataset: Dataset,
    config: TrainConfig,
    on_epoch: Callable[[int], None] | None,
    split_drives: dict[str, list[str]] | None = None,
    loss: str = "squared",
) -> TrainResult:
    from hevmpc.learn.training import Problem, train_one

    seed = config.training.seed
    split = split_of(dataset, config) if split_drives is None else split_like(dataset, split_drives)
    train_rows = subsample(split.train, config.max_train_samples)
    x_train, y_train = dataset.subset(train_rows)
    x_center, x_gain = minmax_normalisation(x_train)
    logistic = loss == "logistic"
    output_weight = None
    if logistic:  # 0 / 1 targets as they are, the outputs logits; output 0's loss weighted
        if not np.isin(y_train, (0.0, 1.0)).all():
            raise InputError(f"{dataset.path}: a logistic loss needs 0 / 1 targets")
        y_center, y_gain = np.zeros(y_train.shape[1]), np.ones(y_train.shape[1])
        output_weight = np.ones(y_train.shape[1])
        output_weight[0] = config.training.first_action_weight
    else:
        y_center, y_gain = minmax_normalisation(y_train)
        if config.training.first_action_weight != 1.0:  # u(k)'s error weighs this much more in the MSE
            y_gain = y_gain.copy()
            y_gain[0] *= np.sqrt(config.training.first_action_weight)

    def normalise(rows: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
        x, y = dataset.subset(rows)
        return (x - x_center) * x_gain, (y - y_center) * y_gain

    problem = Problem.from_numpy(
        normalise(train_rows),
        normalise(split.validation),
        1.0 / y_gain,
        normalise(split.test),
        loss=loss,
        output_weight=output_weight,
    )
    t = config.training
    structure_search: list[dict[str, Any]] = []
    best_run = None
    for j, hidden in enumerate(config.structure.structures()):
        runs = []
        for r in range(config.structure.trainings_per_structure):
            done = 0

            def tick() -> None:
                nonlocal done
                done += 1
                if on_epoch:
                    on_epoch(1)

            run = train_one(
                t.optimizer,
                [dataset.inputs.shape[1], *hidden, dataset.horizon],
                problem,
                t.lm,
                t.adam,
                t.max_epochs,
                _seed(seed, 1, j, r),
                tick,
            )
            if on_epoch and t.max_epochs > done:
                on_epoch(t.max_epochs - done)  # early stop: the bar skips the unused epochs
            runs.append(run)
        chosen_index = min(range(len(runs)), key=lambda i: runs[i].validation_mse)
        chosen = runs[chosen_index]
        structure_search.append(
            {
                "hidden_layers": list(hidden),
                "parameters": chosen.layout.n_params,
                "best_validation_mse": chosen.validation_mse,
                "best_training": chosen_index,
                "trainings": [
                    {
                        "seed_key": [1, j, r],
                        "epochs": run.epochs,
                        "best_epoch": run.best_epoch,
                        "stop_reason": run.stop_reason,
                        "train_mse": run.train_mse,
                        "validation_mse": run.validation_mse,
                        "seconds": round(run.seconds, 3),
                    }
                    for r, run in enumerate(runs)
                ],
            }
        )
        improved = best_run is None or chosen.validation_mse < best_run.validation_mse
        if improved:
            best_run = chosen
        elif config.structure.stop_when_no_improvement:
            break
    assert best_run is not None
    weights, biases = best_run.layout.to_numpy(best_run.theta)
    x_all = dataset.inputs
    network = Network(
        features=dataset.features,
        horizon=dataset.horizon,
        weights=tuple(weights),
        biases=tuple(biases),
        x_center=x_center,
        x_gain=x_gain,
        y_center=y_center,
        y_gain=y_gain,
        input_ranges=np.stack([x_all[train_rows].min(axis=0), x_all[train_rows].max(axis=0)], axis=1),
    )

    def predict(x: FloatArray) -> FloatArray:  # a logistic network's errors are its sigmoids'
        out = network.forward(x)
        return 1.0 / (1.0 + np.exp(-out)) if logistic else out

    errors: dict[str, float] = {}
    for name, rows in (("train", train_rows), ("validation", split.validation), ("test", split.test)):
        x, y = dataset.subset(rows)
        e = predict(x) - y
        errors[f"{name}_mse"] = float(np.mean(e * e))
        errors[f"{name}_rmse"] = float(np.sqrt(np.mean(e * e)))
        errors[f"{name}_mae"] = float(np.mean(np.abs(e)))
        errors[f"{name}_u0_mae"] = float(np.mean(np.abs(e[:, 0])))
    mean_prediction = y_train.mean(axis=0)
    for name, rows in (("validation", split.validation), ("test", split.test)):
        _, y = dataset.subset(rows)
        errors[f"{name}_mse_mean_predictor"] = float(np.mean((y - mean_prediction) ** 2))
    p = config.policy
    detector = fit_distance_detector(
        normalise(train_rows)[0], normalise(split.validation)[0], p.ood_ridge, p.ood_false_alarm_rate
    )
    network = replace(network, ood_mean=detector.mean, ood_precision=detector.precision)
    x_test, y_test = dataset.subset(split.test)
    return TrainResult(
        network=network,
        detector=detector,
        split=split,
        structure_search=structure_search,
        errors=errors,
        curves=best_run.curves,
        test_errors=predict(x_test) - y_test,
    )


def policy_info(dataset: Dataset, config: TrainConfig, result: TrainResult) -> dict[str, Any]:
    """Everything policy.json says beyond the network itself."""
    from hevmpc import __version__

    split = result.split
    return {
        "ood_margin": config.policy.ood_margin,
        "ood": {
            "method": config.policy.ood,
            "box": "input_ranges widened by ood_margin x width",
            "distance": "(x_n - ood_mean)' ood_precision (x_n - ood_mean) > threshold (weights.npz)",
            **(result.detector.info if result.detector else {}),
        },
        # the vehicle whose NMPC labelled the data: the policy is refused for another one
        "vehicle": dict(dataset.meta.get("vehicle") or {}),
        "training_data": {
            "path": str(dataset.path),
            "hash": dataset.hash,
            "content_sha256": dataset.content_hash,
            "samples": dataset.n_samples,
            "rows_total": dataset.rows_total,
            "drives": split.drives,
            "rows": {
                "train": int(subsample(split.train, config.max_train_samples).size),
                "validation": int(split.validation.size),
                "test": int(split.test.size),
            },
            "code_version": dataset.meta.get("code_version"),
        },
        "validation_error": result.errors["validation_mse"],
        "test_error": result.errors["test_mse"],
        "hyperparameters": table_one(dataset, config, result),
        "training_config": config.model_dump(mode="json"),
        "errors": result.errors,
        "structure_search": result.structure_search,
        "code_version": __version__,
    }


def table_one(dataset: Dataset, config: TrainConfig, result: TrainResult) -> dict[str, Any]:
    """The paper's Table I for this training, plus what it leaves implicit."""
    s, t = config.structure, config.training
    return {
        "training_times_for_one_nn": s.trainings_per_structure,
        "maximum_structure_change": s.max_growth,
        "number_of_data_set": dataset.n_samples,
        "number_of_layers": len(s.initial_hidden),
        "epochs": t.max_epochs,
        "initial_neurons": list(s.initial_hidden),
        "growth_step": list(s.growth_step),
        "chosen_neurons": result.network.hidden_layers,
        "optimizer": t.optimizer,
        "seed": t.seed,
        "inputs": list(result.network.features),
    }


def write_policy(
    directory: Path,
    dataset: Dataset,
    config: TrainConfig,
    result: TrainResult,
    extra: dict[str, Any] | None = None,
) -> None:
    """Weights, policy.json (with ``extra``'s keys) and the figures into an existing (temporary) folder."""
    from hevmpc.learn.figures import error_histogram, learning_curves, structure_search_plot

    replace(result.network, info={**policy_info(dataset, config, result), **(extra or {})}).save(directory)
    error_histogram(result.test_errors, directory / "error_histogram.png")
    learning_curves(result.curves, result.best_epoch, directory / "learning_curves.png")
    structure_search_plot(result.structure_search, directory / "structure_search.png")
