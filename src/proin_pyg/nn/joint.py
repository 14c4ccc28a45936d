"""The joint (multi-world) decoder: mode k of every agent of a scene is one world.

On top of the single-agent :class:`~proin_pyg.nn.heads.Decoder` (K residual branches, M2A_m, K
trajectory MLPs, score head), after M2A_m:

* **W2W** (mode-to-mode within a world): an A2A-style interaction block G
  among the scene's mode nodes of the same index k. Its edges are the agent->agent edges (within the
  A2A radius, 100 m) repeated per k: edge j -> i becomes j·K + k -> i·K + k, with the same relative
  position (source minus target position at T). Mode k of agent i thus attends over mode k of its
  neighbours only (docs/choices.md, "joint decoder").
* **World score**: the inputs of the score head (trajectory offsets and mode features, as in
  :class:`~proin_pyg.nn.heads.ScoreHead`) averaged over the scene's scored agents for each k, one
  logit per (scene, world); the softmax over K (in :class:`~proin_pyg.nn.proin.ProIn`) gives the
  world probabilities. Every agent of a scene carries its scene's logits, so the network's output
  keeps its shapes (logits / prob [H, N, K], equal rows within a scene).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional, Union

import torch
from torch import Tensor, nn

from .heads import Decoder, DetachScores
from .interaction import InteractionBlock

__all__ = ["JointDecoder", "WorldGraph", "mode_mode_edges", "scene_mean", "world_graph"]


class WorldGraph(NamedTuple):
    """What the joint decoder needs besides the single-agent decoder's inputs.

    Attributes:
        edge_index: long [2, E·K] mode -> mode edges (mode node i·K + k, agent-major).
        edge_attr: [E·K, 2] source minus target position at T.
        scene: long [N] scene of each agent.
        scored: bool [N] agents pooled into the world score.
        num_scenes: B.
    """

    edge_index: Tensor
    edge_attr: Tensor
    scene: Tensor
    scored: Tensor
    num_scenes: int


def mode_mode_edges(edge_index: Tensor, edge_attr: Tensor, num_modes: int) -> tuple[Tensor, Tensor]:
    """Agent edges j -> i repeated per mode: j·K + k -> i·K + k for k = 0..K−1 (edge-major).

    Shapes: [2, E], [E, A] -> [2, E·K], [E·K, A].
    """
    c = torch.arange(num_modes, device=edge_index.device)
    ei = (edge_index[:, :, None] * num_modes + c).reshape(2, -1)
    return ei, edge_attr.repeat_interleave(num_modes, dim=0)


def world_graph(a2a_index: Tensor, a2a_attr: Tensor, scene: Tensor, scored: Tensor,
                num_scenes: int, num_modes: int) -> WorldGraph:
    """The :class:`WorldGraph` from the agent->agent edges [2, E] / [E, 2] of a batch."""
    ei, attr = mode_mode_edges(a2a_index, a2a_attr, num_modes)
    return WorldGraph(ei, attr, scene, scored, num_scenes)


def scene_mean(x: Tensor, scene: Tensor, weight: Tensor, num_scenes: int) -> Tensor:
    """Mean of ``x`` [N, ...] over the agents with ``weight`` (bool [N]) of each scene: [B, ...]
    (zeros for a scene without such an agent)."""
    w = weight.to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
    total = x.new_zeros(num_scenes, *x.shape[1:]).index_add(0, scene, x * w)
    count = x.new_zeros(num_scenes).index_add(0, scene, weight.to(x.dtype))
    return total / count.clamp(min=1.0).view(-1, *([1] * (x.dim() - 1)))


class JointDecoder(Decoder):
    """A :class:`~proin_pyg.nn.heads.Decoder` whose K modes are K worlds of the scene.

    Args:
        hidden, num_modes, future_steps, m2a_layers, zero_init, detach_scores, conv: as for
            :class:`~proin_pyg.nn.heads.Decoder`.
        world_layers: layers of the mode-mode interaction (W2W), >= 1.
    """

    def __init__(self, hidden: int, num_modes: int, future_steps: int, m2a_layers: int,
                 zero_init: bool = False, detach_scores: Union[DetachScores, bool] = "none",
                 conv: Union[str, Callable[..., nn.Module], None] = None, world_layers: int = 1) -> None:
        super().__init__(hidden, num_modes, future_steps, m2a_layers, zero_init, detach_scores, conv)
        self.num_modes = num_modes
        self.w2w = InteractionBlock(world_layers, hidden, hidden, hidden, zero_init=zero_init, conv=conv)

    def forward(self, a: Tensor, pos: Tensor, lane: Tensor, l2m_index: Tensor,  # type: ignore[override]
                l2m_attr: Tensor, return_attention: bool = False, copies: int = 1,
                world: Optional[WorldGraph] = None) -> tuple[Tensor, Tensor, Optional[list[Tensor]]]:
        """
        Args:
            a, pos, lane, l2m_index, l2m_attr, return_attention, copies: as for
                :meth:`Decoder.forward`.
            world: the batch's :class:`WorldGraph` (required).

        Returns:
            traj [N, K, F, 2]; logits [N, K], the world logits of each agent's scene (equal rows
            within a scene); M2A_m weights (list of [E·copies, H]) or None.
        """
        if world is None:
            raise ValueError("the joint decoder needs the batch's WorldGraph")
        modes = self.branches(a)
        weights = None
        if self.m2a_m is not None:
            modes, weights = self.m2a_m(lane, modes, l2m_index, l2m_attr, return_attention, copies)
        modes, _ = self.w2w(modes, modes, world.edge_index, world.edge_attr)
        traj = self.traj(modes, pos)
        offsets, modes = self.score_inputs(traj, pos, modes)
        n, k = offsets.shape[:2]
        pooled_off = scene_mean(offsets, world.scene, world.scored, world.num_scenes)  # [B, K, F, 2]
        pooled_modes = scene_mean(modes.view(n, k, -1), world.scene, world.scored, world.num_scenes)
        world_logits = self.score(pooled_off, pooled_modes.reshape(world.num_scenes * k, -1))  # [B, K]
        return traj, world_logits[world.scene], weights
