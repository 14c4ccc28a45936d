"""Fused kernel of :class:`~proin_pyg.nn.laneconv.LaneConv`: same parameters, same values
(tested against the reference, tests/test_kernels.py).

The reference sums x_j per (lane, relation) and applies [W_self W_1 .. W_R] to the [L, (R+1)C]
concatenation, which autograd keeps for the backward pass. Here every W_r is applied first, as one
GEMM x [W_1 ... W_R]^T -> [L, D*C] for the relations whose edges start at most lanes (pre/suc),
and as x[S_r] W_r^T on just the source lanes S_r of the others (left/right); the rows W_r x_j are
then summed over all relations' edges by sparse products (:class:`~.sparse.LaneAdjacency`, built
once per stack of layers): only x is kept for the backward pass. :class:`FusedLaneConv` and
:class:`FusedLaneConvs` are the fused twins of the layer and of the stack.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..laneconv import LaneConv, LaneConvs
from .base import use_fused
from .sparse import LaneAdjacency


def adjacency(x: Tensor, edge_index: Tensor, edge_type: Tensor, num_relations: int
              ) -> LaneAdjacency:
    """The sparse operators of a typed lane graph with L = x.size(0) lanes."""
    stacked = torch.stack([edge_index[0], edge_index[1] * num_relations + edge_type])
    return LaneAdjacency(stacked, x.size(0), num_relations)


def lane_conv(conv: LaneConv, x: Tensor, edge_index: Tensor, edge_type: Tensor,
              adj: LaneAdjacency | None = None) -> Tensor:
    """y = W_self x + Σ_r W_r Σ_{j ∈ N_r(i)} x_j [L, C] (before the fuse block)."""
    if adj is None:
        adj = adjacency(x, edge_index, edge_type, conv.num_relations)
    num_lanes, r_count, c = x.size(0), conv.num_relations, conv.channels
    w = conv.lin.weight  # [C, (R+1) C]: W_self, then W_1 ... W_R
    w_rel = w[:, c:].view(c, r_count, c)  # [C_out, R, C_in]
    dense = None
    if adj.dense_relations:  # [W_d; ...] x in one GEMM: [L, D*C], row-major (lane, relation)
        d = adj.dense_relations
        w_dense = w_rel[:, d].transpose(0, 1).reshape(len(d) * c, c)
        dense = F.linear(x, w_dense).view(num_lanes * len(d), c)
    sparse = [F.linear(x.index_select(0, lanes), w_rel[:, r]) for r, lanes in adj.sparse_sources]
    agg = adj.propagate(dense, torch.cat(sparse) if sparse else None)
    y = F.linear(x, w[:, :c])
    return y if agg is None else y + agg


def lane_convs(convs: Sequence[LaneConv], x: Tensor, edge_index: Tensor, edge_type: Tensor
               ) -> Tensor:
    """A stack of LaneConv layers sharing one :class:`LaneAdjacency`."""
    adj = adjacency(x, edge_index, edge_type, convs[0].num_relations)
    for conv in convs:
        x = conv.fuse_block(lane_conv(conv, x, edge_index, edge_type, adj), x)
    return x


class FusedLaneConv(LaneConv):
    """:class:`~proin_pyg.nn.laneconv.LaneConv` through :func:`lane_conv`; same parameters.
    ``backend``: ``"fused"``, or ``"auto"`` (the reference ``forward`` off the CPU)."""

    backend = "fused"

    def forward(self, x: Tensor, edge_index: Tensor, edge_type: Tensor) -> Tensor:
        if not use_fused(self.backend, x):
            return super().forward(x, edge_index, edge_type)
        return self.fuse_block(lane_conv(self, x, edge_index, edge_type), x)


class FusedLaneConvs(LaneConvs):
    """:class:`~proin_pyg.nn.laneconv.LaneConvs` through :func:`lane_convs` (one adjacency for
    the stack). Supports the stacks of :class:`LaneConv` layers (or their twin)."""

    backend = "fused"

    @classmethod
    def supports(cls, convs: LaneConvs) -> bool:
        return all(type(conv) in (LaneConv, FusedLaneConv) for conv in convs)

    def forward(self, x: Tensor, edge_index: Tensor, edge_type: Tensor) -> Tensor:
        if len(self) and use_fused(self.backend, x):
            return lane_convs(list(self), x, edge_index, edge_type)
        return super().forward(x, edge_index, edge_type)
