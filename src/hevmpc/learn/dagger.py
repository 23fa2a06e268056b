"""DAgger (Ross, Gordon & Bagnell 2011) for the DNN-MPC: the network's own states, labelled by the NMPC.

A network trained on the NMPC's closed-loop states drifts, in its own closed loop, to states the
NMPC never visited, where its error is larger. DAgger closes that gap by asking the NMPC what it
would do there:

0. Train on the dataset (``train_network``, the configured structure search): network 0.
1. Round r = 1 .. K: roll network r-1 out in closed loop (``hevmpc.sim.simulate`` with the
   ``NeuralPolicy``, safety layer and guard as deployed) on every drive from every ``[dagger]
   soc0``; at each step with positive demand while moving (the steps the collector samples) ask
   the NMPC for its optimal sequence at that observation (``NmpcPolicy.step``, warm-started along
   the network's trajectory; ``nmpc_sample``: as the collector records a solve). Aggregate these
   samples with the dataset and every earlier round's, and retrain from fresh (seeded) weights
   on the structure network 0 chose: network r.
2. Every network is also rolled out without labels once trained, so each round reports its
   closed-loop gap: 100 x (fuel of the network / fuel of the NMPC - 1) on the same drives from
   the same SOCs, raw and SOC-corrected (``fuel_kg_soc_corrected``), mean over the rollouts.
3. The policy is the last round's network, or (``[dagger] keep = "best"``) the round's whose
   rollouts are best: the most charge-sustaining (SAE J1711), then the least fuel gap (against
   the DP at each run's final SOC where ``dp_reference``): Ross et al. return the best of the
   rounds' policies, since a later round is not always better (the full study's seed 12 went
   +1.68, +1.31, +1.38, +1.84 points over rounds 0-3).
4. Full operation (``[dagger] calibrate_mode``): the kept network's mode thresholds are chosen
   on the ``mode_start_at`` x ``mode_stop_below`` x ``mode_braking_idle_share`` grid by more
   unlabelled rollouts (``calibrate_mode``); the mode network's score is a regression of a 0/1
   target, and where its thresholds sit is a closed-loop question (starts against charge), not a
   training one; so is how long the engine idles through braking (no samples there).

A DAgger sample keeps its drive's name, so it falls in the split set of that drive: the split
is the dataset's own (``split_of``, the seed's) in every round, and a drive the dataset does not
hold goes to training. Rows whose NMPC solve failed are kept with their status and never trained
on, as in a collection. With K = 0 nothing of this runs: the plain training.

Resumable: each round is kept in a scratch folder (``round-RR/``: the policy, its rollouts and
labels, ``round.json`` written last) whose identity (data, settings, drives, expert) is checked
on reuse; a rerun continues after the last complete round.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.learn.config import TrainConfig
from hevmpc.learn.dataset import STATUS_OK, Dataset, samples_frame
from hevmpc.policies.base import Decision, Observation, Policy
from hevmpc.policies.equivalence import EquivalenceFactor
from hevmpc.policies.features import output_names
from hevmpc.policies.neural_full import MODE_THRESHOLDS_KEY, ModeThresholds
from hevmpc.vehicle.vehicle import Vehicle

IDENTITY_FILE = "dagger.json"
ROUND_FILE = "round.json"
LABELS_FILE = "labels.parquet"
POLICY_SUBDIR = "policy"
EPISODE_BASE = 1_000_000
"""DAgger samples' ``episode``: EPISODE_BASE x round + rollout index (a collection's are small)."""


@dataclass(frozen=True)
class Expert:
    """What the labelling NMPC is built from (sent to each rollout worker)."""

    vehicle: Vehicle
    equivalence_factor: EquivalenceFactor
    horizon: int
    preview: str = "perfect"
    """What the NMPC previewed in the collection (``hevmpc.preview``): every rollout, the
    network's and the NMPC's, previews the same (a network trained on forecast data is rolled
    out and labelled on that forecast)."""
    predictor: str | None = None
    """The forecast's predictor folder (None: the shipped one)."""


