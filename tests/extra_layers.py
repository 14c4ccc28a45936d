"""A new interaction layer G in one file, as docs/extending.md describes: each target averages
messages from its sources, then a residual update. Used by tests/test_backends.py, in a network
built with ``ProIn(interaction_layer="extra_layers.MeanConv")`` (tests/ is on the path)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import degree


class MeanConv(MessagePassing):
    """out_i = ReLU(a_i + W_o [mean_j ReLU(W_m [m_j, Δd_ij]), a_i]); attention: 1 / deg(i)."""

    def __init__(self, src_channels: int, dst_channels: int, hidden: int = 128,
                 edge_dim: int = 2) -> None:
        super().__init__(aggr="mean", node_dim=0)
        self.message_lin = nn.Linear(src_channels + edge_dim, hidden)
        self.out_lin = nn.Linear(hidden + dst_channels, dst_channels)

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        agg = self.propagate(edge_index, x=(x_src, None), edge_attr=edge_attr,
                             size=(x_src.size(0), x_dst.size(0)))
        out = F.relu(x_dst + self.out_lin(torch.cat([agg, x_dst], -1)))
        if not return_attention:
            return out
        deg = degree(edge_index[1], x_dst.size(0), dtype=x_dst.dtype).clamp(min=1)
        return out, deg.reciprocal().index_select(0, edge_index[1]).unsqueeze(1)

    def message(self, x_j: Tensor, edge_attr: Tensor) -> Tensor:
        return F.relu(self.message_lin(torch.cat([x_j, edge_attr], -1)))
