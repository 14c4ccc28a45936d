"""LaneConv: LaneGCN's multi-relation lane graph convolution with its fuse block.

    y   = W_self x + Σ_r W_r (Σ_{j: (j -> i) ∈ E_r} x_j)
    out = ReLU(x + Norm(Linear(ReLU(Norm(y)))))

The fast path applies every W_r first, as one GEMM x [W_1 ... W_R]^T -> [L, R*C] for the
relations whose edges start at most lanes (pre/suc), and as x[S_r] W_r^T on just the source lanes
S_r of the others (left/right); it then sums the rows W_r x_j over all relations' edges with
sparse products: only x is kept for the backward pass, not the R aggregated copies [L, R*C] that
Linear-after-sum would save.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing

from .mlp import make_norm
from .sparse import LaneAdjacency


def lane_relations(dilations: Sequence[int]) -> list[str]:
    """Relation names for the given dilations: ``pre_d``, ``suc_d`` for each d, then left, right."""
    return [f"{k}_{d}" for d in dilations for k in ("pre", "suc")] + ["left", "right"]


def stack_relations(edge_index_dict: Mapping[str, Tensor], relations: Sequence[str],
                    num_nodes: int) -> Tensor:
    """Merge per-relation lane edges into one index for :class:`LaneConv`.

    Args:
        edge_index_dict: relation name -> long [2, E_r]; missing relations contribute no edges.
        relations: the R relation names, in the order the layer's weights expect.
        num_nodes: L (documents the index range; the index itself does not need it).

    Returns:
        long [2, ΣE_r]: row 0 the source lane, row 1 ``target * R + r``.
    """
    r_count = len(relations)
    device = next((ei.device for ei in edge_index_dict.values()), torch.device("cpu"))
    parts = []
    for r, name in enumerate(relations):
        ei = edge_index_dict.get(name)
        if ei is None or ei.numel() == 0:
            continue
        parts.append(torch.stack([ei[0], ei[1] * r_count + r]))
    if not parts:
        return torch.empty(2, 0, dtype=torch.long, device=device)
    return torch.cat(parts, 1)


class LaneConv(MessagePassing):
    """One LaneConv layer over R lane relations.

    Args:
        channels: lane feature size C.
        num_relations: R (see :func:`lane_relations`).
        norm: ``"layer"``, ``"group"`` or ``"none"``; ``"group"`` with one group is LaneGCN's.
        num_groups: groups for ``norm="group"``.
    """

    def __init__(self, channels: int, num_relations: int, norm: str = "layer",
                 num_groups: int = 1) -> None:
        super().__init__(aggr="sum", node_dim=0)
        self.channels, self.num_relations = channels, num_relations
        self.lin = nn.Linear((num_relations + 1) * channels, channels, bias=False)
        self.norm1 = make_norm(norm, channels, num_groups)
        self.lin2 = nn.Linear(channels, channels, bias=False)
        self.norm2 = make_norm(norm, channels, num_groups)

    def forward(self, x: Tensor, stacked_index: Tensor, adjacency: LaneAdjacency | None = None,
                fast: bool = True) -> Tensor:
        """
        Args:
            x: [L, C] lane features.
            stacked_index: long [2, E] from :func:`stack_relations` with the same relation order.
            adjacency: the CSR operator of ``stacked_index`` (built if None; share it across layers).
            fast: CSR sparse products (default); False uses ``propagate`` (reference).

        Returns:
            [L, C].
        """
        num_lanes, r_count, c = x.size(0), self.num_relations, self.channels
        w = self.lin.weight  # [C, (R+1) C]: W_self, then W_1 ... W_R
        if fast:
            if adjacency is None:
                adjacency = LaneAdjacency(stacked_index, num_lanes, r_count)
            w_rel = w[:, c:].view(c, r_count, c)  # [C_out, R, C_in]
            dense_rel = adjacency.dense_relations
            dense = None
            if dense_rel:  # [W_d; ...] x in one GEMM: [L, D*C], row-major (lane, relation) blocks
                w_dense = w_rel[:, dense_rel].transpose(0, 1).reshape(len(dense_rel) * c, c)
                dense = F.linear(x, w_dense).view(num_lanes * len(dense_rel), c)
            sparse = [F.linear(x.index_select(0, lanes), w_rel[:, r]) for r, lanes in
                      adjacency.sparse_sources]
            agg = adjacency.propagate(dense, torch.cat(sparse) if sparse else None)
            y = F.linear(x, w[:, :c])
            if agg is not None:
                y = y + agg
        else:
            agg = self.propagate(stacked_index, x=(x, None), size=(num_lanes, num_lanes * r_count))
            y = F.linear(x, w[:, :c]) + F.linear(agg.view(num_lanes, r_count * c), w[:, c:])
        y = self.norm2(self.lin2(F.relu(self.norm1(y))))
        return F.relu(y + x)

    def message(self, x_j: Tensor) -> Tensor:
        return x_j
