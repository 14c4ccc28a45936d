"""The multi-agent ("multi-world") forecasts of a batch, in the city frame: what ``predict`` writes
for a multi-agent module (``ProInModule(multi_agent=True)``) and the submission writer turns into
the AV2 multi-agent parquet (:mod:`proin_pyg.io.prediction_writer`).

Per scene: every scored agent (:func:`proin_pyg.worlds.scored_agents`, in the scene's agent
order) with its K trajectories, world k being mode k of every agent, and one probability per world
shared by all of them (:func:`proin_pyg.worlds.world_probabilities`, the metrics' own). A scene
whose worlds are not finite (a trajectory of a scored agent or a world probability) gets the
constant-velocity forecast of each scored agent in all K worlds, probability 1/K each, and is
flagged, as the single-agent fallback (:func:`proin_pyg.forecasts.constant_velocity_fallback`).
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from proin_pyg.baselines import ConstantVelocity
from proin_pyg.forecasts import _as_list, _as_lists
from proin_pyg.io.frames import to_world_batched
from proin_pyg.scenario_names import scenario_names
from proin_pyg.worlds import num_scenes, scene_index, scored_agents, world_probabilities

__all__ = ["scene_worlds", "world_forecasts"]


def scene_worlds(batch: HeteroData, traj: Tensor, prob: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The worlds of every scene of a batch in the scene frame, non-finite scenes replaced by
    constant velocity (module docstring).

    Args:
        traj: [N, K, F, 2] scene-frame forecasts of all agents; prob: [N, K].
    Returns:
        traj [N, K, F, 2] (the replaced scenes' agents at constant velocity in every world), world
        probabilities float64 [B, K] (1/K for a replaced scene), replaced bool [B].
    """
    agent = batch["agent"]
    count = num_scenes(batch)
    scene, scored = scene_index(agent), scored_agents(agent)
    worlds = world_probabilities(prob, scene, scored, count).double()  # [B, K]
    finite = torch.isfinite(traj).flatten(1).all(dim=1)  # [N]
    broken = traj.new_zeros(count).index_add(0, scene, (scored & ~finite).to(traj.dtype))
    bad = (broken > 0) | ~torch.isfinite(worlds).all(dim=1)  # [B]
    cv = ConstantVelocity(future_steps=traj.shape[2])(batch).traj[0, :, 0]  # [N, F, 2]
    replace = bad[scene][:, None, None, None]
    traj = torch.where(replace, cv[:, None].to(traj.dtype).expand_as(traj), traj)
    worlds = torch.where(bad[:, None], torch.full_like(worlds, 1.0 / worlds.shape[1]), worlds)
    return traj, worlds, bad


def world_forecasts(batch: HeteroData, traj: Tensor, prob: Tensor) -> dict[str, Any]:
    """The worlds of every scene of a batch in the city frame.

    Args:
        traj: [N, K, F, 2] scene-frame forecasts of all agents; prob: [N, K].
    Returns:
        ``worlds: True`` (tells the writer the layout), ``scenario_id``, ``city`` (lists of B),
        ``track_id`` (B lists of the A_b scored track ids), ``traj`` (B float64 tensors
        [A_b, K, F, 2], city frame), ``prob`` float64 [B, K] (world probabilities),
        ``fallback`` (B bools: the scene's worlds were replaced by constant velocity).
    """
    agent = batch["agent"]
    count = num_scenes(batch)
    scene, scored = scene_index(agent), scored_agents(agent)
    traj, worlds, bad = scene_worlds(batch, traj, prob)
    origin = batch.origin.double().reshape(count, 2)[scene]
    rotation = batch.rotation.double().reshape(count, 2, 2)[scene]
    city = to_world_batched(traj.double(), origin, rotation).detach().cpu()  # [N, K, F, 2]
    track_ids = [tid for ids in _as_lists(agent.track_id) for tid in ids]
    scene_cpu, scored_cpu = scene.cpu(), scored.cpu()
    members = [torch.nonzero(scored_cpu & (scene_cpu == b)).flatten() for b in range(count)]
    return {
        "worlds": True,
        "scenario_id": scenario_names(batch),
        "city": _as_list(batch.city),
        "track_id": [[track_ids[i] for i in idx.tolist()] for idx in members],
        "traj": [city[idx] for idx in members],
        "prob": worlds.detach().cpu(),
        "fallback": bad.cpu().tolist(),
    }
