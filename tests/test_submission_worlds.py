"""The AV2 multi-agent submission (issue 24, item 4): every scored track of a scenario, one
probability per world shared by its tracks, and worlds that stay aligned across tracks when av2's
``ChallengeSubmission.from_parquet`` (an unstable sort of all rows by probability) reads them.

The layout is checked with pyarrow (always) and with the official av2 reader in a subprocess
(``/tmp/av2venv``, the venv of ``tests/fixtures/make_world_metrics_fixture.py``; skipped without it).
"""
from __future__ import annotations

import json
import os
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from proin_pyg.io.av2_parquet import WORLD_TIE_EPSILON, rank_worlds, write_av2_parquet

REPO = Path(__file__).resolve().parents[1]
AV2_PYTHON = Path("/tmp/av2venv/bin/python")
READER = REPO / "tests" / "av2_read_worlds.py"
needs_av2 = pytest.mark.skipif(not AV2_PYTHON.is_file(), reason="no av2 venv at /tmp/av2venv (av2 is "
                               "not a dependency; see tests/fixtures/make_world_metrics_fixture.py)")


def read_with_av2(submission: Path, out: Path, split_dir: Path | None = None) -> dict:
    """``tests/av2_read_worlds.py`` run by av2's Python: what av2 reads back (and scores)."""
    args = [str(AV2_PYTHON), str(READER), str(submission), str(out)]
    args += [str(split_dir)] if split_dir else []
    subprocess.run(args, check=True, timeout=300)
    return json.loads(out.read_text())


def read_rows(path: Path) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """The file as written, with pyarrow: {scenario: {track: (prob [K], traj [K, 60, 2])}} in row order."""
    table = pq.read_table(path).to_pydict()
    out: dict[str, dict[str, tuple[list, list]]] = defaultdict(dict)
    for sid, tid, p, x, y in zip(table["scenario_id"], table["track_id"], table["probability"],
                                 table["predicted_trajectory_x"], table["predicted_trajectory_y"]):
        probs, trajs = out[sid].setdefault(tid, ([], []))
        probs.append(p)
        trajs.append(np.stack([x, y], axis=-1))
    return {s: {t: (np.asarray(p), np.asarray(xy)) for t, (p, xy) in tracks.items()}
            for s, tracks in out.items()}


def test_rank_worlds_orders_by_probability_and_separates_exact_ties() -> None:
    eps = WORLD_TIE_EPSILON
    order, p = rank_worlds(np.array([0.25, 0.25, 0.5]))
    assert order.tolist() == [2, 0, 1]  # stable: of the tied 0 and 1, 0 first
    # by hand: (0.5 + 2ε, 0.25 + ε, 0.25) / (1 + 3ε)
    want = np.array([0.5 + 2 * eps, 0.25 + eps, 0.25]) / (1 + 3 * eps)
    np.testing.assert_allclose(p, want, rtol=0, atol=1e-16)
    assert p[0] > p[1] > p[2] and abs(p.sum() - 1.0) < 1e-15
    # six equal worlds: index order, strictly decreasing, each within K ε of 1/6
    order, p = rank_worlds(np.full(6, 1 / 6))
    assert order.tolist() == list(range(6)) and np.all(np.diff(p) < 0)
    assert np.abs(p - 1 / 6).max() < 6 * eps and abs(p.sum() - 1.0) < 1e-15
    # zeros tied at the bottom stay >= 0
    order, p = rank_worlds(np.array([0.0, 0.7, 0.0, 0.3]))
    assert order.tolist() == [1, 3, 0, 2] and p.min() >= 0.0 and np.all(np.diff(p) < 0)
    # without an exact tie the values are kept, only reordered
    order, p = rank_worlds(np.array([0.1, 0.6, 0.3]))
    assert order.tolist() == [1, 2, 0] and p.tolist() == [0.6, 0.3, 0.1]


