"""Scenes and scored agents of a batch, as the multi-agent ("multi-world") task reads them.

A batch holds B scenes; ``agent.batch`` [N] (absent for a single scene) says which scene each agent
belongs to. The *scored* agents of a scene are ``agent.is_scored`` (AV2: SCORED_TRACK and
FOCAL_TRACK; AV1: the focal agent) or the focal agent. Used by the joint decoder
(:mod:`proin_pyg.nn.joint`), its loss (:class:`proin_pyg.losses.WorldLoss`) and the multi-agent
metrics of :class:`proin_pyg.module.ProInModule`.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["first_of_scene", "num_scenes", "scene_index", "scored_agents", "world_probabilities"]


def scene_index(agent: Any) -> Tensor:
    """long [N]: the scene of each agent (``agent.batch``; zeros for a single scene)."""
    batch = getattr(agent, "batch", None)
    if batch is not None:
        return batch
    return torch.zeros(agent.num_nodes, dtype=torch.long, device=agent.pos.device)


def num_scenes(data: Any) -> int:
    """B, the scenes of ``data`` (a batch's ``num_graphs``; 1 for a single scene). No host sync."""
    return int(getattr(data, "num_graphs", 1) or 1)


def scored_agents(agent: Any) -> Tensor:
    """bool [N]: the scored agents (``is_scored``, or the focal one)."""
    scored = getattr(agent, "is_scored", None)
    focal = agent.is_focal.bool()
    return focal if scored is None else scored.bool() | focal


def first_of_scene(scene: Tensor, count: int) -> Tensor:
    """long [B]: the index of the first agent of each of the ``count`` scenes (N where a scene has
    no agent)."""
    n = scene.numel()
    out = torch.full((count,), n, dtype=torch.long, device=scene.device)
    return out.scatter_reduce(0, scene, torch.arange(n, device=scene.device), "amin")


def world_probabilities(prob: Tensor, scene: Tensor, weight: Tensor, count: int) -> Tensor:
    """[B, K] one probability per world and scene: the mean of ``prob`` [N, K] over the agents with
    ``weight`` (bool [N], e.g. the scored ones) of each scene.

    For the joint decoder every agent of a scene holds the same probabilities (its world
    probabilities), so this is them; for a single-agent (marginal) model it reads mode k of every
    agent as world k, with the scored agents' mean probability.
    """
    w = weight.to(prob.dtype)
    total = prob.new_zeros(count, prob.shape[1]).index_add(0, scene, prob * w[:, None])
    agents = prob.new_zeros(count).index_add(0, scene, w)
    return total / agents.clamp(min=1.0)[:, None]