def nmpc_sample(step: Any, horizon: int) -> tuple[NDArray[np.float64], str, float, NDArray[np.float64]]:
    """The sample of one NMPC step (``NmpcStep``) as a collection records a solve: its optimal
    sequence (NaN when there is no solution), status, solve time in us and, in full operation,
    the plan's engine state over the horizon (1 on; NaN in the paper operation)."""
    on = np.full(horizon, np.nan) if step.schedule is None else np.asarray(step.schedule, dtype=float)
    solution = step.solution
    if solution is None:
        return np.full(horizon, np.nan), str(step.reason), 0.0, on
    return np.asarray(solution.u, dtype=float), str(solution.status), float(solution.solve_time_s * 1e6), on


def labelling_nmpc(expert: Expert) -> Any:
    """The expert's NMPC with the labelling settings (``labelling_nmpc_settings``): the NMPC
    that collected the dataset."""
    from hevmpc.policies.nmpc import NmpcPolicy
    from hevmpc.policies.nmpc_settings import labelling_nmpc_settings

    return NmpcPolicy(
        expert.vehicle,
        horizon=expert.horizon,
        equivalence_factor=expert.equivalence_factor,
        settings=labelling_nmpc_settings(),
    )


class _Labelled(Policy):
    """Decides as the learner does; at every sampled step also records the NMPC's answer there."""

    def __init__(self, learner: Policy, nmpc: Any, features: Sequence[str]) -> None:
        super().__init__(learner.vehicle)
        from hevmpc.policies.features import FeatureExtractor

        self.name = learner.name
        self.learner = learner
        self.nmpc = nmpc
        self.extract = FeatureExtractor(features)
        self.n_features = len(features)
        self.rows: list[
            tuple[int, NDArray[np.float64], NDArray[np.float64], str, float, NDArray[np.float64]]
        ] = []

    @property
    def preview_steps(self) -> int:
        return max(self.learner.preview_steps, self.nmpc.preview_steps)

    def reset(self) -> None:
        self.learner.reset()
        self.nmpc.reset()
        self.rows = []

    def decide(self, obs: Observation) -> Decision:
        if obs.moving and obs.demand_torque_nm > 0:
            u, status, solve_us, on = nmpc_sample(self.nmpc.step(obs), self.nmpc.horizon)
            self.rows.append(
                (obs.step, self.extract(obs, np.empty(self.n_features)), u, status, solve_us, on)
            )
        return self.learner.decide(obs)


@dataclass(frozen=True)
class Rollout:
    """One closed-loop run: the network of ``policy_dir`` (None: the NMPC itself) on a drive."""

    drive: Cycle
    soc0: float
    policy_dir: str | None
    expert: Expert
    label: bool = False
    """Record the NMPC's sample at every sampled step (the network's rollouts only)."""
    features: tuple[str, ...] = ()
    dp_reference: bool = False
    """Also the DP held to the run's own final SOC (``vs_dp_eq_pct``, ``hevmpc.dp.reference``)."""
    mode_thresholds: ModeThresholds | None = None
    """A full-operation network's thresholds in place of its policy's own."""


