"""The focal agents' forecasts of a batch: selection, the constant-velocity fallback for non-finite
ones, and the city-frame entries that ``predict`` and ``proin forecast`` write.

Used by :class:`proin_pyg.module.ProInModule` (evaluation and ``predict_step``),
:mod:`proin_pyg.forecast` (raw scenario files) and :mod:`proin_pyg.ensemble_report`; the
leaderboard writer (:mod:`proin_pyg.io.prediction_writer`) names the scenarios whose forecast was
replaced.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from proin_pyg.baselines import ConstantVelocity
from proin_pyg.io.frames import to_world_batched
from proin_pyg.scenario_names import scenario_names

__all__ = ["focal_predictions", "focal_scenes", "constant_velocity_fallback", "focal_forecasts"]


def focal_predictions(batch: HeteroData, traj: Tensor, prob: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Select the focal agent of every scene.

    Args:
        traj: [N, K, F, 2] scene-frame trajectories of all agents; prob: [N, K].
    Returns:
        traj [B, K, F, 2], prob [B, K], y [B, F, 2] of the B focal agents in scene order.
    """
    focal = batch["agent"].is_focal
    return traj[focal], prob[focal], batch["agent"].y[focal]


def focal_scenes(batch: HeteroData) -> Tensor:
    """long [B]: the scene (index in the batch) of each focal agent, in scene order."""
    agent = batch["agent"]
    scene = agent.get("batch")
    if scene is None:  # a single scene, not collated
        return torch.zeros(int(agent.is_focal.sum()), dtype=torch.long, device=agent.is_focal.device)
    return scene[agent.is_focal]


def constant_velocity_fallback(batch: HeteroData, traj: Tensor, prob: Tensor
                               ) -> tuple[Tensor, Tensor, Tensor]:
    """Replace the focal forecasts that are not finite by a constant-velocity forecast.

    A scene whose forecast holds NaN or inf (a numerical failure of the network on that scene)
    gets the :class:`~proin_pyg.baselines.ConstantVelocity` forecast of its focal agent in all K
    modes, each with probability 1/K, so that a leaderboard file still covers every scenario.

    Args:
        traj: [B, K, F, 2] scene-frame focal forecasts; prob: [B, K] (see :func:`focal_predictions`).
    Returns:
        (traj [B, K, F, 2], prob [B, K], replaced bool [B]).
    """
    bad = ~(torch.isfinite(traj).flatten(1).all(dim=1) & torch.isfinite(prob).all(dim=1))
    cv = ConstantVelocity(future_steps=traj.shape[2])(batch).traj[0, batch["agent"].is_focal, 0]
    traj = torch.where(bad[:, None, None, None], cv[:, None].to(traj.dtype), traj)
    prob = torch.where(bad[:, None], torch.full_like(prob, 1.0 / prob.shape[1]), prob)
    return traj, prob, bad


def focal_forecasts(batch: HeteroData, traj: Tensor, prob: Tensor) -> dict[str, Any]:
    """The focal agents' forecasts of a batch in the city frame.

    Non-finite focal forecasts are replaced by :func:`constant_velocity_fallback` and flagged.

    Args:
        traj: [N, K, F, 2] scene-frame forecasts of all agents; prob: [N, K].
    Returns:
        ``scenario_id``, ``city``, ``track_id`` (lists of B), ``traj`` float64 [B, K, F, 2] city
        frame, ``prob`` [B, K], ``fallback`` (list of B bools: forecast replaced).
    """
    traj, prob, _ = focal_predictions(batch, traj, prob)
    traj, prob, fallback = constant_velocity_fallback(batch, traj, prob)
    world = to_world_batched(traj.double(), batch.origin.double(), batch.rotation.double())
    focal = batch["agent"].is_focal.nonzero().flatten().tolist()
    track_ids = [tid for ids in _as_lists(batch["agent"].track_id) for tid in ids]
    return {
        "scenario_id": scenario_names(batch),
        "city": _as_list(batch.city),
        "track_id": [track_ids[i] for i in focal],
        "traj": world.detach().cpu(),
        "prob": prob.detach().cpu(),
        "fallback": fallback.cpu().tolist(),
    }


def _as_list(value: Any) -> list[Any]:
    return [value] if isinstance(value, str) else list(value)


def _as_lists(value: Any) -> list[list[str]]:
    """``track_id`` is a list of str for one scene and a list of lists after batching."""
    if value and isinstance(value[0], str):
        return [list(value)]
    return [list(v) for v in value]
