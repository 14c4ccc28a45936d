"""Agent and map encoders (§III-C)."""
from __future__ import annotations

from typing import Callable, Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .interaction import InteractionBlock
from .laneconv import LaneConvs
from .mlp import MLP


class AgentEncoder(nn.Module):
    """Single-layer LSTM over the T history steps, all T outputs combined by one Linear.

    Per step input: (dx, dy, valid), plus a learnable type embedding when ``num_agent_types > 0``.
    Output: ReLU(LayerNorm(Linear(concat_t h_t))).

    Args:
        hist_steps: T.
        hidden: d_a (128).
        num_agent_types: size of the type vocabulary; 0 disables the embedding.
        type_dim: size of the type embedding.
    """

    def __init__(self, hist_steps: int, hidden: int = 128, num_agent_types: int = 0,
                 type_dim: int = 16) -> None:
        super().__init__()
        self.hist_steps = hist_steps
        self.type_embed = nn.Embedding(num_agent_types, type_dim) if num_agent_types > 0 else None
        in_dim = 3 + (type_dim if self.type_embed is not None else 0)
        self.lstm = nn.LSTM(in_dim, hidden, num_layers=1, batch_first=True)
        self.fc = nn.Linear(hist_steps * hidden, hidden)
        self.norm = nn.LayerNorm(hidden)

    def forward(self, x: Tensor, agent_type: Optional[Tensor] = None) -> Tensor:
        """
        Args:
            x: [N, T, 3] per-step (dx, dy, valid).
            agent_type: long [N]; required when the type embedding is enabled.

        Returns:
            [N, hidden].
        """
        n, t, _ = x.shape
        if t != self.hist_steps:
            raise ValueError(f"expected {self.hist_steps} history steps, got {t}")
        if self.type_embed is not None:
            if agent_type is None:
                raise ValueError("agent types are required (num_agent_types > 0)")
            x = torch.cat([x, self.type_embed(agent_type)[:, None].expand(n, t, -1)], -1)
        out, _ = self.lstm(x)  # [N, T, hidden]
        return F.relu(self.norm(self.fc(out.reshape(n, -1))))


class MapEncoder(nn.Module):
    """Lane-node encoder: three input MLPs, agent->lane fusion, then LaneConv layers.

    Input MLPs (Linear -> LayerNorm -> ReLU -> Linear) on the centre (Cx, Cy), the shape (Δx, Δy)
    and the ``lane_attr_dim`` attribute columns; their sum goes through ReLU. Nearby agents are fused
    in with :class:`InteractionBlock` on ('agent', 'to', 'lane') edges (skipped when
    ``fusion_layers == 0``), then ``num_layers`` :class:`LaneConv` layers.

    Args:
        hidden: lane feature size.
        lane_attr_dim: A, number of attribute columns after (Δx, Δy, Cx, Cy).
        num_relations: R lane relations (see :func:`~proin_pyg.nn.laneconv.lane_relations`).
        agent_channels: agent feature size.
        num_layers: LaneConv layers (3).
        fusion_layers: interaction layers for the agent->lane fusion (1).
        conv: the fusion's layer factory (:class:`InteractionBlock`; ``None``: InteractionConv).
    """

    def __init__(self, hidden: int = 128, lane_attr_dim: int = 4, num_relations: int = 8,
                 agent_channels: int = 128, num_layers: int = 3, fusion_layers: int = 1,
                 conv: Union[str, Callable[..., nn.Module], None] = None) -> None:
        super().__init__()
        self.lane_attr_dim = lane_attr_dim
        self.centre = MLP(2, hidden, hidden)
        self.shape = MLP(2, hidden, hidden)
        self.attr = MLP(lane_attr_dim, hidden, hidden) if lane_attr_dim > 0 else None
        self.fusion = (InteractionBlock(fusion_layers, agent_channels, hidden, hidden, conv=conv)
                       if fusion_layers > 0 else None)
        self.convs = LaneConvs(num_layers, hidden, num_relations)

    def forward(self, lane_x: Tensor, agent_feat: Tensor, a2l_index: Tensor, a2l_attr: Tensor,
                lane_index: Tensor, lane_type: Tensor, return_attention: bool = False
                ) -> tuple[Tensor, list[Tensor]]:
        """
        Args:
            lane_x: [L, 4 + A] (Δx, Δy, Cx, Cy, attributes).
            agent_feat: [N, agent_channels].
            a2l_index: long [2, E] agent -> lane edges; a2l_attr: [E, 2].
            lane_index, lane_type: the typed lane relations [2, E_l], [E_l] from
                :func:`~proin_pyg.nn.laneconv.stack_relations`.
            return_attention: also return the fusion weights.

        Returns:
            lane features [L, hidden] and the fusion attention weights (list of [E, hidden]).
        """
        m = self.lane_inputs(lane_x)
        weights: list[Tensor] = []
        if self.fusion is not None:
            m, weights = self.fusion(agent_feat, m, a2l_index, a2l_attr, return_attention)
        return self.convs(m, lane_index, lane_type), weights

    def lane_inputs(self, lane_x: Tensor) -> Tensor:
        """ReLU of the three input MLPs' sum, per lane: [L, 4 + A] -> [L, hidden] (rows independent)."""
        if lane_x.size(1) != 4 + self.lane_attr_dim:
            raise ValueError(f"lane x has {lane_x.size(1)} columns, expected {4 + self.lane_attr_dim}")
        m = self.centre(lane_x[:, 2:4]) + self.shape(lane_x[:, 0:2])
        if self.attr is not None:
            m = m + self.attr(lane_x[:, 4:])
        return F.relu(m)