def run_rollout(job: Rollout) -> tuple[dict[str, Any], list[Any]]:
    """Simulate ``job``; its summary (fuel, SOC-corrected fuel, final SOC, fallbacks, J1711's NEC,
    engine starts) and rows."""
    from hevmpc.policies.neural_full import dnn_policy
    from hevmpc.preview import make_forecaster
    from hevmpc.sim.simulator import simulate

    e = job.expert
    policy: Policy
    if job.policy_dir is None:
        policy = labelling_nmpc(e)
    else:  # the paper operation's network or the full operation's (mode and split) as deployed
        options = {} if job.mode_thresholds is None else {"mode_thresholds": job.mode_thresholds}
        policy = dnn_policy(e.vehicle, job.policy_dir, horizon=e.horizon, **options)
        if job.label:
            policy = _Labelled(policy, labelling_nmpc(e), job.features)
    preview = make_forecaster(e.preview, e.predictor) or "perfect"
    trajectory = simulate(job.drive, policy, soc0=job.soc0, horizon=e.horizon, preview=preview)
    summary = trajectory.summary()
    result = {
        "drive": job.drive.name,
        "soc0": job.soc0,
        "fuel_kg": summary["fuel_kg"],
        "fuel_kg_soc_corrected": summary["fuel_kg_soc_corrected"],
        "soc_final": summary["soc_final"],
        "fallbacks": summary["fallbacks"],
        "charge_sustaining": summary["charge_sustaining"],
        "nec_pct": summary["nec_pct"],
        "engine_starts": summary["engine_starts"],
    }
    if job.dp_reference:
        from hevmpc.dp.reference import dp_reference

        reference = dp_reference(e.vehicle, job.drive, trajectory.soc_initial, trajectory.soc_final)
        result["vs_dp_eq_pct"] = (
            None if reference is None else reference.keys(summary["fuel_kg"])["vs_dp_eq_pct"]
        )
    return result, (policy.rows if isinstance(policy, _Labelled) else [])


def run_rollouts(jobs: list[Rollout], workers: int) -> list[tuple[dict[str, Any], list[Any]]]:
    """Every job, in job order (``workers`` processes; an interrupt ends them at once)."""
    if workers <= 1 or len(jobs) <= 1:
        return [run_rollout(j) for j in jobs]
    from hevmpc.interrupts import worker_pool

    with worker_pool(min(workers, len(jobs))) as pool:
        return list(pool.map(run_rollout, jobs))


def rollout_frame(
    features: Sequence[str],
    horizon: int,
    round_index: int,
    results: list[tuple[dict[str, Any], list[Any]]],
    full: bool = False,
) -> pd.DataFrame:
    """The labelled samples of one round's rollouts in the dataset's layout (``episode``:
    EPISODE_BASE x round + rollout index; in ``full`` operation also the plan's engine state)."""
    from hevmpc.learn.dataset import engine_names

    frames = []
    for i, (summary, rows) in enumerate(results):
        n = len(rows)
        frame = samples_frame(
            features,
            [summary["drive"]] * n,
            [r[0] for r in rows],
            np.array([r[1] for r in rows], dtype=float).reshape(n, len(features)),
            np.array([r[2] for r in rows], dtype=float).reshape(n, horizon),
            status=[r[3] for r in rows],
            solve_us=[r[4] for r in rows],
        )
        if full:
            on = np.array([r[5] for r in rows], dtype=float).reshape(n, horizon)
            for j, name in enumerate(engine_names(horizon)):
                frame[name] = on[:, j]
        frame.insert(2, "episode", EPISODE_BASE * round_index + i)
        frame.insert(3, "soc0", summary["soc0"])
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def aggregate(dataset: Dataset, frames: Sequence[pd.DataFrame]) -> Dataset:
    """``dataset`` with the "ok" rows of ``frames`` (DAgger's samples) appended."""
    if not frames:
        return dataset
    extra = pd.concat(frames, ignore_index=True)
    extra = extra[extra["status"].astype(str) == STATUS_OK]
    features = list(dataset.features)
    engine = None
    if dataset.engine_targets is not None:
        from hevmpc.learn.dataset import engine_names

        engine = np.vstack(
            [dataset.engine_targets, extra[engine_names(dataset.horizon)].to_numpy(dtype=np.float64)]
        )
    return replace(
        dataset,
        engine_targets=engine,
        inputs=np.vstack([dataset.inputs, extra[features].to_numpy(dtype=np.float64)]),
        targets=np.vstack([dataset.targets, extra[output_names(dataset.horizon)].to_numpy(dtype=np.float64)]),
        drive_id=np.concatenate([dataset.drive_id, extra["drive_id"].astype(str).to_numpy(dtype=object)]),
        step=np.concatenate([dataset.step, extra["step"].to_numpy(dtype=np.int64)]),
    )


