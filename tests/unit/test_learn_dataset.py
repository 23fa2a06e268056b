"""Datasets on disk: the writer and reader agree, and bad folders are InputErrors naming the place."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from hevmpc.errors import InputError
from hevmpc.learn.dataset import load_dataset, samples_hash, split_by_drive, write_dataset
from hevmpc.learn.synthetic import smooth_dataset, smooth_label
from hevmpc.policies.features import FeatureExtractor, feature_matrix, paper_features, parse_feature

HORIZON = 4


@pytest.fixture()
def frame_meta() -> tuple[pd.DataFrame, dict]:
    return smooth_dataset(6, 40, HORIZON, np.random.default_rng(3))


def test_round_trip_keeps_samples_and_hash(tmp_path, frame_meta) -> None:
    frame, meta = frame_meta
    write_dataset(tmp_path / "ds", frame, meta)
    ds = load_dataset(tmp_path / "ds")
    assert ds.features == tuple(paper_features(HORIZON))
    assert ds.horizon == HORIZON
    assert ds.n_samples == len(frame)
    assert ds.hash == ds.content_hash == samples_hash(frame, meta["features"], HORIZON)
    # labels are the known function of the features
    np.testing.assert_allclose(ds.targets, smooth_label(ds.inputs[:, 0], ds.inputs[:, 1:]))
    stored = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert {"features", "horizon", "config", "vehicle", "code_version", "hash"} <= set(stored)


def test_hash_ignores_solve_time_and_row_order(frame_meta) -> None:
    frame, meta = frame_meta
    shuffled = frame.sample(frac=1.0, random_state=1).assign(solve_us=123.0)
    assert samples_hash(shuffled, meta["features"], HORIZON) == samples_hash(frame, meta["features"], HORIZON)
    changed = frame.copy()
    changed.loc[0, "u_0"] += 1e-12
    assert samples_hash(changed, meta["features"], HORIZON) != samples_hash(frame, meta["features"], HORIZON)


def test_failed_solves_are_not_trained_on(tmp_path, frame_meta) -> None:
    frame, meta = frame_meta
    frame = frame.copy()
    frame.loc[::3, "status"] = "max_iter"
    frame.loc[::3, "u_0"] = np.nan  # a failed solve may leave garbage: never read
    write_dataset(tmp_path / "ds", frame, meta)
    ds = load_dataset(tmp_path / "ds")
    assert ds.n_samples == int((frame["status"] == "ok").sum())
    assert ds.rows_total == len(frame)


def test_several_parquet_files_are_one_dataset(tmp_path, frame_meta) -> None:
    frame, meta = frame_meta
    half = len(frame) // 2
    write_dataset(tmp_path / "ds", frame.iloc[:half], meta, file_name="part-0.parquet")
    write_dataset(tmp_path / "ds", frame.iloc[half:], {**meta}, file_name="part-1.parquet")
    assert load_dataset(tmp_path / "ds").n_samples == len(frame)


def test_missing_folder_and_files(tmp_path, frame_meta) -> None:
    with pytest.raises(InputError, match="does not exist"):
        load_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"dataset\.json"):
        load_dataset(tmp_path / "empty")
    frame, meta = frame_meta
    write_dataset(tmp_path / "ds", frame, meta)
    (tmp_path / "ds" / "samples.parquet").unlink()
    with pytest.raises(InputError, match=r"no \*\.parquet"):
        load_dataset(tmp_path / "ds")


def test_wrong_columns_and_values(tmp_path, frame_meta) -> None:
    frame, meta = frame_meta
    write_dataset(tmp_path / "a", frame, meta)
    frame.drop(columns=["accel_2"]).to_parquet(tmp_path / "a" / "samples.parquet")
    with pytest.raises(InputError, match=r"samples\.parquet: missing column.*accel_2"):
        load_dataset(tmp_path / "a")

    bad = frame.copy()
    bad["soc"] = bad["soc"].astype(str)
    write_dataset(tmp_path / "b", frame, meta)
    bad.to_parquet(tmp_path / "b" / "samples.parquet")
    with pytest.raises(InputError, match="column soc: not numeric"):
        load_dataset(tmp_path / "b")

    nan = frame.copy()
    nan.loc[7, "accel_1"] = np.inf
    write_dataset(tmp_path / "c", nan, meta)
    with pytest.raises(InputError, match="row 7, column accel_1: not finite"):
        load_dataset(tmp_path / "c")

    doubled = pd.concat([frame, frame.iloc[[5]]])
    write_dataset(tmp_path / "d", doubled, meta)
    with pytest.raises(InputError, match="appears twice"):
        load_dataset(tmp_path / "d")


def test_bad_dataset_json(tmp_path, frame_meta) -> None:
    frame, meta = frame_meta
    write_dataset(tmp_path / "ds", frame, meta)
    path = tmp_path / "ds" / "dataset.json"
    good = json.loads(path.read_text())
    for change, message in (
        ({"horizon": 0}, "horizon"),
        ({"features": ["soc", "warp_speed"]}, "unknown feature 'warp_speed'"),
        ({"hash": None, "config": None} | {"code_version": None}, None),
    ):
        data = {**good, **change}
        path.write_text(json.dumps(data))
        if message is None:
            load_dataset(tmp_path / "ds")  # present, even if null, is enough
        else:
            with pytest.raises(InputError, match=message):
                load_dataset(tmp_path / "ds")
    path.write_text(json.dumps({k: v for k, v in good.items() if k != "vehicle"}))
    with pytest.raises(InputError, match=r"missing key.*vehicle"):
        load_dataset(tmp_path / "ds")
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_dataset(tmp_path / "ds")


def test_split_by_drive_has_no_drive_in_two_sets(tmp_path) -> None:
    frame, meta = smooth_dataset(11, 20, HORIZON, np.random.default_rng(0))
    write_dataset(tmp_path / "ds", frame, meta)
    ds = load_dataset(tmp_path / "ds")
    split = split_by_drive(ds, 0.15, 0.15, np.random.default_rng(1))
    sets = [set(ds.drive_id[rows].tolist()) for rows in (split.train, split.validation, split.test)]
    assert all(sets)
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert sets[0] | sets[1] | sets[2] == set(ds.drives)
    assert len(split.train) + len(split.validation) + len(split.test) == ds.n_samples
    assert sets == [set(split.drives[k]) for k in ("train", "validation", "test")]
    # the same generator state gives the same split
    again = split_by_drive(ds, 0.15, 0.15, np.random.default_rng(1))
    assert again.drives == split.drives


def test_split_needs_three_drives(tmp_path) -> None:
    frame, meta = smooth_dataset(2, 20, HORIZON, np.random.default_rng(0))
    write_dataset(tmp_path / "ds", frame, meta)
    with pytest.raises(InputError, match="at least 3"):
        split_by_drive(load_dataset(tmp_path / "ds"), 0.15, 0.15, np.random.default_rng(0))


def test_feature_names() -> None:
    assert parse_feature("accel_3").index == 3
    assert parse_feature("speed_mps").index is None
    assert parse_feature("demand_torque_0").field == "demand_torque_nm"
    with pytest.raises(InputError, match="unknown feature"):
        parse_feature("accel")
    extractor = FeatureExtractor(["soc", "accel_0", "accel_1", "speed_mps", "accel_2", "demand_torque_1"])
    assert extractor.preview_length == 3
    windows = {"accel_mps2": np.arange(12.0).reshape(3, 4), "demand_torque_nm": -np.ones((3, 4))}
    scalars = {"soc": np.array([0.5, 0.6, 0.7]), "speed_mps": np.array([1.0, 2.0, 3.0])}
    x = feature_matrix(extractor.names, scalars, windows)
    np.testing.assert_array_equal(x[1], [0.6, 4.0, 5.0, 2.0, 6.0, -1.0])


def test_episodes_of_one_drive_are_distinct_samples_in_one_set(tmp_path, frame_meta) -> None:
    frame, meta = frame_meta
    again = frame.assign(soc=frame["soc"] + 0.01, episode=1)
    both = pd.concat([frame.assign(episode=0), again], ignore_index=True)
    write_dataset(tmp_path / "ds", both, meta)
    ds = load_dataset(tmp_path / "ds")
    assert ds.n_samples == 2 * len(frame)
    split = split_by_drive(ds, 0.2, 0.2, np.random.default_rng(0))
    for rows in (split.train, split.validation, split.test):
        drives = set(ds.drive_id[rows].tolist())
        assert np.sum(np.isin(ds.drive_id, list(drives))) == rows.size  # both episodes of each drive
    doubled = pd.concat([both, both.iloc[[3]]])
    write_dataset(tmp_path / "d", doubled, meta)
    with pytest.raises(InputError, match="episode=0 step=3 appears twice"):
        load_dataset(tmp_path / "d")
