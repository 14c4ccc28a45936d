"""The multi-agent path end to end on the real AV2 samples (issue 24, items 3 and 7): the joint
decoder learns with the world-level loss, and ``fit`` / ``test`` with ``conf/av2_multi.yaml`` write
the multi-agent metrics beside the focal ones."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from torch_geometric.loader import DataLoader

from proin_pyg.data import ScenarioDataModule
from proin_pyg.losses import WorldLoss
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

REPO = Path(__file__).resolve().parents[1]
WORLD_KEYS = [f"test_{m}_{k}" for k in (6, 1)
              for m in ("avgMinADE", "avgMinFDE", "avgBrierMinFDE", "actorMR", "actorCR")]


@pytest.mark.slow
def test_joint_decoder_world_loss_falls_on_real_av2(av2_root: Path, tmp_path: Path) -> None:
    dm = ScenarioDataModule(dataset_class="Argoverse2Dataset", root=str(av2_root), batch_size=8,
                            dilations=[1, 2, 4, 8], processed_root=str(tmp_path / "processed"),
                            flip_p=0.0, mask_p=0.0, dataset_kwargs={"keep_scored": True})
    dm.setup("fit")
    batch = next(iter(DataLoader(dm.dataset("train"), batch_size=8)))
    agent = batch["agent"]
    assert int(agent.is_scored.sum()) > batch.num_graphs  # scenes with several scored agents
    torch.manual_seed(0)
    net = ProIn(hist_steps=50, future_steps=60, hidden=32, lane_attr_dim=34, num_agent_types=10,
                dilations=(1, 2, 4, 8), joint_worlds=True)
    module = ProInModule(net, loss=WorldLoss(), multi_agent=True)
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)

    def world_loss() -> float:
        with torch.no_grad():
            return float(module.training_step(batch, 0))

    before = world_loss()
    for _ in range(40):
        opt.zero_grad()
        module.training_step(batch, 0).backward()
        opt.step()
    after = world_loss()
    # measured: 6.00 -> 5.35 (40 steps, 8 train scenes, hidden 32; the plateau of so small a net)
    assert math.isfinite(before) and after < 0.95 * before, (before, after)


@pytest.mark.slow
def test_fit_then_test_with_the_multi_agent_overlay_writes_the_world_metrics(
        av2_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from proin_pyg.cli import main

    monkeypatch.chdir(tmp_path)
    configs = ["-c", str(REPO / "conf" / "av2.yaml"), "-c", str(REPO / "conf" / "av2_multi.yaml")]
    data = ["--data.init_args.root", str(av2_root),
            "--data.init_args.processed_root", str(tmp_path / "processed"),
            "--data.init_args.num_workers", "0", "--data.init_args.process_workers", "0",
            "--data.init_args.batch_size", "4", "--trainer.enable_progress_bar", "false"]
    main(["fit", *configs, *data, "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2",
          "--trainer.limit_val_batches", "1", "--model.init_args.model.init_args.hidden", "8"])
    ckpt = tmp_path / "runs" / "av2_multi" / "logs" / "version_0" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    out = tmp_path / "out"
    main(["test", *configs, *data, "--ckpt_path", str(ckpt), "--model.init_args.metrics_dir", str(out)])
    metrics = json.loads((out / "test_metrics.json").read_text())
    assert all(isinstance(metrics[k], float) for k in WORLD_KEYS + ["test_minFDE_6", "test_MR_6"])
    with open(out / "test_per_scenario.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 6  # the shared val scenes
    for name in ("scenario_id", "scored_agents", "avgMinADE_6", "avgMinFDE_6", "avgBrierMinFDE_6",
                 "agents_missed_6", "agents_colliding_6", "avgMinFDE_1", "agents_missed_1", "minFDE_6"):
        assert name in rows[0], name
    # the CSV's columns give the reported metrics: means over scenes, agent counts over agents
    scored = sum(int(r["scored_agents"]) for r in rows)
    assert scored > len(rows)
    for k in (6, 1):
        mean_fde = sum(float(r[f"avgMinFDE_{k}"]) for r in rows) / len(rows)
        assert mean_fde == pytest.approx(metrics[f"test_avgMinFDE_{k}"], rel=1e-5)
        missed = sum(int(r[f"agents_missed_{k}"]) for r in rows)
        assert missed / scored == pytest.approx(metrics[f"test_actorMR_{k}"], rel=1e-6)
