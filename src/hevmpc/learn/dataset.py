"""NMPC-labelled datasets on disk (SPEC: Datasets): one reader and one writer for everybody.

A DATASET_DIR holds Parquet files (``*.parquet``, one row per sample) with the columns
``drive_id``, ``step``, the input features (named as in ``hevmpc.policies.features``), the optimal
sequence ``u_0`` ... ``u_{N-1}``, ``status`` ("ok" for a solver success; any other row is never
trained on) and ``solve_us``, plus a ``dataset.json`` with at least ``features`` (names in
order), ``horizon``, ``config``, ``vehicle``, ``code_version`` and ``hash``.

``hash`` identifies the samples: SHA-256 over every column except ``solve_us`` (the only one
allowed to differ between two runs of one configuration), rows in (drive_id[, episode], step) order; see
``samples_hash``. ``load_dataset`` recomputes it as ``content_hash`` and reports both, so a
policy names the data it was trained on even if a writer hashed differently.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from hevmpc.errors import InputError
from hevmpc.policies.features import output_names, parse_features

DATASET_JSON = "dataset.json"
REQUIRED_META = ("features", "horizon", "config", "vehicle", "code_version", "hash")
STATUS_OK = "ok"
EPISODE = "episode"
"""Optional column: one drive run from several initial SOCs gives one episode each; a sample is
then identified by (drive_id, episode, step). All episodes of a drive go to the same split."""
SAMPLES_FILE = "samples.parquet"

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Dataset:
    """The trainable ("ok") samples of a dataset folder, in (drive_id[, episode], step) order."""

    path: Path
    features: tuple[str, ...]
    horizon: int
    inputs: FloatArray
    """(n_samples, n_features) raw features."""
    targets: FloatArray
    """(n_samples, horizon) the NMPC's u(k) .. u(k+N-1)."""
    drive_id: NDArray[Any]
    """(n_samples,) drive of each sample, as strings."""
    step: NDArray[np.int64]
    meta: dict[str, Any] = field(repr=False)
    hash: str
    """As written in dataset.json."""
    content_hash: str
    """Recomputed from the samples (``samples_hash``)."""
    rows_total: int
    """All rows, including those whose status is not "ok"."""
    engine_targets: FloatArray | None = None
    """Full operation: (n_samples, horizon) the engine state of the NMPC's plan (1 on, 0 off),
    columns ``engine_on_0`` .. (None in a paper-operation dataset)."""

    @property
    def n_samples(self) -> int:
        """Number of trainable samples."""
        return int(self.inputs.shape[0])

    @property
    def drives(self) -> list[str]:
        """Distinct drives in sorted order."""
        return sorted(set(self.drive_id.tolist()))

    @property
    def output_names(self) -> list[str]:
        """The target columns, ``u_0`` .. ``u_{N-1}``."""
        return output_names(self.horizon)

    def with_features(self, names: Sequence[str]) -> Dataset:
        """The same samples with only ``names`` as inputs, in that order."""
        missing = [n for n in names if n not in self.features]
        if missing:
            raise InputError(f"{self.path}: dataset has no feature(s) {', '.join(missing)}")
        columns = [self.features.index(n) for n in names]
        return replace(self, features=tuple(names), inputs=self.inputs[:, columns])

    def subset(self, rows: NDArray[np.int64] | NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
        """Inputs and targets of the selected rows (indices or a mask)."""
        return self.inputs[rows], self.targets[rows]

    def rows(self, mask: NDArray[np.bool_]) -> Dataset:
        """The samples where ``mask`` holds, as a dataset."""
        return replace(
            self,
            inputs=self.inputs[mask],
            targets=self.targets[mask],
            drive_id=self.drive_id[mask],
            step=self.step[mask],
            engine_targets=None if self.engine_targets is None else self.engine_targets[mask],
        )


def sample_key(frame: pd.DataFrame) -> list[str]:
    """The columns that identify a sample: drive_id, episode (if present), step."""
    return ["drive_id", EPISODE, "step"] if EPISODE in frame.columns else ["drive_id", "step"]


def samples_hash(frame: pd.DataFrame, features: Sequence[str], horizon: int) -> str:
    """SHA-256 of the samples without ``solve_us``, independent of row order and file split."""
    key = sample_key(frame)
    engine = [c for c in engine_names(horizon) if c in frame.columns]
    columns = [*key, *features, *output_names(horizon), *engine, "status"]
    ordered = frame.assign(drive_id=frame["drive_id"].astype(str)).sort_values(key, kind="stable")
    digest = hashlib.sha256()
    for name in columns:
        digest.update(name.encode())
        values = ordered[name]
        if name in ("drive_id", "status"):
            digest.update("\x1f".join(values.astype(str).tolist()).encode())
        elif name in ("step", EPISODE):
            digest.update(np.ascontiguousarray(values.to_numpy(dtype=np.int64)).tobytes())
        else:
            digest.update(np.ascontiguousarray(values.to_numpy(dtype=np.float64)).tobytes())
    return digest.hexdigest()


ENGINE_PREFIX = "engine_on_"


def engine_names(horizon: int) -> list[str]:
    """Full operation's columns of the plan's engine state, ``engine_on_0`` .. ``engine_on_{N-1}``."""
    return [f"{ENGINE_PREFIX}{i}" for i in range(horizon)]


def _check_meta(path: Path, meta: Any) -> tuple[list[str], int]:
    where = path / DATASET_JSON
    if not isinstance(meta, dict):
        raise InputError(f"{where}: expected a JSON object")
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise InputError(f"{where}: missing key(s) {', '.join(missing)}")
    features = meta["features"]
    if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
        raise InputError(f"{where}: features: expected a list of names")
    horizon = meta["horizon"]
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise InputError(f"{where}: horizon: expected a positive integer, got {horizon!r}")
    try:
        parse_features(features)
    except InputError as exc:
        raise InputError(f"{where}: features: {exc}") from None
    return features, horizon


def _read_parquet(file: Path) -> pd.DataFrame:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(file).to_pandas()
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{file}: not a readable Parquet file ({exc})") from None


def load_dataset(path: str | Path) -> Dataset:
    """Read and validate a dataset folder; every problem is an InputError naming file, row, column."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: dataset folder does not exist")
    meta_file = path / DATASET_JSON
    if not meta_file.is_file():
        raise InputError(f"{meta_file}: missing (a dataset folder holds dataset.json and *.parquet)")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{meta_file}: not valid JSON ({exc})") from None
    features, horizon = _check_meta(path, meta)
    files = sorted(path.glob("*.parquet"))
    if not files:
        raise InputError(f"{path}: no *.parquet files")
    u_columns = output_names(horizon)
    numeric = [*features, *u_columns]
    required = ["drive_id", "step", *numeric, "status", "solve_us"]
    frames = []
    for file in files:
        frame = _read_parquet(file)
        missing = [c for c in required if c not in frame.columns]
        if missing:
            raise InputError(f"{file}: missing column(s) {', '.join(missing)}")
        for column in [*numeric, "step"]:
            if not pd.api.types.is_numeric_dtype(frame[column]) or pd.api.types.is_bool_dtype(frame[column]):
                raise InputError(f"{file}: column {column}: not numeric ({frame[column].dtype})")
        ok = frame["status"].astype(str) == STATUS_OK
        values = frame.loc[ok, numeric].to_numpy(dtype=np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            row_in_file = int(np.flatnonzero(ok)[row])
            raise InputError(
                f"{file}: row {row_in_file}, column {numeric[col]}: not finite ({values[row, col]})"
            )
        kept = [*required, EPISODE] if EPISODE in frame.columns else required
        kept += [c for c in engine_names(horizon) if c in frame.columns]
        frames.append(frame[kept].assign(_file=file.name))
    data = pd.concat(frames, ignore_index=True)
    data["drive_id"] = data["drive_id"].astype(str)
    key = sample_key(data)
    duplicated = data.duplicated(key)
    if duplicated.any():
        first = data[duplicated].iloc[0]
        which = " ".join(f"{k}={first[k]}" for k in key)
        raise InputError(f"{path / first['_file']}: sample {which} appears twice")
    content_hash = samples_hash(data, features, horizon)
    rows_total = len(data)
    data = data[data["status"].astype(str) == STATUS_OK].sort_values(key, kind="stable")
    if data.empty:
        raise InputError(f"{path}: no sample with status {STATUS_OK!r}")
    engine = engine_names(horizon)
    engine_targets = None
    if all(c in data.columns for c in engine):
        engine_targets = data[engine].to_numpy(dtype=np.float64)
        if not np.isin(engine_targets, (0.0, 1.0)).all():
            raise InputError(f"{path}: columns {engine[0]} ..: expected 0 or 1 on every trainable row")
    return Dataset(
        path=path,
        features=tuple(features),
        horizon=horizon,
        inputs=data[features].to_numpy(dtype=np.float64),
        targets=data[u_columns].to_numpy(dtype=np.float64),
        drive_id=data["drive_id"].to_numpy(dtype=object),
        step=data["step"].to_numpy(dtype=np.int64),
        meta=meta,
        hash=str(meta["hash"]),
        content_hash=content_hash,
        rows_total=rows_total,
        engine_targets=engine_targets,
    )


def write_dataset(
    path: str | Path, frame: pd.DataFrame, meta: Mapping[str, Any], *, file_name: str = SAMPLES_FILE
) -> Path:
    """Write ``frame`` as ``path/file_name`` and ``path/dataset.json`` (folder created if needed).

    ``meta`` needs ``features`` and ``horizon``; ``config``, ``vehicle`` and ``code_version``
    default to empty values and ``hash`` to ``samples_hash`` of the frame. Both files are written
    to a temporary name and renamed, so a reader never sees half a file.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hevmpc import __version__

    path = Path(path)
    meta = dict(meta)
    if "features" not in meta or "horizon" not in meta:
        raise ValueError("write_dataset: meta needs 'features' and 'horizon'")
    features, horizon = list(meta["features"]), int(meta["horizon"])
    parse_features(features)
    columns = ["drive_id", "step", *features, *output_names(horizon), "status", "solve_us"]
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(f"write_dataset: frame lacks column(s) {', '.join(missing)}")
    extra = [c for c in frame.columns if c not in columns]
    meta.setdefault("config", {})
    meta.setdefault("vehicle", {})
    meta.setdefault("code_version", __version__)
    meta.setdefault("hash", samples_hash(frame, features, horizon))
    meta["features"], meta["horizon"] = features, horizon
    path.mkdir(parents=True, exist_ok=True)
    table = pa.Table.from_pandas(frame[columns + extra], preserve_index=False)
    target = path / file_name
    tmp = target.with_name(f".{target.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, target)
    meta_tmp = path / f".{DATASET_JSON}.tmp"
    meta_tmp.write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    os.replace(meta_tmp, path / DATASET_JSON)
    return target


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


@dataclass(frozen=True)
class Split:
    """Train / validation / test rows, split by drive so no drive is in two sets."""

    train: NDArray[np.int64]
    validation: NDArray[np.int64]
    test: NDArray[np.int64]
    drives: dict[str, list[str]]


def split_by_drive(
    dataset: Dataset, validation_fraction: float, test_fraction: float, rng: np.random.Generator
) -> Split:
    """Shuffle the drives and deal them out: at least one drive in each set.

    Neighbouring steps of one drive are nearly the same sample; splitting rows would leak the
    training set into validation and test, so whole drives go to one set.
    """
    drives = dataset.drives
    n = len(drives)
    if n < 3:
        raise InputError(f"{dataset.path}: {n} drive(s); splitting by drive needs at least 3")
    order = [drives[i] for i in rng.permutation(n)]
    n_test = min(max(1, round(test_fraction * n)), n - 2)
    n_val = min(max(1, round(validation_fraction * n)), n - 1 - n_test)
    sets = {
        "test": order[:n_test],
        "validation": order[n_test : n_test + n_val],
        "train": order[n_test + n_val :],
    }
    rows = {
        key: np.flatnonzero(np.isin(dataset.drive_id, np.asarray(value, dtype=object))).astype(np.int64)
        for key, value in sets.items()
    }
    return Split(
        train=rows["train"],
        validation=rows["validation"],
        test=rows["test"],
        drives={k: sorted(v) for k, v in sets.items()},
    )


def samples_frame(
    features: Sequence[str],
    drive_id: Sequence[Any] | NDArray[Any],
    step: Sequence[int] | NDArray[np.int64],
    inputs: FloatArray,
    targets: FloatArray,
    status: Sequence[str] | None = None,
    solve_us: Sequence[float] | FloatArray | None = None,
) -> pd.DataFrame:
    """A frame in the dataset's column layout from arrays (status "ok", solve_us 0 by default)."""
    n, horizon = targets.shape
    columns: dict[str, Any] = {
        "drive_id": np.asarray(drive_id).astype(str),
        "step": np.asarray(step, np.int64),
    }
    for j, name in enumerate(features):
        columns[name] = inputs[:, j]
    for j, name in enumerate(output_names(horizon)):
        columns[name] = targets[:, j]
    columns["status"] = np.asarray(status if status is not None else [STATUS_OK] * n, dtype=object)
    columns["solve_us"] = np.asarray(solve_us if solve_us is not None else np.zeros(n), dtype=np.float64)
    return pd.DataFrame(columns)
