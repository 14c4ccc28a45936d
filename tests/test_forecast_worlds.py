"""``proin forecast`` with a multi-agent checkpoint (issue 24, item 4): every scored agent's worlds
of each raw AV2 scenario, K worlds with one probability each shared by all the scenario's scored
tracks, in the multi-agent submission's layout; a single-agent checkpoint still writes the focal
agent alone. Checked against the scenario files themselves (pyarrow: the tracks with
``object_category`` >= 2) and against ``predict_step`` of the module on the processed val split."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torch_geometric.loader import DataLoader

from test_submission_worlds import read_rows

from proin_pyg.data import ScenarioDataModule
from proin_pyg.forecast import main_forecast
from proin_pyg.losses import WorldLoss
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

AV2_NET = dict(hist_steps=50, future_steps=60, hidden=16, lane_attr_dim=34, num_agent_types=10,
               dilations=(1, 2, 4, 8))


def scenario_tracks(folder: Path) -> tuple[str, set[str]]:
    """(focal track id, scored track ids: object_category >= 2) of a raw AV2 scenario folder."""
    table = pq.read_table(next(folder.glob("scenario_*.parquet")),
                          columns=["track_id", "object_category", "focal_track_id"]).to_pydict()
    scored = {t for t, c in zip(table["track_id"], table["object_category"]) if c >= 2}
    return str(table["focal_track_id"][0]), scored


def data(av2_root: Path, tmp_path: Path, keep_scored: bool) -> ScenarioDataModule:
    dm = ScenarioDataModule(dataset_class="Argoverse2Dataset", root=str(av2_root), batch_size=4,
                            dilations=[1, 2, 4, 8], processed_root=str(tmp_path / "processed"),
                            flip_p=0.0, mask_p=0.0, process_workers=0,
                            dataset_kwargs={"keep_scored": True} if keep_scored else {})
    dm.setup("fit")
    return dm


def trained_checkpoint(dm: ScenarioDataModule, path: Path, joint: bool, steps: int = 3) -> Path:
    """A few Adam steps of a tiny AV2 network (joint decoder + world loss, or the single-agent
    one) on the real train samples, saved as Lightning saves it."""
    pl.seed_everything(0)
    net = ProIn(**AV2_NET, joint_worlds=joint)
    module = ProInModule(net, loss=WorldLoss(), multi_agent=True) if joint else ProInModule(net)
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)
    batch = next(iter(DataLoader(dm.dataset("train"), batch_size=8)))
    for _ in range(steps):
        opt.zero_grad()
        module.training_step(batch, 0).backward()
        opt.step()
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, max_epochs=0,
                         enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return path


def predicted(ckpt: Path, dm: ScenarioDataModule) -> dict[str, dict]:
    """``predict_step`` of the checkpoint's module on the processed val scenes, one scene a batch:
    {scenario_id: entry} (track ids, city-frame traj, probabilities)."""
    module = ProInModule.load(ckpt)
    out = {}
    with torch.inference_mode():
        for batch in DataLoader(dm.dataset("val"), batch_size=1):
            entry = module.predict_step(batch, 0)
            out[entry["scenario_id"][0]] = {k: v[0] for k, v in entry.items() if k != "worlds"}
    return out


def forecast_files(av2_root: Path, tmp_path: Path, joint: bool, outs: tuple[str, ...]
                   ) -> tuple[list[Path], dict[str, dict]]:
    """Train a tiny checkpoint (:func:`trained_checkpoint`), run ``proin forecast`` on the raw val
    scenario folders once per ``--out`` in ``outs`` (under ``tmp_path``); returns the folders and
    :func:`predicted` of the checkpoint."""
    dm = data(av2_root, tmp_path, keep_scored=joint)
    ckpt = trained_checkpoint(dm, tmp_path / "model.ckpt", joint=joint)
    folders = sorted(p for p in (av2_root / "val").iterdir() if p.is_dir())
    for out in outs:
        assert main_forecast(["--ckpt", str(ckpt), "--scenario", *map(str, folders),
                              "--out", str(tmp_path / out)]) == 0
    return folders, predicted(ckpt, dm)


@pytest.mark.slow
def test_forecast_with_a_joint_checkpoint_writes_every_scored_agents_worlds(av2_root: Path, tmp_path: Path,
                                                                            capsys) -> None:
    folders, expected = forecast_files(av2_root, tmp_path, True, ("worlds.parquet", "json"))
    assert f"wrote {len(folders)} scenarios to {tmp_path / 'worlds.parquet'}" in capsys.readouterr().out
    rows = read_rows(tmp_path / "worlds.parquet")
    assert sorted(rows) == sorted(f.name for f in folders) == sorted(expected)
    several = 0
    for folder in folders:
        sid = folder.name
        _, scored = scenario_tracks(folder)
        tracks = rows[sid]
        assert set(tracks) == scored, sid  # every scored track, and only they
        several += len(scored) > 1
        probs = np.stack([p for p, _ in tracks.values()])  # [A, K], the file's row order
        assert probs.shape[1] == 6  # K worlds
        assert np.array_equal(probs, np.broadcast_to(probs[0], probs.shape))  # world k shared by all tracks
        assert abs(probs[0].sum() - 1.0) < 1e-12 and np.all(np.diff(probs[0]) < 0)  # ranked, ties apart
        # the worlds are predict_step's: its world probabilities, ranked (stable), every scored track
        want = expected[sid]
        order = np.argsort(-want["prob"].numpy(), kind="stable")
        # float32 rounding: the forecast batches the scenes its own way (and 2 threads sum in other orders)
        np.testing.assert_allclose(probs[0], want["prob"].numpy()[order], atol=1e-6)
        assert set(want["track_id"]) == scored
        for track, traj in zip(want["track_id"], want["traj"].numpy()):
            np.testing.assert_allclose(tracks[track][1], traj[order], atol=1e-3)  # metres, city frame
        # the JSON of the scenario: the same tracks and worlds, in index order
        record = json.loads((tmp_path / "json" / f"{sid}.json").read_text())
        agents = {a["track_id"]: a for a in record["agents"]}
        assert set(agents) == scored
        for track, traj in zip(want["track_id"], want["traj"].numpy()):
            np.testing.assert_allclose(agents[track]["probabilities"], want["prob"].numpy(), atol=1e-6)
            np.testing.assert_allclose(agents[track]["trajectories"], traj, atol=1e-3)
    assert several >= 3  # scenes with several scored agents (real val: 1 to 10 each)
    png = tmp_path / "worlds.png"  # --plot draws the worlds
    assert main_forecast(["--ckpt", str(tmp_path / "model.ckpt"), "--scenario", str(folders[0]),
                          "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_forecast_with_a_single_agent_checkpoint_writes_the_focal_agent_alone(av2_root: Path,
                                                                              tmp_path: Path) -> None:
    folders, expected = forecast_files(av2_root, tmp_path, False, ("json", "focal.parquet"))
    rows = read_rows(tmp_path / "focal.parquet")
    for folder in folders:
        sid = folder.name
        focal, _ = scenario_tracks(folder)
        want = expected[sid]
        assert want["track_id"] == focal
        record = json.loads((tmp_path / "json" / f"{sid}.json").read_text())
        assert [a["track_id"] for a in record["agents"]] == [focal]  # the focal agent alone, as before
        np.testing.assert_allclose(record["agents"][0]["trajectories"], want["traj"].numpy(), atol=1e-3)
        np.testing.assert_allclose(record["agents"][0]["probabilities"], want["prob"].numpy(), atol=1e-6)
        assert list(rows[sid]) == [focal]
        prob, traj = rows[sid][focal]
        np.testing.assert_allclose(prob, want["prob"].numpy(), atol=1e-6)  # float32 sums to 1 within that
        np.testing.assert_allclose(traj, want["traj"].numpy(), atol=1e-3)  # k by k, unranked


def test_a_parquet_out_that_is_a_scenario_file_is_refused_before_loading(av2_root: Path, tmp_path: Path,
                                                                         capsys) -> None:
    folders = []
    for name in sorted(p.name for p in (av2_root / "val").iterdir())[:2]:  # copies: nothing shared at risk
        folders.append(tmp_path / name)
        shutil.copytree(av2_root / "val" / name, folders[-1])
    target = next(folders[1].glob("scenario_*.parquet"))
    before = target.read_bytes()
    with pytest.raises(SystemExit):
        main_forecast(["--ckpt", str(tmp_path / "missing.ckpt"), "--scenario", *map(str, folders),
                       "--out", str(target)])
    err = capsys.readouterr().err
    assert f"--out {target} is a file of the input scenario" in err and "overwrite that input" in err
    assert target.read_bytes() == before
