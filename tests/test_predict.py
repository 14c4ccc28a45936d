"""Predictions: leaderboard files through the CLI, raw-scenario forecasts, plots."""
from __future__ import annotations

import json
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pandas as pd
import pytest
from matplotlib.image import imread

from proin_pyg.cli import main
from proin_pyg.io import read_av1_h5
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

from conftest import DEMO_ARGS

REPO = Path(__file__).resolve().parents[1]
AV1_NET = dict(hist_steps=20, future_steps=30, hidden=16, lane_attr_dim=4, dilations=[1, 2, 4])
AV2_NET = dict(hist_steps=50, future_steps=60, hidden=16, lane_attr_dim=34, num_agent_types=10,
               dilations=[1, 2, 4, 8], m2a_layers=2)


def checkpoint(tmp_path: Path, net: dict, name: str) -> Path:
    """An untrained network saved as a checkpoint (what matters here is the plumbing)."""
    pl.seed_everything(0)
    module = ProInModule(ProIn(**net))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, max_epochs=0,
                         enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    path = tmp_path / name
    trainer.save_checkpoint(path)
    return path


def test_predict_writes_the_av1_leaderboard_h5(generated_root: Path, cli_ckpt: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "sub" / "av1.h5"
    main(["predict", "-c", str(REPO / "conf" / "demo.yaml"), "--ckpt_path", str(cli_ckpt),
          "--data.init_args.root", str(generated_root), *DEMO_ARGS,
          "--trainer.callbacks+=proin_pyg.io.prediction_writer.SubmissionWriter",
          "--trainer.callbacks.format=av1", f"--trainer.callbacks.output={out}"])
    preds, probs = read_av1_h5(out)
    stems = sorted(int(p.stem) for p in (generated_root / "test_obs" / "data").glob("*.csv"))
    assert sorted(preds) == stems and len(stems) == 4
    for seq, traj in preds.items():
        assert traj.shape == (6, 30, 2) and np.isclose(probs[seq].sum(), 1.0)
        # forecasts are in the city frame: they start near the focal agent's last observed position
        raw = pd.read_csv(generated_root / "test_obs" / "data" / f"{seq}.csv")
        last = raw[raw.OBJECT_TYPE == "AGENT"].sort_values("TIMESTAMP")[["X", "Y"]].to_numpy()[-1]
        assert np.linalg.norm(traj[:, 0] - last, axis=-1).max() < 50.0


def test_forecast_raw_av1_csv_and_av2_folder(shared_data: Path, tmp_path: Path) -> None:
    av1_ckpt = checkpoint(tmp_path, AV1_NET, "av1.ckpt")
    csv = shared_data / "argoverse1" / "forecasting_sample" / "data" / "2645.csv"
    main(["forecast", "--ckpt", str(av1_ckpt), "--scenario", str(csv), "--map-dir",
          str(shared_data / "argoverse1" / "map_files"), "--out", str(tmp_path / "2645.json"),
          "--plot", str(tmp_path / "2645.png")])
    record = json.loads((tmp_path / "2645.json").read_text())
    assert record["scenario_id"] == "2645"
    agent = record["agents"][0]
    traj, prob = np.asarray(agent["trajectories"]), np.asarray(agent["probabilities"])
    assert traj.shape == (6, 30, 2) and np.isclose(prob.sum(), 1.0, atol=1e-3)
    raw = pd.read_csv(csv)
    focal = raw[raw.OBJECT_TYPE == "AGENT"].sort_values("TIMESTAMP")
    assert agent["track_id"] == focal.TRACK_ID.iloc[0]
    assert np.linalg.norm(traj[:, 0] - focal[["X", "Y"]].to_numpy()[19], axis=-1).max() < 50.0
    assert imread(tmp_path / "2645.png").shape[1] == 800  # the scene plot's width (legend below)

    av2_ckpt = checkpoint(tmp_path, AV2_NET, "av2.ckpt")
    folder = next((shared_data / "argoverse2" / "test").iterdir())
    main(["forecast", "--ckpt", str(av2_ckpt), "--scenario", str(folder), "--out", str(tmp_path / "av2.json")])
    record = json.loads((tmp_path / "av2.json").read_text())
    assert record["scenario_id"] == folder.name
    assert np.asarray(record["agents"][0]["trajectories"]).shape == (6, 60, 2)


@pytest.mark.slow
def test_plot_command_writes_scene_and_attention_pngs(generated_root: Path, cli_ckpt: Path,
                                                     tmp_path: Path) -> None:
    main(["plot", "--ckpt", str(cli_ckpt), "--dataset", "av1", "--root", str(generated_root), "--split", "val",
          "--num", "2", "--out", str(tmp_path / "plots")])
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert len(pngs) == 4 and sum(p.endswith("_attention.png") for p in pngs) == 2
    assert all(imread(tmp_path / "plots" / p).size > 0 for p in pngs)


@pytest.mark.slow
def test_predict_writes_the_av2_challenge_parquet(shared_data: Path, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    import pyarrow.parquet as pq

    root = tmp_path / "av2"
    for split in ("train", "val", "test"):
        shutil.copytree(shared_data / "argoverse2" / split, root / split)
    monkeypatch.chdir(tmp_path)
    common = ["--data.init_args.root", str(root), "--data.init_args.num_workers", "0",
              "--data.init_args.process_workers", "0", "--data.init_args.batch_size", "4",
              "--model.init_args.model.init_args.hidden", "16", "--trainer.enable_progress_bar", "false",
              "--trainer.accelerator", "cpu", "--trainer.devices", "1"]
    main(["fit", "-c", str(REPO / "conf" / "av2.yaml"), *common, "--trainer.max_epochs", "1",
          "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1"])
    ckpt = next(iter(sorted(Path(tmp_path / "runs" / "av2").rglob("last.ckpt"))))
    out = tmp_path / "runs" / "av2" / "submission" / "proin_av2.parquet"
    main(["predict", "-c", str(REPO / "conf" / "av2.yaml"), *common, "--ckpt_path", str(ckpt)])
    table = pq.read_table(out)
    assert table.column_names == ["scenario_id", "track_id", "probability", "predicted_trajectory_x",
                                  "predicted_trajectory_y"]
    frame = table.to_pandas()
    test_ids = sorted(p.name for p in (root / "test").iterdir())
    assert sorted(frame.scenario_id.unique()) == test_ids and len(frame) == 6 * len(test_ids)
    raw = pq.read_table(next((root / "test" / test_ids[0]).glob("scenario_*.parquet"))).to_pandas()
    assert set(frame.track_id) == {raw.focal_track_id.iloc[0]}
    assert np.isclose(frame.probability.sum(), len(test_ids))
    assert all(len(x) == 60 and len(y) == 60 for x, y in zip(frame.predicted_trajectory_x,
                                                              frame.predicted_trajectory_y))
