"""LaneConv: LaneGCN's multi-relation lane graph convolution with its fuse block (paper §III-C).

For lane i with features x_i and R relations r (pre_d, suc_d for each dilation d, left, right):

    y_i   = W_self x_i + Σ_r W_r Σ_{j: (j -> i) ∈ E_r} x_j        (sum aggregation, root weight)
    out_i = ReLU(x_i + Norm(Linear(ReLU(Norm(y_i)))))

W_self and W_1 ... W_R are the column blocks of one bias-free Linear on [x_i, agg_1, ..., agg_R].
This module is the definition and imports no backend: ``FusedLaneConv`` and ``FusedLaneConvs`` in
:mod:`proin_pyg.nn.kernels` override ``forward`` through the hook documented on each class
(docs/performance.md).
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing

from .sums import index_sum
from .mlp import make_norm


def lane_relations(dilations: Sequence[int]) -> list[str]:
    """Relation names for the given dilations: ``pre_d``, ``suc_d`` for each d, then left, right."""
    return [f"{k}_{d}" for d in dilations for k in ("pre", "suc")] + ["left", "right"]


def stack_relations(edge_index_dict: Mapping[str, Tensor], relations: Sequence[str]
                    ) -> tuple[Tensor, Tensor]:
    """Merge per-relation lane edges into one typed edge list (as PyG's ``RGCNConv`` takes it).

    Args:
        edge_index_dict: relation name -> long [2, E_r]; missing relations contribute no edges.
        relations: the R relation names, in the order the layer's weights expect.

    Returns:
        edge_index long [2, ΣE_r] (source lane, target lane) and edge_type long [ΣE_r] (r).
    """
    device = next((ei.device for ei in edge_index_dict.values()), torch.device("cpu"))
    parts, types = [], []
    for r, name in enumerate(relations):
        ei = edge_index_dict.get(name)
        if ei is None or ei.size(1) == 0:
            continue
        parts.append(ei)
        types.append(torch.full((ei.size(1),), r, dtype=torch.long, device=device))
    if not parts:
        return (torch.empty(2, 0, dtype=torch.long, device=device),
                torch.empty(0, dtype=torch.long, device=device))
    return torch.cat(parts, 1), torch.cat(types)


def concat_relations(edges: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    """:func:`stack_relations` of one edge list per relation, in weight order (empty ones
    included): no test of a size, so it exports for any edge count.

    Shapes: R x long [2, E_r] -> edge_index [2, ΣE_r], edge_type [ΣE_r].
    """
    if not edges:
        return torch.empty(2, 0, dtype=torch.long), torch.empty(0, dtype=torch.long)
    types = [torch.full((ei.size(1),), r, dtype=torch.long, device=ei.device)
             for r, ei in enumerate(edges)]
    return torch.cat(list(edges), 1), torch.cat(types)


class LaneConv(MessagePassing):
    """One LaneConv layer over R lane relations.

    Args:
        channels: lane feature size C.
        num_relations: R (see :func:`lane_relations`).
        norm: ``"layer"``, ``"group"`` or ``"none"``; ``"group"`` with one group is LaneGCN's.
        num_groups: groups for ``norm="group"``.

    Backend hook: a subclass computing y another way (``FusedLaneConv``) overrides :meth:`forward`
    only; it may read ``lin`` (the bias-free [W_self W_1 .. W_R] Linear, weight [C, (R+1)·C]),
    ``channels`` and ``num_relations``, and hands y [L, C] to :meth:`fuse_block`.
    """

    def __init__(self, channels: int, num_relations: int, norm: str = "layer",
                 num_groups: int = 1) -> None:
        super().__init__(aggr="sum", node_dim=0)
        self.channels, self.num_relations = channels, num_relations
        self.lin = nn.Linear((num_relations + 1) * channels, channels, bias=False)  # [W_self W_1..W_R]
        self.norm1 = make_norm(norm, channels, num_groups)
        self.lin2 = nn.Linear(channels, channels, bias=False)
        self.norm2 = make_norm(norm, channels, num_groups)

    def forward(self, x: Tensor, edge_index: Tensor, edge_type: Tensor) -> Tensor:
        """
        Args:
            x: [L, C] lane features.
            edge_index: long [2, E] (source lane j, target lane i); edge_type: long [E] relation r
                (:func:`stack_relations`).

        Returns:
            [L, C].
        """
        num_lanes, r_count = x.size(0), self.num_relations
        # Σ_{j ∈ N_r(i)} x_j for every (lane i, relation r), in row i·R + r of a [L·R, C] table
        slot = torch.stack([edge_index[0], edge_index[1] * r_count + edge_type])
        agg = self.propagate(slot, x=(x, None), size=(num_lanes, num_lanes * r_count))
        y = self.lin(torch.cat([x, agg.view(num_lanes, r_count * self.channels)], 1))
        return self.fuse_block(y, x)

    def message(self, x_j: Tensor) -> Tensor:
        return x_j

    def aggregate(self, inputs: Tensor, index: Tensor, ptr: Optional[Tensor] = None,
                  dim_size: Optional[int] = None) -> Tensor:
        """The sum over each target's messages as ``index_add_`` (:func:`~proin_pyg.nn.sums.index_sum`:
        exports as ONNX ScatterND); [E, C] -> [dim_size, C]."""
        return index_sum(inputs, index, dim_size)

    def fuse_block(self, y: Tensor, x: Tensor) -> Tensor:
        """LaneGCN's fuse block: ReLU(x + Norm(Linear(ReLU(Norm(y))))). Part of the backend hook."""
        return F.relu(x + self.norm2(self.lin2(F.relu(self.norm1(y)))))


class LaneConvs(nn.ModuleList):
    """A stack of :class:`LaneConv` layers on one lane graph: [L, C] -> [L, C]. Backend hook
    (``FusedLaneConvs``): the layers, as this list, and their own hook."""

    def __init__(self, num_layers: int, channels: int, num_relations: int) -> None:
        super().__init__(LaneConv(channels, num_relations) for _ in range(num_layers))

    def forward(self, x: Tensor, edge_index: Tensor, edge_type: Tensor) -> Tensor:
        for conv in self:
            x = conv(x, edge_index, edge_type)
        return x