def gap(network: list[dict[str, Any]], nmpc: list[dict[str, Any]]) -> dict[str, Any]:
    """Closed-loop gap of the network's rollouts to the NMPC's (same drives and SOCs, same order):
    mean over rollouts of 100 x (fuel / NMPC fuel - 1), raw and SOC-corrected."""
    raw = [100.0 * (a["fuel_kg"] / b["fuel_kg"] - 1.0) for a, b in zip(network, nmpc, strict=True)]
    corrected = [
        100.0 * (a["fuel_kg_soc_corrected"] / b["fuel_kg_soc_corrected"] - 1.0)
        for a, b in zip(network, nmpc, strict=True)
    ]
    out: dict[str, Any] = {}
    if all(a.get("vs_dp_eq_pct") is not None for a in [*network, *nmpc]):
        # the figure: points above the DP held to each run's final SOC, the network's less the NMPC's
        out["vs_dp_eq_gap_points"] = float(
            np.mean([a["vs_dp_eq_pct"] for a in network]) - np.mean([b["vs_dp_eq_pct"] for b in nmpc])
        )
    return {
        **out,
        "charge_sustaining": int(sum(bool(a["charge_sustaining"]) for a in network)),
        "rollouts": len(network),
        "fuel_gap_pct": float(np.mean(raw)),
        "fuel_gap_soc_corrected_pct": float(np.mean(corrected)),
        "soc_final_mean": float(np.mean([a["soc_final"] for a in network])),
        "fallbacks": int(sum(a["fallbacks"] for a in network)),
    }


def drives_hash(drives: Sequence[Cycle]) -> list[str]:
    """Names and content of the drives (the scratch's identity)."""

    def content(d: Cycle) -> str:
        raw = np.asarray(d.speed_mps).tobytes() + np.asarray(d.grade_pct).tobytes()
        return hashlib.sha256(raw).hexdigest()[:16]

    return [f"{d.name}:{content(d)}" for d in drives]


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def _open_scratch(scratch: Path, identity: dict[str, Any]) -> None:
    scratch.mkdir(parents=True, exist_ok=True)
    marker = scratch / IDENTITY_FILE
    if marker.exists():
        if json.loads(marker.read_text()) != json.loads(json.dumps(identity, default=str)):
            raise InputError(
                f"{scratch}: an interrupted DAgger training with other inputs or settings is there; "
                "remove it or train into another folder"
            )
    else:
        _write_json(marker, identity)


Fixed = dict[str, tuple[int, ...]]
"""Each network's hidden layers (``split``; in full operation also ``mode``)."""


def hidden_layers(policy_dir: Path) -> Fixed:
    """The hidden layers of a policy folder's networks: ``split`` (the policy's) and, in full
    operation, ``mode`` (``mode/``)."""
    from hevmpc.policies.neural_full import MODE_DIR

    def read(folder: Path) -> tuple[int, ...]:
        return tuple(int(n) for n in json.loads((folder / "policy.json").read_text())["hidden_layers"])

    fixed = {"split": read(policy_dir)}
    if (policy_dir / MODE_DIR).is_dir():
        fixed["mode"] = read(policy_dir / MODE_DIR)
    return fixed


def with_structure(config: TrainConfig, hidden: Sequence[int]) -> TrainConfig:
    """``config`` training exactly the structure ``hidden`` (no search)."""
    structure = config.structure.model_copy(
        update={"initial_hidden": tuple(hidden), "growth_step": tuple(0 for _ in hidden), "max_growth": 0}
    )
    return config.model_copy(update={"structure": structure})


@dataclass
class DaggerOutcome:
    """The kept round's policy folder (in the scratch), its training data and the rounds."""

    policy_dir: Path
    dataset: Dataset
    rounds: list[dict[str, Any]]
    nmpc: list[dict[str, Any]]
    calibration: dict[str, Any] | None = None
    """Full operation: the mode thresholds chosen for the kept round's network and the grid's
    figures (``calibrate_mode``); None where none ran."""
    kept_round: int = 0
    """The round whose network ``policy_dir`` holds (``[dagger] keep``)."""


