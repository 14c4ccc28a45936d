"""The Lightning callback that plots validation scenes during training (``PlotCallback``).

Configs name it ``proin_pyg.viz.PlotCallback`` (the package re-exports it)::

    trainer:
      callbacks:
        - class_path: proin_pyg.viz.PlotCallback
          init_args: {every_n_epochs: 5, num_scenes: 2}
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Optional

import lightning.pytorch as pl

from proin_pyg.files import plain_name
from proin_pyg.timing import phase
from proin_pyg.viz.draw import _scenario_id
from proin_pyg.viz.outputs import log_figures, network_outputs, plot_scene_outputs, scene_outputs

__all__ = ["PlotCallback"]


class PlotCallback(pl.Callback):
    """Every ``every_n_epochs`` validation epochs (with ``last_epoch`` also that of the last training
    epoch: ``every_n_epochs: 0, last_epoch: true`` plots once, at the end), plot the focal
    predictions (head 0) of the first ``num_scenes`` scenes of the first validation batch (a multi-agent module,
    ``multi_agent=True``: the worlds of every scored agent, :func:`proin_pyg.viz.draw.plot_worlds`).

    PNGs go to ``out_dir`` (default ``<logger.log_dir>/plots``) as
    ``epoch<E>_<scenario>.png`` (+ ``..._attention.png`` when the model returns attention);
    every TensorBoard logger of the trainer also gets the figures (``add_figure``, tags
    ``val_scene/<i>`` and ``val_attention/<i>``). Plotting errors are turned into warnings so
    they never stop training.
    """

    def __init__(self, every_n_epochs: int = 1, num_scenes: int = 2,
                 out_dir: Optional[str] = None, last_epoch: bool = False) -> None:
        super().__init__()
        self.every_n_epochs = every_n_epochs
        self.num_scenes = num_scenes
        self.out_dir = out_dir
        self.last_epoch = last_epoch

    def due(self, trainer: pl.Trainer) -> bool:
        """Whether this validation epoch plots: every ``every_n_epochs``-th (0: none), and with
        ``last_epoch`` the one of the trainer's last epoch (``max_epochs``)."""
        epoch = trainer.current_epoch + 1
        last = self.last_epoch and trainer.max_epochs is not None and epoch >= trainer.max_epochs
        return last or (self.every_n_epochs > 0 and epoch % self.every_n_epochs == 0)

    def _loader(self, trainer: pl.Trainer) -> Any:
        dm = getattr(trainer, "datamodule", None)
        loader = dm.val_dataloader() if dm is not None else trainer.val_dataloaders
        if isinstance(loader, (list, tuple)):
            loader = loader[0] if loader else None
        return loader

    def _dir(self, trainer: pl.Trainer) -> Path:
        if self.out_dir is not None:
            return Path(self.out_dir)
        log_dir = getattr(trainer.logger, "log_dir", None) if trainer.logger else None
        return Path(log_dir or trainer.default_root_dir) / "plots"

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        if not self.due(trainer):
            return
        try:
            with phase(trainer, "plots"):
                self._plot(trainer, pl_module)
        except Exception as err:  # plotting must never kill a training run
            warnings.warn(f"PlotCallback failed: {type(err).__name__}: {err}")

    def _plot(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        loader = self._loader(trainer)
        if loader is None:
            return
        batch = next(iter(loader)).to(pl_module.device)
        out = network_outputs(pl_module.model, batch)
        out_dir = self._dir(trainer)
        epoch = trainer.current_epoch
        worlds = bool(getattr(pl_module, "multi_agent", False))  # multi-agent: the worlds' plot
        for i, item in enumerate(scene_outputs(batch, out, self.num_scenes, worlds=worlds)):
            sid = plain_name(_scenario_id(item["data"]) or str(i))
            name = f"epoch{epoch:03d}_{sid}"
            figs = plot_scene_outputs(item, out_dir / f"{name}.png",
                                      out_dir / f"{name}_attention.png",
                                      title=f"scenario {sid} (epoch {epoch})")
            log_figures(trainer, {f"val_{kind}/{i}": fig for kind, fig in figs.items()},
                        trainer.global_step)
            for fig in figs.values():
                fig.clear()
