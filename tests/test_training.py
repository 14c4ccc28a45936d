"""Training and evaluation end to end: CLI fit/test, learning, checkpoints, resume, bad batches."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from torch_geometric.loader import DataLoader

from graphs import needs_cpu_bf16_lstm
from proin_pyg.baselines import ConstantVelocity
from proin_pyg.cli import main
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(hist_steps=20, future_steps=30, num_modes=6, hidden=16, lane_attr_dim=4, dilations=[1, 2, 4])


def datamodule(root: Path, **kw) -> GeneratedDataModule:
    args = dict(format="av1", root=str(root), num_scenes=40, seed=3, batch_size=4, num_workers=0,
                test_split="val", predict_split="test_obs", flip_p=0.0, mask_p=0.0)
    args.update(kw)
    return GeneratedDataModule(**args)


def fixed_batch(root: Path, n: int = 4):
    dm = datamodule(root)
    dm.setup("fit")
    return next(iter(DataLoader(dm.dataset("val"), batch_size=n)))


def trainer(tmp_path: Path, **kw) -> pl.Trainer:
    args = dict(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path),
                deterministic=True)
    args.update(kw)
    return pl.Trainer(**args)


@pytest.mark.slow
def test_cli_fit_two_batches_then_test_writes_metrics(generated_root: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    main(["fit", "-c", str(REPO / "conf" / "demo.yaml"),
          "--data.init_args.root", str(generated_root), "--data.init_args.num_scenes", "40",
          "--data.init_args.seed", "3", "--data.init_args.batch_size", "4", "--data.init_args.num_workers", "0",
          "--model.init_args.model.init_args.hidden", "16",
          "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
          "--trainer.enable_progress_bar", "false", "--trainer.log_every_n_steps", "1"])
    run = tmp_path / "runs" / "demo"
    ckpts = sorted((run / "checkpoints").glob("*.ckpt"))
    assert [p.name for p in ckpts if p.name == "last.ckpt"] == ["last.ckpt"] and len(ckpts) == 2
    metrics = json.loads(next(run.glob("logs/version_*/test_metrics.json")).read_text())
    for key in ("test_minADE_6", "test_minFDE_6", "test_MR_6", "test_brier_minFDE_6", "test_minFDE_1"):
        assert key in metrics and metrics[key] == metrics[key]  # present and not NaN
    assert metrics["test_brier_minFDE_6"] >= metrics["test_minFDE_6"]  # brier adds (1 - p)^2 >= 0
    assert len(metrics["branch_hit_rate"]) == 6 and abs(sum(metrics["branch_hit_rate"]) - 1.0) < 1e-6
    # the demo's CSV and TensorBoard loggers write into one version folder
    assert [p.name for p in (run / "logs").iterdir()] == ["version_0"]
    assert list(run.glob("logs/version_0/events.out.tfevents*"))
    csv = next(run.glob("logs/version_*/metrics.csv")).read_text()
    assert "val_brier_minFDE_6" in csv and "train_loss" in csv
    assert list(run.glob("logs/version_*/plots/*.png"))


def stage1_losses(root: Path, steps: int, bf16: bool = False) -> list[float]:
    """Stage-1 losses of ``steps`` Adam steps on one fixed batch (optionally under bf16 autocast)."""
    torch.manual_seed(0)
    batch = fixed_batch(root)
    module = ProInModule(ProIn(**{**SMALL, "hidden": 32}), stage2_start_epoch=100)
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)
    agent = batch["agent"]
    mask = agent.y_valid.any(1)
    losses = []
    for _ in range(steps):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = module.model(batch)
            loss = module.loss(out.traj[0][mask], out.prob[0][mask], agent.y[mask], agent.y_valid[mask],
                               stage=1)["loss"]
        assert loss.dtype == torch.float32
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


@pytest.mark.slow
def test_loss_on_fixed_batch_halves_within_50_steps(generated_root: Path) -> None:
    losses = stage1_losses(generated_root, 50)
    assert min(losses[-5:]) <= 0.5 * losses[0], losses


def test_save_load_predict_gives_identical_outputs(generated_root: Path, tmp_path: Path) -> None:
    pl.seed_everything(0)
    module = ProInModule(ProIn(**SMALL), lr_schedule=[[0, 1e-3]])
    dm = datamodule(generated_root)
    t = trainer(tmp_path, max_epochs=1, limit_train_batches=2, limit_val_batches=1)
    t.fit(module, datamodule=dm)
    path = tmp_path / "m.ckpt"
    t.save_checkpoint(path)
    loaded = ProInModule.load_from_checkpoint(path, model=ProIn(**SMALL))
    batch = fixed_batch(generated_root)
    module.eval(), loaded.eval()
    with torch.no_grad():
        a, b = module.predict_step(batch, 0), loaded.predict_step(batch, 0)
    assert a["scenario_id"] == b["scenario_id"] and a["track_id"] == b["track_id"]
    assert torch.equal(a["traj"], b["traj"]) and torch.equal(a["prob"], b["prob"])
    # the predictions are in the city frame: the focal agent's last observed position maps to origin
    assert a["traj"].dtype == torch.float64 and a["traj"].shape == (4, 6, 30, 2)


@pytest.mark.slow
def test_resumed_run_ends_with_the_same_weights(generated_root: Path, tmp_path: Path) -> None:
    def run(epochs: int, ckpt: str | None = None, save: Path | None = None) -> ProInModule:
        pl.seed_everything(7)
        module = ProInModule(ProIn(**SMALL), lr_schedule=[[0, 1e-3], [1, 1e-4]], stage2_start_epoch=1)
        dm = datamodule(generated_root, flip_p=0.3, mask_p=0.3)
        t = trainer(tmp_path, max_epochs=epochs, limit_train_batches=3, limit_val_batches=1)
        t.fit(module, datamodule=dm, ckpt_path=ckpt)
        if save is not None:
            t.save_checkpoint(save)
        return module

    straight = run(2)
    half = tmp_path / "half.ckpt"
    run(1, save=half)
    resumed = run(2, ckpt=str(half))
    for (name, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), name


def test_batch_with_nan_is_reported_by_name_and_skipped(generated_root: Path,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    """A skipped batch still gives a loss with a graph (so no DDP rank skips backward): zero,
    with exactly zero, finite gradients for every parameter; the batch itself is not changed."""
    batch = fixed_batch(generated_root)
    batch["agent"].x[0, 3, 0] = float("nan")
    module = ProInModule(ProIn(**SMALL))
    with caplog.at_level(logging.WARNING, logger="proin_pyg.module"):
        loss = module.training_step(batch, 0)
        assert loss.requires_grad and float(loss.detach()) == 0.0
        loss.backward()
        assert all(p.grad is not None and not p.grad.any() for p in module.parameters() if p.requires_grad)
        module.on_train_epoch_end()  # skips are reported in bulk, off the step's critical path
    message = caplog.text
    assert "non-finite values in agent.x" in message and batch.scenario_id[0] in message
    assert module.skipped_batches == 1 and torch.isnan(batch["agent"].x[0, 3, 0])


def test_batch_without_supervised_agent_gives_a_zero_loss_with_graph(generated_root: Path,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    batch = fixed_batch(generated_root)
    batch["agent"].y_valid[:] = False
    module = ProInModule(ProIn(**SMALL))
    with caplog.at_level(logging.WARNING, logger="proin_pyg.module"):
        loss = module.training_step(batch, 0)
        loss.backward()
        module.on_train_epoch_end()
    assert float(loss.detach()) == 0.0 and "no supervised agent" in caplog.text and module.skipped_batches == 1
    assert all(p.grad is not None and not p.grad.any() for p in module.parameters() if p.requires_grad)


def test_training_step_loss_equals_the_loss_of_the_supervised_agents(generated_root: Path) -> None:
    """The loss over all agents with unsupervised ones masked equals the loss of the selected ones."""
    batch = fixed_batch(generated_root)
    torch.manual_seed(0)
    for supervise in ("all", "focal"):
        module = ProInModule(ProIn(**SMALL), supervise=supervise).eval()
        with torch.no_grad():
            loss = module.training_step(batch, 0)
            out = module.model(batch)
        agent = batch["agent"]
        mask = agent.y_valid.any(1) & (agent.is_focal if supervise == "focal" else True)
        expected = module.loss(out.traj[0][mask], out.prob[0][mask], agent.y[mask], agent.y_valid[mask],
                               stage=1)["loss"]
        assert torch.allclose(loss, expected, rtol=1e-5, atol=1e-6), supervise


def test_constant_velocity_extrapolates_last_displacement(generated_root: Path) -> None:
    batch = fixed_batch(generated_root)
    out = ConstantVelocity(future_steps=30)(batch)
    agent = batch["agent"]
    step = agent.x[:, -1, :2]
    expected = agent.pos[:, None] + torch.arange(1, 31)[None, :, None] * step[:, None]
    assert out.traj.shape == (1, agent.num_nodes, 1, 30, 2)
    assert torch.allclose(out.traj[0, :, 0], expected) and torch.all(out.prob == 1)


def test_self_ensemble_is_trained_per_head_and_evaluated_clustered(generated_root: Path, tmp_path: Path) -> None:
    pl.seed_everything(0)
    module = ProInModule(ProIn(**SMALL, num_heads=3), lr_schedule=[[0, 1e-3]])
    batch = fixed_batch(generated_root)
    out = module.model(batch)
    assert out.traj.shape[:3] == (3, batch["agent"].num_nodes, 6)
    traj, prob = module.predict_modes(batch)  # 3 x 6 trajectories clustered into 6
    assert traj.shape == (batch["agent"].num_nodes, 6, 30, 2)
    assert torch.allclose(prob.sum(-1), torch.ones(prob.shape[0]), atol=1e-5)
    dm = datamodule(generated_root)
    t = trainer(tmp_path, max_epochs=1, limit_train_batches=1, limit_val_batches=1)
    t.fit(module, datamodule=dm)
    metrics = t.validate(module, datamodule=dm, verbose=False)[0]
    assert metrics["val_minFDE_6"] <= metrics["val_minFDE_1"] + 1e-6


@needs_cpu_bf16_lstm
def test_bf16_mixed_precision_fit_lowers_the_loss(generated_root: Path, tmp_path: Path) -> None:
    """Lightning's precision="bf16-mixed" (CPU autocast) trains the network end to end."""
    losses = stage1_losses(generated_root, 40, bf16=True)  # bf16 learns this batch a little slower than float32
    assert min(losses[-5:]) <= 0.7 * losses[0], losses
    dm = datamodule(generated_root)
    fit = trainer(tmp_path, precision="bf16-mixed", max_epochs=1, limit_train_batches=2, limit_val_batches=1)
    fit.fit(ProInModule(ProIn(**{**SMALL, "hidden": 16})), datamodule=dm)
    assert fit.global_step == 2 and all(torch.isfinite(v) for v in fit.callback_metrics.values())


def test_matmul_precision_callback_sets_the_process_setting(generated_root: Path, tmp_path: Path) -> None:
    from proin_pyg.precision import MatmulPrecision

    before = torch.get_float32_matmul_precision()
    try:
        fit = trainer(tmp_path, callbacks=[MatmulPrecision("medium")], max_epochs=1,
                      limit_train_batches=2, limit_val_batches=1)
        fit.fit(ProInModule(ProIn(**{**SMALL, "hidden": 16})), datamodule=datamodule(generated_root))
        assert torch.get_float32_matmul_precision() == "medium" and fit.global_step == 2
        assert all(torch.isfinite(v) for v in fit.callback_metrics.values())
    finally:
        torch.set_float32_matmul_precision(before)
    with pytest.raises(ValueError, match="bf16"):
        MatmulPrecision("bf16")