def run_dagger(
    dataset: Dataset,
    config: TrainConfig,
    drives: Sequence[Cycle],
    expert: Expert,
    scratch: Path,
    *,
    train: Callable[[Dataset, TrainConfig, dict[str, list[str]] | None, str, Fixed | None], Any],
    write: Callable[[Path, Dataset, TrainConfig, Any], None],
    log: Callable[[str], None] | None = None,
) -> DaggerOutcome:
    """K = ``config.dagger.rounds`` rounds after the first training, kept in ``scratch``.

    ``train(dataset, config, split_drives, label, fixed)`` trains (``train_network``; the full
    operation's two networks) and ``write(dir, dataset, config, result)`` writes a policy folder
    (``write_policy``); passed in so that this module needs no torch. ``fixed`` is None in round
    0 (the structure search) and after it each network's hidden layers as round 0 chose them
    (``hidden_layers``)."""
    from hevmpc.learn.train import split_of

    say = log or (lambda _line: None)
    d = config.dagger
    k = d.rounds
    identity = {
        "data": dataset.content_hash,
        "settings": config.model_dump(mode="json"),
        "drives": drives_hash(drives),
        "vehicle": expert.vehicle.content_hash,
        "lambda": repr(expert.equivalence_factor),
        "horizon": expert.horizon,
        **({"preview": expert.preview, "predictor": expert.predictor} if expert.preview != "perfect" else {}),
    }
    _open_scratch(scratch, identity)
    jobs = [(drive, soc) for soc in d.soc0 for drive in drives]

    nmpc_file = scratch / "nmpc.json"
    if nmpc_file.exists():
        nmpc = json.loads(nmpc_file.read_text())
    else:
        t0 = time.perf_counter()
        nmpc = [
            r
            for r, _ in run_rollouts(
                [Rollout(dv, s, None, expert, dp_reference=d.dp_reference) for dv, s in jobs], d.workers
            )
        ]
        _write_json(nmpc_file, nmpc)
        say(f"dagger: NMPC reference on {len(jobs)} rollouts in {time.perf_counter() - t0:.0f} s")

    split_drives = split_of(dataset, config).drives
    rounds: list[dict[str, Any]] = []
    labels: list[pd.DataFrame] = []
    fixed: Fixed | None = None
    full = dataset.engine_targets is not None
    data = dataset
    for r in range(k + 1):
        folder = scratch / f"round-{r:02d}"
        policy_dir = folder / POLICY_SUBDIR
        data = aggregate(dataset, labels)
        done = folder / ROUND_FILE
        if done.exists():
            record = json.loads(done.read_text())
            say(f"dagger round {r}/{k}: kept from an earlier run (gap {record['fuel_gap_pct']:+.3f} %)")
        else:
            t0 = time.perf_counter()
            if not (policy_dir / "policy.json").exists():
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir(parents=True)
                result = train(data, config, split_drives, f"training, DAgger round {r}/{k}", fixed)
                tmp = folder / f".{POLICY_SUBDIR}.tmp-{os.getpid()}"
                tmp.mkdir()
                write(tmp, data, config if fixed is None else with_structure(config, fixed["split"]), result)
                os.replace(tmp, policy_dir)
            trained_s = time.perf_counter() - t0
            meta = json.loads((policy_dir / "policy.json").read_text())
            label = r < k
            t1 = time.perf_counter()
            results = run_rollouts(
                [
                    Rollout(dv, s, str(policy_dir), expert, label, dataset.features, d.dp_reference)
                    for dv, s in jobs
                ],
                d.workers,
            )
            added = 0
            if label:
                frame = rollout_frame(dataset.features, dataset.horizon, r + 1, results, full)
                tmp_file = folder / f".{LABELS_FILE}.tmp-{os.getpid()}"
                frame.to_parquet(tmp_file, index=False)
                os.replace(tmp_file, folder / LABELS_FILE)
                added = int((frame["status"] == STATUS_OK).sum())
            record = {
                "round": r,
                "samples": data.n_samples,
                "samples_labelled": added,
                "hidden_layers": meta["hidden_layers"],
                **{
                    f"{net}_hidden_layers": list(h)
                    for net, h in hidden_layers(policy_dir).items()
                    if net != "split"
                },
                "validation_mse": meta["validation_error"],
                "test_mse": meta["test_error"],
                **gap([s for s, _ in results], nmpc),
                "runs": [s for s, _ in results],
                "train_seconds": round(trained_s, 1),
                "rollout_seconds": round(time.perf_counter() - t1, 1),
            }
            _write_json(done, record)
            say(
                f"dagger round {r}/{k}: {meta['hidden_layers']} on {data.n_samples} samples, validation "
                f"MSE {meta['validation_error']:.4g}; closed loop vs NMPC fuel "
                f"{record['fuel_gap_pct']:+.3f} % "
                f"(SOC-corrected {record['fuel_gap_soc_corrected_pct']:+.3f} %"
                + (
                    f", vs DP eq. {record['vs_dp_eq_gap_points']:+.3f} points"
                    if "vs_dp_eq_gap_points" in record
                    else ""
                )
                + ")"
                + (f"; {added} states labelled" if label else "")
                + f" [{trained_s:.0f} s train, {record['rollout_seconds']:.0f} s rollouts]"
            )
        rounds.append(record)
        if r < k:
            labels.append(pd.read_parquet(folder / LABELS_FILE))
        if r == 0:  # later rounds retrain the structures the first training chose
            fixed = hidden_layers(policy_dir)
    kept = kept_round(rounds, d.keep)
    if kept != k:
        say(f"dagger: round {kept}'s network kept (the best by its rollouts)")
        data = aggregate(dataset, labels[:kept])
    final = scratch / f"round-{kept:02d}" / POLICY_SUBDIR
    calibration = None
    if (
        full
        and d.calibrate_mode
        and len(d.mode_start_at) * len(d.mode_stop_below) * len(d.mode_braking_idle_share) > 1
    ):
        calibration = calibrate_mode(final, jobs, expert, config, nmpc, rounds[kept], scratch, say)
    return DaggerOutcome(
        policy_dir=final, dataset=data, rounds=rounds, nmpc=nmpc, calibration=calibration, kept_round=kept
    )


