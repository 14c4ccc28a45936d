"""Issue 23 item 5: a model whose forecasts are NaN or inf never reports a score.

Non-finite forecasts are misses and missing values (counted) in every distance metric, in the
per-branch statistics and in the per-scenario CSV; a split where every forecast is non-finite fails
``test`` naming the checkpoint, and writes no metrics."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from conftest import DEMO_ARGS, REPO
from proin_pyg import report
from proin_pyg.cli import main
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn
from test_reliability import _dm, _trainer
from test_training import SMALL


class Poisoned(ProInModule):
    """Every second scene of a batch (its even positions) gets NaN forecasts."""

    def predict_modes(self, batch):
        traj, prob = super().predict_modes(batch)
        bad = batch["agent"].batch % 2 == 0
        return torch.where(bad[:, None, None, None], torch.full_like(traj, float("nan")), traj), prob


def _csv(folder: Path) -> list[dict[str, str]]:
    with open(folder / report.CSV_NAME) as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
def test_nan_forecasts_are_misses_not_hits(generated_root: Path, tmp_path: Path) -> None:
    dm = _dm(generated_root, test_split="val")
    torch.manual_seed(0)
    clean = ProInModule(ProIn(**SMALL), metrics_dir=str(tmp_path / "clean"), test_plots=0)
    poisoned = Poisoned(ProIn(**SMALL), metrics_dir=str(tmp_path / "poisoned"), test_plots=0)
    poisoned.load_state_dict(clean.state_dict())
    _trainer(tmp_path).test(clean, datamodule=dm)
    _trainer(tmp_path).test(poisoned, datamodule=dm)

    want = {r["scenario_id"]: r for r in _csv(tmp_path / "clean")}
    rows = _csv(tmp_path / "poisoned")
    bad = [r["scenario_id"] for i, r in enumerate(rows) if i % 2 == 0]  # batch size 4: even rows
    assert [r["scenario_id"] for r in rows if r["non_finite"] == "1"] == bad
    good = [sid for sid in want if sid not in bad]
    assert bad and good
    for r in rows:  # marked rows: a miss, and no distance at all
        if r["scenario_id"] in bad:
            assert r["miss_6"] == r["miss_1"] == "1" and r["minFDE_6"] == r["minADE_1"] == ""

    metrics = json.loads((tmp_path / "poisoned" / "test_metrics.json").read_text())
    n = len(want)
    assert metrics["focal_agents_non_finite_forecast"] == len(bad)
    for k in (6, 1):
        misses = sum(int(want[sid][f"miss_{k}"]) for sid in good) + len(bad)
        assert metrics[f"test_MR_{k}"] == pytest.approx(misses / n)
        for name in ("minADE", "minFDE", "brier_minFDE"):
            mean = sum(float(want[sid][f"{name}_{k}"]) for sid in good) / len(good)
            assert metrics[f"test_{name}_{k}"] == pytest.approx(mean, rel=1e-5), (name, k)
    assert sum(metrics["branch_hit_rate"]) == pytest.approx(len(good) / n)


def test_nan_weights_fail_the_test_and_write_no_metrics(generated_root: Path, tmp_path: Path) -> None:
    module = ProInModule(ProIn(**SMALL), metrics_dir=str(tmp_path))
    with torch.no_grad():
        for p in module.parameters():
            p.fill_(float("nan"))
    with pytest.raises(RuntimeError, match=r"every one of the 4 forecasts .* is non-finite"):
        _trainer(tmp_path).test(module, datamodule=_dm(generated_root, test_split="val"))
    assert not (tmp_path / "test_metrics.json").exists()
    assert not (tmp_path / report.CSV_NAME).exists()


@pytest.mark.slow
def test_lightning_test_of_a_nan_checkpoint_names_it(cli_ckpt: Path, generated_root: Path,
                                                     tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ckpt = torch.load(cli_ckpt, map_location="cpu", weights_only=True)
    ckpt["state_dict"] = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                          for k, v in ckpt["state_dict"].items()}
    bad = tmp_path / "nan weights.ckpt"
    torch.save(ckpt, bad)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RuntimeError, match=r"non-finite.*" + str(bad).replace(".", r"\.")):
        main(["test", "-c", str(REPO / "conf" / "demo.yaml"), "--data.init_args.root", str(generated_root),
              *DEMO_ARGS, "--ckpt_path", str(bad)])
    assert not list(tmp_path.rglob("test_metrics.json")) and not list(tmp_path.rglob(report.CSV_NAME))
