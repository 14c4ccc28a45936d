"""Per-scenario test results: values by hand, the CSV's means equal test_metrics.json, plots."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from torch_geometric.data import HeteroData

from proin_pyg import report
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

F = 4


def two_scenes() -> HeteroData:
    """What ``update`` reads of a batch: its scenario ids and cities."""
    data = HeteroData()
    data.scenario_id = ["a", "b"]
    data.city = ["MIA", "PIT"]
    return data


def test_rows_by_hand(tmp_path: Path) -> None:
    # K = 2 forecasts, each the truth plus a constant offset: ADE = FDE = |offset|.
    y = torch.zeros(2, F, 2)
    offsets = torch.tensor([[[3.0, 4.0], [1.0, 0.0]],    # scene a: 5 m (p .7), 1 m (p .3)
                            [[0.0, 0.5], [0.0, 9.0]]])   # scene b: 0.5 m (p .4), 9 m (p .6)
    traj = y[:, None] + offsets[:, :, None, :]
    prob = torch.tensor([[0.7, 0.3], [0.4, 0.6]])
    rep = report.ScenarioReport(miss_threshold=2.0)
    rep.update(two_scenes(), torch.tensor([1, 0]), traj.flip(0), prob.flip(0), y)  # b first
    rows = rep.rows()
    # K=6 keeps both: a: best 1 m with p .3 -> brier 1 + .49; b: best .5 m, p .4 -> .5 + .36
    # K=1 keeps the most probable: a: 5 m (miss), p 1; b: 9 m (miss), p 1
    assert rows == [["b", "PIT", 0.5, 0.5, pytest.approx(0.86), 0.0, 9.0, 9.0, 9.0, 1.0, 0.0],
                    ["a", "MIA", 1.0, 1.0, pytest.approx(1.49), 0.0, 5.0, 5.0, 5.0, 1.0, 0.0]]
    path = report.write_csv(rows, tmp_path / "out.csv")
    with open(path) as handle:
        table = list(csv.reader(handle))
    assert table[0] == report.columns() == [
        "scenario_id", "city", "minADE_6", "minFDE_6", "brier_minFDE_6", "miss_6",
        "minADE_1", "minFDE_1", "brier_minFDE_1", "miss_1", "non_finite"]
    assert table[1] == ["b", "PIT", "0.500000", "0.500000", "0.860000", "0", "9.000000",
                        "9.000000", "9.000000", "1", "0"]
    assert report.extremes(rows, 3) == (["a"], ["b"])  # 2 rows: one each, never both


def test_extremes_order() -> None:
    col = report.columns().index(report.RANK_BY)
    rows = []
    for sid, value in zip("pqrstu", [3.0, 0.1, 7.0, 2.0, 0.5, 9.0]):
        row = [sid, "X"] + [0.0] * (len(report.columns()) - 2)
        row[col] = value
        rows.append(row)
    assert report.extremes(rows, 2) == (["u", "r"], ["q", "t"])
    assert report.extremes(rows, 0) == ([], [])


@pytest.mark.slow
def test_lightning_test_writes_per_scenario_csv_matching_the_metrics(generated_root: Path,
                                                                     tmp_path: Path) -> None:
    pl.seed_everything(0)
    dm = GeneratedDataModule(format="av1", root=str(generated_root), num_scenes=40, seed=3,
                             batch_size=3, num_workers=0, test_split="val")
    module = ProInModule(ProIn(hidden=16), metrics_dir=str(tmp_path / "results"), test_plots=1)
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False)
    trainer.test(module, datamodule=dm)
    results = tmp_path / "results"
    metrics = json.loads((results / "test_metrics.json").read_text())
    with open(results / report.CSV_NAME) as handle:
        rows = list(csv.DictReader(handle))
    assert sorted(r["scenario_id"] for r in rows) == sorted(dm.dataset("test").scenario_ids)
    assert {r["city"] for r in rows} == {"SYN"}
    for k in (6, 1):
        for name in ("minADE", "minFDE", "brier_minFDE"):
            mean = sum(float(r[f"{name}_{k}"]) for r in rows) / len(rows)
            assert mean == pytest.approx(metrics[f"test_{name}_{k}"], abs=1e-5), (name, k)
        misses = sum(int(r[f"miss_{k}"]) for r in rows) / len(rows)
        assert misses == pytest.approx(metrics[f"test_MR_{k}"], abs=1e-6)
    worst = max(rows, key=lambda r: float(r["minFDE_6"]))["scenario_id"]
    best = min(rows, key=lambda r: float(r["minFDE_6"]))["scenario_id"]
    pngs = sorted(p.name for p in (results / report.PLOT_DIR).iterdir())
    assert pngs == sorted([f"best_01_{best}.png", f"best_01_{best}_attention.png",
                           f"worst_01_{worst}.png", f"worst_01_{worst}_attention.png"])