CALIBRATION_FILE = "calibration.json"


def calibrate_mode(
    policy_dir: Path,
    jobs: Sequence[tuple[Cycle, float]],
    expert: Expert,
    config: TrainConfig,
    nmpc: list[dict[str, Any]],
    own_round: dict[str, Any],
    scratch: Path,
    say: Callable[[str], None],
) -> dict[str, Any]:
    """The full-operation network's ``ModeThresholds`` (start_at, stop_below, braking idle share)
    chosen on the ``[dagger]`` grid by closed-loop rollouts on ``jobs``: the most
    charge-sustaining rollouts (SAE J1711), then the least fuel (``gap``: against the DP at each
    run's final SOC where ``dp_reference``, else SOC-corrected against the NMPC). The kept round's
    rollouts (``own_round``) stand for the policy's own thresholds; each grid point is kept in
    ``scratch`` (a rerun resumes)."""
    import itertools

    d = config.dagger
    own = ModeThresholds.of_policy(json.loads((policy_dir / "policy.json").read_text()))
    folder = scratch / "calibration"
    folder.mkdir(exist_ok=True)
    points: list[dict[str, Any]] = []
    for start_at, stop_below, share in itertools.product(
        d.mode_start_at, d.mode_stop_below, d.mode_braking_idle_share
    ):
        thresholds = ModeThresholds(start_at, stop_below, share)
        name = f"start {start_at:g} / stop {stop_below:g} / braking idle {share:g}"
        file = folder / f"start-{start_at:g}-stop-{stop_below:g}-idle-{share:g}.json"
        if file.exists():
            point = json.loads(file.read_text())
        else:
            t0 = time.perf_counter()
            if thresholds == own:
                results = own_round["runs"]
            else:
                runs = [
                    Rollout(
                        dv,
                        s,
                        str(policy_dir),
                        expert,
                        dp_reference=d.dp_reference,
                        mode_thresholds=thresholds,
                    )
                    for dv, s in jobs
                ]
                results = [r for r, _ in run_rollouts(runs, d.workers)]
            point = {
                **asdict(thresholds),
                **gap(results, nmpc),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            _write_json(file, point)
        points.append(point)
        figure, what = _calibration_objective(point)
        say(
            f"mode thresholds {name}: {point['charge_sustaining']}/{point['rollouts']} "
            f"charge-sustaining, {what} {figure:+.3f}"
        )
    best = min(points, key=_ranking)
    chosen = {f.name: best[f.name] for f in fields(ModeThresholds)}
    say("mode thresholds chosen: " + ", ".join(f"{k} {v:g}" for k, v in chosen.items()))
    return {
        **chosen,
        "rule": "most charge-sustaining rollouts (|NEC| <= 1 %), then the least fuel gap",
        "grid": points,
    }


def kept_round(rounds: Sequence[dict[str, Any]], keep: str) -> int:
    """The round whose network is the policy (``[dagger] keep``): the last, or the first of the
    best by ``_ranking``."""
    if keep == "last":
        return len(rounds) - 1
    return min(range(len(rounds)), key=lambda r: _ranking(rounds[r]))


def closed_loop_figures(meta: dict[str, Any]) -> dict[str, Any] | None:
    """A DAgger-trained policy's rollouts on its training drives as it is deployed (``policy.json``
    as ``meta``): the calibration's chosen grid point where its mode thresholds were calibrated,
    else the kept round's record; None for a policy trained without DAgger."""
    dagger = meta.get("dagger")
    if not dagger:
        return None
    calibration = meta.get(MODE_THRESHOLDS_KEY) or {}
    names = [f.name for f in fields(ModeThresholds)]
    for point in calibration.get("grid", []):
        if all(point[n] == calibration[n] for n in names):
            return dict(point)
    record: dict[str, Any] = dagger["per_round"][dagger["kept_round"]]
    return record


def best_policy(metas: Sequence[dict[str, Any]]) -> int:
    """The index of the best of several DAgger-trained policies (``policy.json`` each) by their
    ``closed_loop_figures``: the most charge-sustaining rollouts, then the least fuel gap (the
    rule that keeps a round and calibrates the thresholds); the first of equals."""
    figures = [closed_loop_figures(m) for m in metas]
    if any(f is None for f in figures):
        raise InputError("choosing among policies needs each trained with DAgger (its rollouts)")
    return min(range(len(metas)), key=lambda i: _ranking(figures[i] or {}))


def _ranking(point: dict[str, Any]) -> tuple[int, float]:
    """The order of rounds and calibration points, best first: the most charge-sustaining
    rollouts, then the least fuel (``_calibration_objective``)."""
    return -int(point["charge_sustaining"]), _calibration_objective(point)[0]


def _calibration_objective(point: dict[str, Any]) -> tuple[float, str]:
    """A grid point's fuel figure and its name: points above the DP at equal final SOC (the
    network's less the NMPC's) where known, else the SOC-corrected gap to the NMPC in %."""
    if "vs_dp_eq_gap_points" in point:
        return float(point["vs_dp_eq_gap_points"]), "vs NMPC, DP eq. points"
    return float(point["fuel_gap_soc_corrected_pct"]), "vs NMPC SOC-corrected %"


def summary(outcome: DaggerOutcome, config: TrainConfig) -> dict[str, Any]:
    """policy.json's ``dagger`` entry: the settings and every round (rollouts left out)."""
    return {
        "rounds": config.dagger.rounds,
        "soc0": list(config.dagger.soc0),
        "drives": sorted({r["drive"] for r in outcome.nmpc}),
        "nmpc_fuel_kg": [r["fuel_kg"] for r in outcome.nmpc],
        "per_round": [{k: v for k, v in r.items() if k != "runs"} for r in outcome.rounds],
        "keep": config.dagger.keep,
        "kept_round": outcome.kept_round,
        "gap": "100 x (network fuel / NMPC fuel - 1), mean over the rollouts (drive x soc0)",
    }
