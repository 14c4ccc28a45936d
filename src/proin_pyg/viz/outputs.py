"""From a network's outputs to scene plots: per-scene plot inputs of a batch (forecasts and M2A lane
attention), the plots of one scene, TensorBoard logging, and a forward pass that asks for attention.

Used by the training callback (:mod:`proin_pyg.viz.callback`), the test report's worst/best plots
(:mod:`proin_pyg.report`) and ``proin plot`` (:mod:`proin_pyg.plot_cli`); the drawing itself is
:mod:`proin_pyg.viz.draw`.
"""
from __future__ import annotations

import inspect
import os
from collections.abc import Mapping
from typing import Any, Optional

import torch
from matplotlib.figure import Figure

from proin_pyg.viz.draw import (ATTENTION_LABEL, STAGES, _attention_norm, _focal_index, lane_attention,
                                plot_attention_stages, plot_scene, plot_worlds)
from proin_pyg.worlds import scored_agents


def _field(out: Any, name: str) -> Any:
    if isinstance(out, Mapping):
        return out.get(name)
    return getattr(out, name, None)


def scene_outputs(batch: Any, out: Any, num_scenes: int, head: int = 0, worlds: bool = False
                  ) -> list[dict[str, Any]]:
    """Split a batched network output into per-scene plotting inputs.

    ``out.traj [H, N, K, F, 2]``, ``out.prob [H, N, K]``, optional ``out.attention`` (stage ->
    list of ``(edge_index [2, E], weights [E, C])``). For each of the first ``num_scenes`` scenes:
    ``{'data', 'traj' [K, F, 2] focal, 'prob' [K], 'attention': {stage: [L]}}``; attention (stages
    ``m2a_e``, ``m2a_s``, ``m2a_m`` only, i.e. decoder 0; others are ignored) uses the last layer,
    target = the focal agent (M2A_e/M2A_s) or its most probable mode node (M2A_m).

    With ``worlds`` (a multi-agent module) each item also holds ``'worlds': (traj [n, K, F, 2] of
    the scene's agents, prob [K] world probabilities: the scored agents' mean, as the metrics)``,
    which :func:`plot_scene_outputs` draws with :func:`proin_pyg.viz.draw.plot_worlds`.
    """
    traj, prob = _field(out, "traj")[head].detach(), _field(out, "prob")[head].detach()
    attention = _field(out, "attention") or {}
    agent_ptr, lane_ptr = batch["agent"].ptr, batch["lane"].ptr
    k = traj.shape[1]
    scenes = []
    for b in range(min(num_scenes, len(agent_ptr) - 1)):
        data = batch.get_example(b)
        a0, l0 = int(agent_ptr[b]), int(lane_ptr[b])
        focal = a0 + _focal_index(data)
        best = int(prob[focal].argmax())
        att = {}
        for stage, layers in attention.items():
            if stage not in STAGES or not layers:  # lane -> agent/mode stages only
                continue
            edge_index, weights = layers[-1]
            target = focal * k + best if stage == "m2a_m" else focal
            full = lane_attention(edge_index.cpu(), weights.cpu(), target, int(lane_ptr[-1]))
            att[stage] = full[l0:int(lane_ptr[b + 1])]
        item = {"data": data, "traj": traj[focal].cpu(), "prob": prob[focal].cpu(), "attention": att}
        if worlds:
            a1 = int(agent_ptr[b + 1])
            scored = scored_agents(data["agent"]).cpu()
            item["worlds"] = (traj[a0:a1].cpu(), prob[a0:a1].cpu()[scored].mean(dim=0))
        scenes.append(item)
    return scenes


SCENE_ATTENTION = (("m2a_m", "M2A$_m$ attention of the most probable forecast (%)"),
                   ("m2a_s", "M2A$_s$ attention of the focal agent (%)"),
                   ("m2a_e", "M2A$_e$ attention of the focal agent (%)"))
"""The stage whose attention a scene plot emphasises: the last one the network has."""


def plot_scene_outputs(item: Mapping[str, Any], path: Optional[str | os.PathLike] = None,
                       attention_path: Optional[str | os.PathLike] = None,
                       title: Optional[str] = None) -> dict[str, Figure]:
    """The plots of one :func:`scene_outputs` item: ``'scene'`` (forecasts, with the lanes of the
    last M2A stage's attention emphasised) and, when the item has attention, ``'attention'``
    (the Fig. 4 panels, same colours). Writes the PNGs whose paths are given. An item with
    ``'worlds'`` gets the multi-agent scene plot (:func:`proin_pyg.viz.draw.plot_worlds`) instead."""
    att = item.get("attention") or {}
    stage = next(((name, label) for name, label in SCENE_ATTENTION if name in att), None)
    norm = _attention_norm(list(att.values())) if att else None  # the panels' scale
    if "worlds" in item:
        figs = {"scene": plot_worlds(item["data"], *item["worlds"], path, title=title)}
    else:
        figs = {"scene": plot_scene(item["data"], item["traj"], item["prob"], path,
                                    attention=None if stage is None else att[stage[0]], title=title,
                                    attention_label=stage[1] if stage else ATTENTION_LABEL,
                                    attention_norm=norm)}
    if att:
        figs["attention"] = plot_attention_stages(item["data"], att, attention_path, item["traj"],
                                                  item["prob"], title=title)
    return figs


def log_figures(trainer: Any, figures: Mapping[str, Figure], step: int) -> int:
    """Add ``figures`` (tag -> figure) to every TensorBoard logger of ``trainer`` (Lightning's
    ``trainer.loggers``) with ``add_figure``; returns how many loggers took them."""
    from lightning.pytorch.loggers import TensorBoardLogger

    loggers = [logger for logger in getattr(trainer, "loggers", None) or []
               if isinstance(logger, TensorBoardLogger)]
    for logger in loggers:
        for tag, fig in figures.items():
            logger.experiment.add_figure(tag, fig, global_step=step, close=False)
    return len(loggers)


def network_outputs(model: torch.nn.Module, batch: Any) -> Any:
    """``model(batch)`` in eval mode without gradients, with the attention when the model can
    return it; the model's training flag is restored afterwards."""
    kwargs = {}
    if "return_attention" in inspect.signature(model.forward).parameters:
        kwargs["return_attention"] = True
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return model(batch, **kwargs)
    finally:
        model.train(was_training)