def test_world_forecasts_of_a_batch_in_the_city_frame() -> None:
    """Two scenes by hand: every scored agent's worlds, the scored agents' mean probability per
    world, the city frame, and constant velocity for a scene whose worlds are not finite."""
    from torch_geometric.data import Batch, HeteroData

    from proin_pyg.forecasts_worlds import world_forecasts

    scenes = []
    for sid, n, scored, angle in (("a", 3, [True, False, True], np.pi / 2), ("b", 2, [True, False], 0.0)):
        d = HeteroData()
        d["agent"].pos = torch.zeros(n, 2)
        x = torch.zeros(n, 4, 3)
        x[:, -1] = torch.tensor([1.0, 0.5, 1.0])  # last displacement (1, 0.5) m, valid
        d["agent"].x = x
        d["agent"].is_focal = torch.tensor([True] + [False] * (n - 1))
        d["agent"].is_scored = torch.tensor(scored)
        d["agent"].track_id = [f"{sid}{i}" for i in range(n)]
        c, s = np.cos(angle), np.sin(angle)
        d.origin = torch.tensor([[10.0, 20.0]])
        d.rotation = torch.tensor([[[c, -s], [s, c]]], dtype=torch.float32)
        d.scenario_id, d.city = sid, "austin"
        scenes.append(d)
    batch = Batch.from_data_list(scenes)
    traj = torch.arange(5 * 2 * 3 * 2, dtype=torch.float32).reshape(5, 2, 3, 2)  # N=5, K=2, F=3
    prob = torch.tensor([[0.2, 0.8], [0.5, 0.5], [0.4, 0.6], [0.9, 0.1], [0.3, 0.7]])
    traj[3, 1, 2, 0] = float("nan")  # scene b's only scored agent
    out = world_forecasts(batch, traj, prob)
    assert out["worlds"] is True and out["scenario_id"] == ["a", "b"] and out["city"] == ["austin"] * 2
    assert out["track_id"] == [["a0", "a2"], ["b0"]] and out["fallback"] == [False, True]
    np.testing.assert_allclose(out["prob"].numpy(), [[0.3, 0.7], [0.5, 0.5]], atol=1e-7)
    # scene a, rotated by 90 degrees: (x, y) -> (10 - y, 20 + x)
    a = traj[[0, 2]].double().numpy()
    np.testing.assert_allclose(out["traj"][0].numpy(), np.stack([10 - a[..., 1], 20 + a[..., 0]], -1))
    # scene b: constant velocity (1, 0.5) m per step from (0, 0) in both worlds, + origin
    cv = np.array([[10 + 1.0 * t, 20 + 0.5 * t] for t in (1, 2, 3)])
    np.testing.assert_allclose(out["traj"][1].numpy(), np.broadcast_to(cv, (1, 2, 3, 2)))


def tied_scenarios(num_tracks: int = 7, k: int = 6) -> tuple[list, dict[str, np.ndarray]]:
    """Rows of two scenarios whose worlds tie in probability; every point of world j of every track
    has x = j (so a world read back under the wrong index shows), y = the track number."""
    prob = {"s_tied": np.full(k, 1 / k), "s_half": np.array([0.1, 0.2, 0.2, 0.2, 0.2, 0.1])}
    rows = []
    for sid, p in prob.items():
        for a in range(num_tracks):
            traj = np.zeros((k, 60, 2))
            traj[..., 0] = np.arange(k)[:, None]
            traj[..., 1] = a
            rows.append((sid, f"track{a}", traj, p))
    return rows, prob


def test_multi_agent_layout_with_pyarrow(tmp_path: Path) -> None:
    rows, prob = tied_scenarios()
    path = tmp_path / "multi.parquet"
    write_av2_parquet(path, rows, worlds=True)
    assert pq.read_schema(path).names == ["scenario_id", "track_id", "probability",
                                          "predicted_trajectory_x", "predicted_trajectory_y"]
    got = read_rows(path)
    assert sorted(got) == ["s_half", "s_tied"]
    for sid, tracks in got.items():
        assert sorted(tracks) == [f"track{a}" for a in range(7)]
        vectors = [p for p, _ in tracks.values()]
        assert all(np.array_equal(v, vectors[0]) for v in vectors)  # one vector per scenario
        p = vectors[0]
        assert abs(p.sum() - 1.0) < 1e-12 and np.all(np.diff(p) < 0)  # ranked, no tie left
        # the worlds in descending probability, ties in index order: s_half 1, 2, 3, 4, 0, 5
        want = [0, 1, 2, 3, 4, 5] if sid == "s_tied" else [1, 2, 3, 4, 0, 5]
        for _, traj in tracks.values():
            assert traj[:, 0, 0].tolist() == want  # the same world order for every track
        assert np.abs(p - prob[sid][want]).max() < 6 * WORLD_TIE_EPSILON
    # the single-agent layout is unchanged: rows k by k, probabilities as given
    write_av2_parquet(tmp_path / "single.parquet", rows[:1])
    p, traj = read_rows(tmp_path / "single.parquet")["s_tied"]["track0"]
    assert len(set(p.tolist())) == 1 and abs(p[0] - 1 / 6) < 1e-15  # the tie is kept
    assert traj[:, 0, 0].tolist() == list(range(6))


def test_multi_agent_layout_survives_an_unstable_sort_by_probability(tmp_path: Path) -> None:
    """av2's reader without av2: pandas' ``sort_values`` as ``from_parquet`` calls it, then the
    rows of each track in that order. Every track must read back the same worlds."""
    pd = pytest.importorskip("pandas")
    rows, _ = tied_scenarios(num_tracks=12)
    path = tmp_path / "multi.parquet"
    write_av2_parquet(path, rows, worlds=True)
    df = pd.read_parquet(path).sort_values(by="probability", ascending=False)
    # (measured, pandas 3.1: written k by k without ranking, 10 and 11 of these 12 tracks read
    # their worlds back in orders of their own)
    for _, scenario in df.groupby("scenario_id"):
        worlds = {tid: [xs[0] for xs in track["predicted_trajectory_x"]]
                  for tid, track in scenario.groupby("track_id")}
        assert len(set(map(tuple, worlds.values()))) == 1, worlds


