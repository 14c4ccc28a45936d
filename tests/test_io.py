"""Leaderboard writers: AV1 h5 (FORMATS.md §A4) and AV2 parquet (§B6) read back against the spec."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from proin_pyg.io import (read_av1_h5, read_av2_parquet, read_scenario_json, to_scene, to_world,
                          to_world_batched, write_av1_h5, write_av2_parquet, write_scenario_json)


def _av1_inputs(rng: np.random.Generator):
    preds = {2645: rng.normal(size=(6, 30, 2)) * 100 + 2000.123456789,
             17: rng.normal(size=(3, 30, 2)) * 10}
    probs = {2645: np.array([3.0, 1, 1, 1, 2, 2]), 17: [0.2, 0.2, 0.6]}
    return preds, probs


def test_av1_h5_layout(tmp_path):
    preds, probs = _av1_inputs(np.random.default_rng(0))
    path = tmp_path / "sub" / "av1.h5"
    write_av1_h5(path, preds, probs)
    assert sorted(p.name for p in path.parent.iterdir()) == ["av1.h5"]  # no temp file left
    with h5py.File(path, "r") as f:
        assert list(f.keys()) == ["argoverse_forecasting"]
        dset = f["argoverse_forecasting"]
        assert dset.dtype == np.float64
        assert dset.compression == "gzip" and dset.compression_opts == 9
        rows = dset[()]
    assert rows.shape == ((6 + 3) * 30, 4)
    np.testing.assert_array_equal(rows[:180, 0], 2645.0)
    np.testing.assert_array_equal(rows[180:, 0], 17.0)
    # trajectory by trajectory, x/y carry float32 precision
    want_xy = preds[2645].reshape(-1, 2).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(rows[:180, 1:3], want_xy)
    # per-trajectory probability, normalised, repeated on its 30 rows
    np.testing.assert_allclose(rows[:180:30, 3], np.array([3, 1, 1, 1, 2, 2]) / 10)
    np.testing.assert_array_equal(rows[30:60, 3], 0.1)
    np.testing.assert_allclose(rows[180::30, 3], [0.2, 0.2, 0.6])

    back, back_p = read_av1_h5(path)
    assert list(back) == [2645, 17]
    np.testing.assert_array_equal(back[17], preds[17].astype(np.float32))
    np.testing.assert_allclose(back_p[2645], np.array([3, 1, 1, 1, 2, 2]) / 10)


def test_av1_h5_without_probabilities(tmp_path):
    preds, _ = _av1_inputs(np.random.default_rng(1))
    write_av1_h5(tmp_path / "a.h5", preds)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert f["argoverse_forecasting"].shape == (270, 3)
    assert read_av1_h5(tmp_path / "a.h5")[1] is None


@pytest.mark.parametrize("preds, probs, match", [
    ({1: np.zeros((6, 20, 2))}, None, r"\(K, 30, 2\)"),
    ({1: np.zeros((30, 2))}, None, "shape"),
    ({1: np.full((6, 30, 2), np.nan)}, None, "NaN"),
    ({1: np.zeros((6, 30, 2))}, {2: np.ones(6)}, "missing probabilities"),
    ({1: np.zeros((6, 30, 2))}, {1: np.ones(5)}, r"shape \(6,\)"),
    ({1: np.zeros((6, 30, 2))}, {1: np.zeros(6)}, "normalise"),
    ({"1": np.zeros((6, 30, 2))}, None, "ints"),
    ({}, None, "no predictions"),
])
def test_av1_h5_errors(tmp_path, preds, probs, match):
    with pytest.raises((ValueError, KeyError, TypeError), match=match):
        write_av1_h5(tmp_path / "bad.h5", preds, probs)
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temp file


def test_av1_h5_replaces_atomically(tmp_path):
    path = tmp_path / "a.h5"
    write_av1_h5(path, {1: np.zeros((6, 30, 2))})
    with pytest.raises(ValueError):
        write_av1_h5(path, {1: np.zeros((6, 29, 2))})
    assert read_av1_h5(path)[0][1].shape == (6, 30, 2)  # old file intact
    assert [p.name for p in tmp_path.iterdir()] == ["a.h5"]


def _av2_rows(rng: np.random.Generator):
    p = np.array([4.0, 3, 1, 1, 0.5, 0.5])
    return [("scen-b", "138951", rng.normal(size=(6, 60, 2)) * 50, p),
            ("scen-a", "AV", rng.normal(size=(6, 60, 2)), np.full(6, 1 / 6)),
            ("scen-b", "139344", rng.normal(size=(6, 60, 2)), p * 2)]


def test_av2_parquet_layout(tmp_path):
    rows = _av2_rows(np.random.default_rng(0))
    path = tmp_path / "av2.parquet"
    write_av2_parquet(path, rows)
    assert [p.name for p in tmp_path.iterdir()] == ["av2.parquet"]
    table = pq.read_table(path)
    assert table.column_names == ["scenario_id", "track_id", "probability",
                                  "predicted_trajectory_x", "predicted_trajectory_y"]
    assert [f.type for f in table.schema] == [pa.large_string(), pa.large_string(), pa.float64(),
                                               pa.list_(pa.float64()), pa.list_(pa.float64())]
    assert table.num_rows == 18
    d = table.to_pydict()
    # scenario (first appearance) -> track -> k
    assert d["scenario_id"] == ["scen-b"] * 12 + ["scen-a"] * 6
    assert d["track_id"] == ["138951"] * 6 + ["139344"] * 6 + ["AV"] * 6
    assert all(len(v) == 60 for v in d["predicted_trajectory_x"] + d["predicted_trajectory_y"])
    prob = np.array(d["probability"])
    np.testing.assert_allclose(prob[:6], np.array([4, 3, 1, 1, 0.5, 0.5]) / 10)
    np.testing.assert_allclose(prob[:6], prob[6:12])
    for sl in (slice(0, 6), slice(12, 18)):
        assert np.isclose(prob[sl].sum(), 1.0)
    np.testing.assert_array_equal(np.array(d["predicted_trajectory_x"][6:12]), rows[2][2][..., 0])
    np.testing.assert_array_equal(np.array(d["predicted_trajectory_y"][:6]), rows[0][2][..., 1])


def test_av2_parquet_read_back(tmp_path):
    rows = _av2_rows(np.random.default_rng(2))
    path = tmp_path / "av2.parquet"
    write_av2_parquet(path, rows)
    back = read_av2_parquet(path)
    assert list(back) == ["scen-a", "scen-b"]
    probs, tracks = back["scen-b"]
    assert list(tracks) == ["138951", "139344"]
    # sorted by probability (highest first), stable among ties
    order = [0, 1, 2, 3, 4, 5]
    np.testing.assert_allclose(probs, np.array([4, 3, 1, 1, 0.5, 0.5])[order] / 10)
    np.testing.assert_array_equal(tracks["139344"], rows[2][2][order])
    assert tracks["138951"].shape == (6, 60, 2)


def test_av2_parquet_sorting_by_probability(tmp_path):
    traj = np.arange(6 * 60 * 2, dtype=np.float64).reshape(6, 60, 2)
    p = np.array([0.1, 0.3, 0.05, 0.25, 0.2, 0.1])
    write_av2_parquet(tmp_path / "s.parquet", [("s", "t", traj, p)])
    probs, tracks = read_av2_parquet(tmp_path / "s.parquet")["s"]
    order = [1, 3, 4, 0, 5, 2]
    np.testing.assert_allclose(probs, p[order])
    np.testing.assert_array_equal(tracks["t"], traj[order])


@pytest.mark.parametrize("rows, match", [
    ([("s", "t", np.zeros((6, 30, 2)), np.ones(6))], r"\(K, 60, 2\)"),
    ([("s", "t", np.zeros((6, 60, 2)), np.ones(5))], r"shape \(6,\)"),
    ([("s", "t", np.full((6, 60, 2), np.nan), np.ones(6))], "NaN"),
    ([("s", "t", np.zeros((6, 60, 2)), np.full(6, np.nan))], "finite"),
    ([("s", "t", np.zeros((6, 60, 2)), np.zeros(6))], "normalise"),
    ([("s", 5, np.zeros((6, 60, 2)), np.ones(6))], "str"),
    ([("s", "t", np.zeros((6, 60, 2)), np.ones(6)), ("s", "t", np.zeros((6, 60, 2)), np.ones(6))],
     "twice"),
    ([("s", "a", np.zeros((6, 60, 2)), np.ones(6)),
      ("s", "b", np.zeros((6, 60, 2)), np.arange(1.0, 7))], "shares one vector"),
    ([], "no predictions"),
])
def test_av2_parquet_errors(tmp_path, rows, match):
    with pytest.raises((ValueError, TypeError), match=match):
        write_av2_parquet(tmp_path / "bad.parquet", rows)
    assert list(tmp_path.iterdir()) == []


def test_json_roundtrip(tmp_path):
    traj = np.random.default_rng(0).normal(size=(6, 30, 2))
    write_scenario_json(tmp_path / "s.json", "2645", "MIA", {"00000-1": (traj, np.ones(6))})
    record = json.loads((tmp_path / "s.json").read_text())
    assert set(record) == {"scenario_id", "city", "agents"}
    sid, city, agents = read_scenario_json(tmp_path / "s.json")
    assert (sid, city) == ("2645", "MIA")
    t, p = agents["00000-1"]
    np.testing.assert_allclose(t, traj, atol=1e-4)
    np.testing.assert_allclose(p, np.full(6, 1 / 6), atol=1e-6)


def test_frames_roundtrip_numpy_and_torch():
    theta = 0.7
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]], np.float32)
    origin = np.array([[100.0, -50.0]], np.float32)
    pts = np.random.default_rng(0).normal(size=(3, 6, 30, 2)).astype(np.float32)
    world = to_world(pts, origin, rot[None])
    np.testing.assert_allclose(world[0, 0, 0], pts[0, 0, 0] @ rot.T + origin[0], rtol=1e-6)
    np.testing.assert_allclose(to_scene(world, origin, rot), pts, atol=1e-4)
    tw = to_world(torch.from_numpy(pts), torch.from_numpy(origin), torch.from_numpy(rot))
    assert isinstance(tw, torch.Tensor)
    np.testing.assert_allclose(tw.numpy(), world, rtol=1e-6)
    # batched: scene b with its own frame
    origins = np.stack([origin[0], origin[0] * 2, -origin[0]])
    rots = np.stack([rot, rot.T, np.eye(2, dtype=np.float32)])
    wb = to_world_batched(pts, origins, rots)
    for b in range(3):
        np.testing.assert_allclose(wb[b], to_world(pts[b], origins[b], rots[b]), rtol=1e-6)
    wbt = to_world_batched(torch.from_numpy(pts), torch.from_numpy(origins), torch.from_numpy(rots))
    np.testing.assert_allclose(wbt.numpy(), wb, rtol=1e-6)


def test_av2_parquet_schema_matches_pandas_writer(tmp_path):
    """Same Arrow schema (field names included) as the official pandas-based ``to_parquet``."""
    pd = pytest.importorskip("pandas")
    traj = np.zeros((6, 60, 2))
    write_av2_parquet(tmp_path / "ours.parquet", [("s", "t", traj, np.ones(6))])
    frame = pd.DataFrame([("s", "t", 1 / 6, traj[k, :, 0], traj[k, :, 1]) for k in range(6)],
                         columns=["scenario_id", "track_id", "probability",
                                  "predicted_trajectory_x", "predicted_trajectory_y"])
    frame.to_parquet(tmp_path / "official.parquet")
    ours = pq.read_schema(tmp_path / "ours.parquet")
    official = pq.read_schema(tmp_path / "official.parquet").remove_metadata()
    if official.field("scenario_id").type == pa.string():  # pandas < 3
        pytest.skip("this pandas writes string, not large_string")
    assert ours.equals(official, check_metadata=False)
    assert str(ours) == str(official)


@pytest.mark.parametrize("seq_id", [2**53 + 1, 10**20 - 1, -(2**53) - 1])
def test_av1_h5_refuses_ids_float64_cannot_hold(tmp_path, seq_id):
    """Issue 23 item 9: the h5 stores ids as float64, exact only up to 2^53 (2^53 + 1 would
    become 2^53, 99999999999999999999 would be written as 1e+20)."""
    with pytest.raises(ValueError, match=f"sequence id {seq_id} is beyond 2\\^53"):
        write_av1_h5(tmp_path / "bad.h5", {seq_id: np.zeros((6, 30, 2)), 1: np.zeros((6, 30, 2))})
    assert list(tmp_path.iterdir()) == []


def test_av1_h5_largest_exact_id_round_trips(tmp_path):
    path = tmp_path / "ok.h5"
    write_av1_h5(path, {2**53: np.zeros((6, 30, 2)), 2**53 - 1: np.ones((6, 30, 2))})
    preds, _ = read_av1_h5(path)
    assert sorted(preds) == [2**53 - 1, 2**53]
