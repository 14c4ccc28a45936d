"""A run stopped after an epoch and resumed from its last checkpoint equals an uninterrupted one,
with DataLoader workers (augmentation drawn in the workers)."""
from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from torch import nn

from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.module import ProInModule
from proin_pyg.nn.proin import ProInOutput


class HistoryToForecast(nn.Module):
    """A linear map from an agent's (augmented) history to K forecasts: the weights it learns
    depend on every augmentation draw, and a step costs milliseconds (the network is not tested here)."""

    num_modes = 6

    def __init__(self, hist_steps: int = 20, future_steps: int = 30) -> None:
        super().__init__()
        self.future_steps = future_steps
        self.linear = nn.Linear(hist_steps * 3, self.num_modes * (future_steps * 2 + 1))

    def forward(self, data) -> ProInOutput:
        x = data["agent"].x  # [N, T, 3]
        out = self.linear(x.flatten(1)).view(x.size(0), self.num_modes, -1)
        traj = out[..., :-1].reshape(x.size(0), self.num_modes, self.future_steps, 2)
        logits = out[..., -1]
        return ProInOutput(traj=traj[None], logits=logits[None], prob=logits.softmax(-1)[None])


def fit(root: Path, folder: Path, epochs: int, ckpt: str | None = None) -> ProInModule:
    pl.seed_everything(7)
    module = ProInModule(HistoryToForecast(), lr_schedule=[[0, 1e-2], [1, 1e-3]], stage2_start_epoch=1)
    data = GeneratedDataModule(format="av1", root=str(root), num_scenes=40, seed=3, batch_size=4,
                               num_workers=2, test_split="val", predict_split="test_obs",
                               flip_p=0.5, mask_p=0.5)
    trainer = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, deterministic=True, max_epochs=epochs,
                         limit_train_batches=3, limit_val_batches=0, default_root_dir=str(folder),
                         callbacks=[ModelCheckpoint(dirpath=folder, save_last=True)])
    trainer.fit(module, datamodule=data, ckpt_path=ckpt)
    return module


@pytest.mark.slow
@pytest.mark.parametrize("epochs", [3])
def test_resume_with_workers_equals_uninterrupted(generated_root: Path, tmp_path: Path, epochs: int) -> None:
    """Kill = stop after epoch 0 (max_epochs 1); resume from its last.ckpt; compare weights exactly."""
    straight = fit(generated_root, tmp_path / "straight", epochs)
    fit(generated_root, tmp_path / "killed", 1)  # "killed" after epoch 0 ...
    resumed = fit(generated_root, tmp_path / "resumed", epochs,
                  ckpt=str(tmp_path / "killed" / "last.ckpt"))  # ... and resumed from its last checkpoint
    a, b = straight.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys()
    differ = [name for name in a if not torch.equal(a[name], b[name])]
    assert not differ, differ


class _WorseningValidation(pl.LightningModule):
    """A tiny model whose val_brier_minFDE_6 (and the multi-agent configs' monitor,
    val_avgBrierMinFDE_6) gets worse every epoch (the best stays epoch 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = nn.Linear(2, 1)

    def training_step(self, batch, _):  # noqa: ANN001, ANN201
        return self.layer(batch[0]).square().mean()

    def validation_step(self, batch, _):  # noqa: ANN001, ANN201
        self.log("val_brier_minFDE_6", float(self.current_epoch))
        self.log("val_avgBrierMinFDE_6", float(self.current_epoch))

    def configure_optimizers(self):  # noqa: ANN201
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _checkpoint_entries(config: dict | None) -> list[dict]:
    """The ModelCheckpoint entries of a config's ``trainer.callbacks``."""
    callbacks = (config or {}).get("trainer", {}).get("callbacks") or []
    return [c for c in callbacks if c.get("class_path") == "lightning.pytorch.callbacks.ModelCheckpoint"]


def _configs() -> dict[str, list[dict]]:
    """{config name: its ModelCheckpoint entries} for every conf/*.yaml with one, and bench/table.py's run yaml."""
    import json

    import yaml

    repo = Path(__file__).resolve().parents[1]
    configs = {p.name: yaml.safe_load(p.read_text()) for p in sorted((repo / "conf").glob("*.yaml"))}
    from proin_pyg import tables as table

    configs["bench/table.py run"] = json.loads(table.run_yaml(Path("run"), 0, "root", None))
    return {name: entries for name, c in configs.items() if (entries := _checkpoint_entries(c))}


CHECKPOINTING = _configs()


@pytest.mark.parametrize("name", sorted(CHECKPOINTING))
def test_last_checkpoint_follows_every_epoch(name: str, tmp_path: Path) -> None:
    """A run resumed from its last.ckpt starts from the epoch before the stop, also when validation did not
    improve (Lightning refreshes a ModelCheckpoint's save_last copy only when that callback saved a checkpoint)."""
    from torch.utils.data import DataLoader, TensorDataset

    callbacks = [ModelCheckpoint(**{**entry.get("init_args", {}), "dirpath": str(tmp_path)})
                 for entry in CHECKPOINTING[name]]
    seen = []

    class Probe(pl.Callback):
        def on_train_epoch_start(self, trainer: pl.Trainer, _: pl.LightningModule) -> None:
            last = tmp_path / "last.ckpt"
            seen.append(torch.load(last, weights_only=True)["epoch"] if last.is_file() else None)

    loader = DataLoader(TensorDataset(torch.randn(4, 2)), batch_size=2)
    trainer = pl.Trainer(max_epochs=3, callbacks=[*callbacks, Probe()], logger=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(_WorseningValidation(), loader, loader)
    assert seen == [None, 0, 1]  # epoch e starts from a last.ckpt written after epoch e - 1
    assert sorted(p.name for p in tmp_path.glob("*.ckpt"))[-1] == "last.ckpt"