@needs_av2
def test_av2_reader_reads_back_aligned_worlds(tmp_path: Path) -> None:
    rows, prob = tied_scenarios(num_tracks=12)
    path = tmp_path / "multi.parquet"
    write_av2_parquet(path, rows, worlds=True)
    back = read_with_av2(path, tmp_path / "back.json")["scenarios"]
    assert sorted(back) == ["s_half", "s_tied"]
    for sid, entry in back.items():
        p = np.asarray(entry["prob"])
        assert abs(p.sum() - 1.0) < 1e-12 and len(entry["tracks"]) == 12
        want = [0, 1, 2, 3, 4, 5] if sid == "s_tied" else [1, 2, 3, 4, 0, 5]
        for tid, traj in entry["tracks"].items():
            traj = np.asarray(traj)
            assert traj[:, 0, 0].tolist() == want, (sid, tid)
            assert np.all(traj[..., 1] == int(tid.removeprefix("track")))


# ---------------------------------------------------------------- end to end on real AV2 val scenes
def scored_tracks(split_dir: Path) -> dict[str, list[str]]:
    """{scenario_id: sorted scored track ids (object_category >= 2)} of the raw scenario files."""
    out = {}
    for folder in sorted(split_dir.iterdir()):
        table = pq.read_table(folder / f"scenario_{folder.name}.parquet",
                              columns=["track_id", "object_category"]).to_pydict()
        out[folder.name] = sorted({t for t, c in zip(table["track_id"], table["object_category"]) if c >= 2})
    return out


@pytest.fixture(scope="module")
def multi_run(av2_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small joint model fitted for 2 batches with the overlay, then ``test`` and ``predict``
    (``predict_split val``) with it: the metrics and the submission of the same checkpoint."""
    from proin_pyg.cli import main

    work = tmp_path_factory.mktemp("multi_submission")
    configs = ["-c", str(REPO / "conf" / "av2.yaml"), "-c", str(REPO / "conf" / "av2_multi.yaml")]
    data = ["--data.init_args.root", str(av2_root),
            "--data.init_args.processed_root", str(work / "processed"),
            "--data.init_args.num_workers", "0", "--data.init_args.process_workers", "0",
            "--data.init_args.batch_size", "4", "--trainer.enable_progress_bar", "false"]
    here = Path.cwd()
    try:
        os.chdir(work)
        main(["fit", *configs, *data, "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2",
              "--trainer.limit_val_batches", "1", "--model.init_args.model.init_args.hidden", "8"])
        ckpt = work / "runs" / "av2_multi" / "logs" / "version_0" / "checkpoints" / "last.ckpt"
        main(["test", *configs, *data, "--ckpt_path", str(ckpt), "--model.init_args.metrics_dir",
              str(work / "test"), "--model.init_args.test_plots", "0"])
        main(["predict", *configs, *data, "--ckpt_path", str(ckpt), "--data.init_args.predict_split", "val"])
    finally:
        os.chdir(here)
    return {"metrics": work / "test" / "test_metrics.json",
            "submission": work / "runs" / "av2_multi" / "submission" / "proin_av2_multi.parquet",
            "val": av2_root / "val", "work": work}


@pytest.mark.slow
def test_predict_writes_every_scored_track_with_shared_world_probabilities(multi_run: dict) -> None:
    got = read_rows(multi_run["submission"])
    want = scored_tracks(multi_run["val"])
    assert sorted(got) == sorted(want)  # the 6 val scenarios
    assert {s: sorted(t) for s, t in got.items()} == want  # every scored track, nothing else
    assert max(len(t) for t in want.values()) > 1  # scenes with several scored agents
    for tracks in got.values():
        vectors = [p for p, _ in tracks.values()]
        assert all(len(v) == 6 and np.array_equal(v, vectors[0]) for v in vectors)
        assert abs(vectors[0].sum() - 1.0) < 1e-9 and np.all(np.diff(vectors[0]) < 0)


@needs_av2
@pytest.mark.slow
def test_av2_reads_the_submission_back_and_scores_what_test_reported(multi_run: dict) -> None:
    """av2's reader accepts the file, keeps every scored track, and av2's ``compute_world_*`` on
    what it read equal the ``test_*`` world metrics of the same checkpoint."""
    back = read_with_av2(multi_run["submission"], multi_run["work"] / "av2.json", multi_run["val"])
    written = read_rows(multi_run["submission"])
    assert sorted(back["scenarios"]) == sorted(written)
    for sid, entry in back["scenarios"].items():
        assert sorted(entry["tracks"]) == back["scored"][sid]
        assert abs(sum(entry["prob"]) - 1.0) < 1e-9
        for tid, traj in entry["tracks"].items():  # the worlds as written, in the written order
            np.testing.assert_array_equal(np.asarray(traj), written[sid][tid][1])
    reported = json.loads(multi_run["metrics"].read_text())
    for name, value in back["metrics"].items():
        # the project scores in the scene frame (float32 futures), av2 in the city frame
        assert reported[name] == pytest.approx(value, abs=1e-4), name
