"""The map encoder on the lanes the output reads only: fused inference (issue 25, batch-1 latency).

The network reads the lane features m only at the sources of the lane -> agent (and lane -> mode)
edges, the set S_n. A LaneConv layer's output at lane i depends on its input at i and at i's
neighbours over all relations; so the last of n layers needs its input on S_{n-1} = S_n ∪ N(S_n),
and so on down to S_0, the lanes whose input features and agent -> lane fusion are needed at all.
Every other lane's work cannot change ``traj`` or ``prob``: :func:`needed_lanes_map_encoder` skips
it (rows of a Linear and a LayerNorm are independent; the relation sums are the reference's
``index_add_`` over the same edges, in the same order). On an AV1 scene S_0 .. S_3 hold about
40 %, 35 %, 28 % and 20 % of the lanes (bench/README.md, "Batch-1 latency").

It runs where the stack of LaneConv layers runs fused (``fused``, or ``auto`` on a CPU), no
gradient is recorded and no attention weights are asked for (they are per a2l edge, over all lanes).
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..laneconv import LaneConv
from .base import use_fused
from .laneconv import FusedLaneConvs


#: prune where the layers' output rows |S_1| + ... + |S_n| are at most this share of n·L: with
#: (nearly) all lanes read, as on AV2's cropped maps, the transform-first fused LaneConv is ~5 %
#: faster than these row-wise layers (bench/README.md, "Batch-1 latency")
MAX_SHARE = 0.85


class PrunedLanes(NamedTuple):
    """What the stages after the map encoder read: m [S, hidden] at the needed lanes, and the
    lane -> agent / lane -> mode edges with their sources renumbered into m's rows."""

    m: Tensor
    l2a_index: Tensor
    l2m: Optional[tuple[Tensor, Tensor]]


def lane_sets(needed: Tensor, lane_index: Tensor, hops: int) -> list[Tensor]:
    """Bool masks [L]: S_0 ⊇ S_1 ⊇ ... ⊇ S_hops = ``needed``, S_{l-1} = S_l ∪ sources of the
    edges into S_l (``lane_index`` [2, E], all relations)."""
    sets = [needed]
    for _ in range(hops):
        wider = sets[-1].clone()
        wider[lane_index[0][sets[-1][lane_index[1]]]] = True
        sets.append(wider)
    return sets[::-1]


def _numbering(mask: Tensor) -> Tensor:
    """long [L]: the row of each lane among the lanes of ``mask`` (−1 outside it)."""
    return torch.cumsum(mask, 0).sub_(1).masked_fill_(~mask, -1)


def lane_conv_rows(conv: LaneConv, x: Tensor, keep: Tensor, src: Tensor, dst: Tensor,
                   edge_type: Tensor) -> Tensor:
    """``conv`` at some rows only: x [P, C] on the input lanes, keep long [T] (their rows in x),
    src long [E] (rows in x), dst long [E] (0..T-1) and edge_type [E] of every edge into the kept
    lanes -> [T, C], the layer's output at those lanes (LaneConv.forward's formula)."""
    t, r, c = keep.numel(), conv.num_relations, conv.channels
    agg = x.new_zeros(t * r, c).index_add_(0, dst * r + edge_type, x.index_select(0, src))
    x_keep = x.index_select(0, keep)
    w = conv.lin.weight  # [C, (R+1) C]: W_self, then W_1 ... W_R (no concatenated copy of x)
    y = torch.addmm(F.linear(x_keep, w[:, :c]), agg.view(t, r * c), w[:, c:].t())
    return conv.fuse_block(y, x_keep)


def applies(convs: nn.Module, lane_x: Tensor, return_attention: bool) -> bool:
    """Whether :func:`needed_lanes_map_encoder` stands in for the map encoder here."""
    return (not return_attention and not torch.is_grad_enabled() and isinstance(convs, FusedLaneConvs)
            and len(convs) > 0 and use_fused(convs.backend, lane_x))


def needed_lanes_map_encoder(encoder: nn.Module, lane_x: Tensor, agent_feat: Tensor,
                             a2l_index: Tensor, a2l_attr: Tensor, lane_index: Tensor,
                             lane_type: Tensor, l2a_index: Tensor,
                             l2m: Optional[tuple[Tensor, Tensor]]) -> Optional[PrunedLanes]:
    """:class:`~proin_pyg.nn.encoders.MapEncoder` (``encoder``) computed at the lanes the output
    reads: the sources of ``l2a_index`` [2, E] and of ``l2m`` ([2, E'], [E', 2]) when given.

    Shapes as ``MapEncoder.forward``. Returns None (run the whole encoder) where no lane is read,
    or nearly all are (:data:`MAX_SHARE`).
    Inputs are not modified.
    """
    num_lanes = lane_x.size(0)
    needed = torch.zeros(num_lanes, dtype=torch.bool, device=lane_x.device)
    needed[l2a_index[0]] = True
    if l2m is not None:
        needed[l2m[0][0]] = True
    if not bool(needed.any()):
        return None
    convs = list(encoder.convs)
    sets = lane_sets(needed, lane_index, len(convs))
    if int(torch.stack(sets[1:]).sum()) > MAX_SHARE * len(convs) * num_lanes:
        return None  # (nearly) every lane is read: the whole fused encoder is as fast
    rows = [_numbering(s) for s in sets]
    first = sets[0].nonzero().squeeze(1)
    m = encoder.lane_inputs(lane_x.index_select(0, first))
    if encoder.fusion is not None:
        into = sets[0][a2l_index[1]]
        ei = torch.stack([a2l_index[0][into], rows[0][a2l_index[1][into]]])
        m, _ = encoder.fusion(agent_feat, m, ei, a2l_attr[into], False)
    for layer, conv in enumerate(convs, 1):
        into = sets[layer][lane_index[1]]
        src, dst = lane_index[0][into], lane_index[1][into]
        keep = rows[layer - 1][sets[layer]]
        m = lane_conv_rows(conv, m, keep, rows[layer - 1][src], rows[layer][dst], lane_type[into])
    last = rows[-1]
    l2a = torch.stack([last[l2a_index[0]], l2a_index[1]])
    l2m_out = None if l2m is None else (torch.stack([last[l2m[0][0]], l2m[0][1]]), l2m[1])
    return PrunedLanes(m, l2a, l2m_out)


__all__ = ["MAX_SHARE", "PrunedLanes", "applies", "lane_conv_rows", "lane_sets", "needed_lanes_map_encoder"]
