"""A scene whose forecast is not finite is reported by id and gets a constant-velocity forecast;
``predict`` and ``proin forecast`` go on and write every scenario."""
from __future__ import annotations

import json
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch
from torch import nn

from proin_pyg.baselines import ConstantVelocity
from proin_pyg.checks import scenario_names
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.io import read_av1_h5
from proin_pyg.io.frames import to_world_batched
from proin_pyg.io.prediction_writer import SubmissionWriter
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn
from proin_pyg.nn.proin import ProInOutput


class NanForOneScene(nn.Module):
    """Six offset constant-velocity modes; NaN for every agent of scenario ``bad_id``."""

    num_modes = 6

    def __init__(self, bad_id: str) -> None:
        super().__init__()
        self.bad_id = bad_id
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, data) -> ProInOutput:
        cv = ConstantVelocity(future_steps=30)(data).traj  # [1, N, 1, F, 2]
        traj = cv + self.scale * torch.arange(6.0).view(1, 1, 6, 1, 1)
        names = scenario_names(data)
        if self.bad_id in names:
            traj = torch.where((data["agent"].batch == names.index(self.bad_id)).view(1, -1, 1, 1, 1),
                               float("nan"), traj)
        logits = torch.zeros(traj.shape[:3])
        return ProInOutput(traj=traj, logits=logits, prob=logits.softmax(-1))


def predict_data(root: Path) -> GeneratedDataModule:
    return GeneratedDataModule(format="av1", root=str(root), num_scenes=40, seed=3, batch_size=4,
                               num_workers=0, test_split="val", predict_split="test_obs")


def test_predict_writes_every_scenario_with_a_fallback_for_the_non_finite_one(
        generated_root: Path, tmp_path: Path, capsys) -> None:
    stems = sorted(int(p.stem) for p in (generated_root / "test_obs" / "data").glob("*.csv"))
    bad = str(stems[1])
    out = tmp_path / "sub" / "av1.h5"
    module = ProInModule(NanForOneScene(bad))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False,
                         enable_model_summary=False, callbacks=[SubmissionWriter("av1", str(out))])
    trainer.predict(module, datamodule=predict_data(generated_root), return_predictions=False)
    err = capsys.readouterr().err
    assert f"1 of 4 scenarios had a non-finite forecast and got a constant-velocity forecast instead: {bad}" in err
    preds, probs = read_av1_h5(out)
    assert sorted(preds) == stems
    # the replaced scene: all modes = its focal agent's constant-velocity forecast, probability 1/6
    data = predict_data(generated_root)
    data.setup("predict")
    scene = next(s for s in (data.dataset("predict")[i] for i in range(4)) if s.scenario_id == bad)
    focal = scene["agent"].is_focal
    cv = ConstantVelocity(future_steps=30)(scene).traj[0, focal, 0]  # [1, F, 2] scene frame
    world = to_world_batched(cv[:, None].double(), scene.origin.double(), scene.rotation.double())[0, 0]
    assert np.allclose(preds[int(bad)], world.numpy()[None].repeat(6, 0), atol=1e-6)
    assert np.allclose(probs[int(bad)], 1 / 6)
    good = str(stems[0])
    assert not np.allclose(preds[int(good)][0], preds[int(good)][5])  # the network's own modes


def checkpoint_with_nan_weights(tmp_path: Path) -> Path:
    net = dict(hist_steps=20, future_steps=30, hidden=16, lane_attr_dim=4, dilations=[1, 2, 4])
    pl.seed_everything(0)
    module = ProInModule(ProIn(**net))
    with torch.no_grad():
        for p in module.model.parameters():
            p.fill_(float("nan"))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, max_epochs=0,
                         enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    path = tmp_path / "nan.ckpt"
    trainer.save_checkpoint(path)
    return path


def test_forecast_reports_a_non_finite_forecast_and_writes_the_fallback(av1_root: Path, tmp_path: Path,
                                                                      capsys) -> None:
    from proin_pyg.forecast import main_forecast

    csvs = [av1_root / "forecasting_sample" / "data" / f"{n}.csv" for n in ("3700", "3861")]
    main_forecast(["--ckpt", str(checkpoint_with_nan_weights(tmp_path)), "--scenario", *map(str, csvs),
                   "--map-dir", str(av1_root / "map_files"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    for name in ("3700", "3861"):
        assert f"{name}: the network's forecast is not finite; using a constant-velocity forecast" in err
        record = json.loads((tmp_path / "out" / f"{name}.json").read_text())
        traj = np.asarray(record["agents"][0]["trajectories"])
        assert traj.shape == (6, 30, 2) and np.isfinite(traj).all()
        assert np.allclose(record["agents"][0]["probabilities"], 1 / 6, atol=1e-6)


def test_writer_leaves_out_a_forecast_that_stays_non_finite_and_says_so(tmp_path: Path, capsys) -> None:
    from proin_pyg.io.prediction_writer import _report_fallbacks

    good = np.zeros((6, 30, 2)), np.full(6, 1 / 6)
    nan = np.full((6, 30, 2), np.nan), np.full(6, 1 / 6)
    kept = _report_fallbacks([("1", "PIT", "a", *good, False), ("2", "PIT", "b", *nan, True),
                              ("3", "PIT", "c", *good, True)])
    SubmissionWriter("av1", str(tmp_path / "s.h5"))._write(kept)
    err = capsys.readouterr().err
    assert "2 of 3 scenarios had a non-finite forecast and got a constant-velocity forecast instead: 2, 3" in err
    assert "1 of 3 scenarios are LEFT OUT of the file" in err and err.rstrip().endswith(": 2")
    assert sorted(read_av1_h5(tmp_path / "s.h5")[0]) == [1, 3]
