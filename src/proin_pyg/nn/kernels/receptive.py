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


def lane_levels(needed: Tensor, lane_index: Tensor, hops: int) -> Tensor:
    """long [L]: how many of the sets S_0 ⊇ S_1 ⊇ ... ⊇ S_hops = ``needed`` (bool [L]) hold each
    lane (lane ∈ S_l ⟺ level > l), S_{l-1} = S_l ∪ sources of the edges into S_l (``lane_index``
    [2, E], all relations). One hop: a source's level is at least its targets' level − 1 (a
    gather and a scatter max, no host synchronisation)."""
    src, dst = lane_index[0], lane_index[1]
    levels = needed.long().mul_(hops + 1)
    for _ in range(hops):
        levels.scatter_reduce_(0, src, levels.index_select(0, dst).sub_(1), "amax")
    return levels


def lane_sets(needed: Tensor, lane_index: Tensor, hops: int) -> list[Tensor]:
    """Bool masks [L]: S_0 ⊇ S_1 ⊇ ... ⊇ S_hops = ``needed`` (:func:`lane_levels`)."""
    levels = lane_levels(needed, lane_index, hops)
    return [levels > level for level in range(hops + 1)]


def set_sizes(levels: Tensor, hops: int) -> list[int]:
    """|S_0|, ..., |S_hops| of :func:`lane_levels`' ``levels`` (one host synchronisation)."""
    counts = torch.bincount(levels, minlength=hops + 2)  # lanes per level 0 .. hops + 1
    return counts.flip(0).cumsum(0).flip(0)[1:].tolist()


class NestedRows(NamedTuple):
    """The lanes of S_0 numbered so that every S_l is a prefix of the rows (S_n first, then
    S_{n-1} minus S_n, ...; by lane id within each), and the gather plan of the LaneConv layers.

    Layer l's input x holds the rows of S_{l-1}, its output those of S_l: the target rows
    0..|S_l|-1 are rows of x too, and every source of an edge into S_l is a row of x. Over
    ``[0; x]`` (row 0 a zero row, row i + 1 = x[i]) the layer's input to its Linear, the
    reference's ``cat[x, Σ_{j ∈ N_r(i)} x_j for r = 1..R]``, is one row selection: ``table``
    holds, per target row i and slot s (0: i itself, r: relation r), the row of the slot's first
    source (0: none), and the slots with more edges add the others (``extra_*``, in the
    reference's edge order).

    Attributes:
        order: long [|S_0|] lane id of each row.
        rank: long [L] row of each lane (−1 outside S_0).
        sizes: |S_0|, ..., |S_n|.
        table: long [|S_1| · (R+1)], row ``i·(R+1) + s``.
        extra_slot, extra_src: long [X] the flat slot of each further edge (sorted) and its
            source row in ``[0; x]``.
        extra_counts: per layer l = 1..n, the further edges into S_l (a prefix of ``extra_*``).
    """

    order: Tensor
    rank: Tensor
    sizes: list[int]
    table: Tensor
    extra_slot: Tensor
    extra_src: Tensor
    extra_counts: list[int]


def nested_rows(levels: Tensor, sizes: list[int], lane_index: Tensor, lane_type: Tensor,
                num_relations: int) -> NestedRows:
    """:class:`NestedRows` of the lane sets S_0 ⊇ ... ⊇ S_n given by ``levels`` [L] (lane ∈ S_l ⟺
    level > l: :func:`lane_levels`) with ``sizes`` their sizes (:func:`set_sizes`), over the typed
    lane edges ``lane_index`` [2, E], ``lane_type`` [E]."""
    # row selections (index_select), not advanced indexing: 3x less per call on these sizes
    slots, device = num_relations + 1, levels.device
    order = torch.sort(levels, descending=True, stable=True).indices[:sizes[0]]
    rank = torch.full_like(levels, -1).index_put_((order,), torch.arange(sizes[0], device=device))
    into = (levels.index_select(0, lane_index[1]) > 1).nonzero().squeeze(1)  # the edges into S_1
    key = rank.index_select(0, lane_index[1].index_select(0, into)).mul_(slots)
    key = key.add_(lane_type.index_select(0, into)).add_(1)  # target row · (R+1) + 1 + relation
    _, by_slot = torch.sort(key.int() if sizes[0] * slots < 2**31 else key, stable=True)
    slot = key.index_select(0, by_slot)
    src = rank.index_select(0, lane_index[0].index_select(0, into.index_select(0, by_slot))).add_(1)
    first = torch.ones_like(slot, dtype=torch.bool)
    first[1:] = slot[1:] != slot[:-1]
    table = torch.zeros(sizes[1] * slots, dtype=torch.long, device=device)
    table[::slots] = torch.arange(1, sizes[1] + 1, device=device)  # slot 0: the lane itself
    at = first.nonzero().squeeze(1)
    table.index_put_((slot.index_select(0, at),), src.index_select(0, at))
    at = first.logical_not_().nonzero().squeeze(1)  # the slots' further edges
    extra_slot, extra_src = slot.index_select(0, at), src.index_select(0, at)
    bounds = torch.tensor([t * slots for t in sizes[1:]], device=device)
    counts = torch.searchsorted(extra_slot, bounds).tolist()
    return NestedRows(order, rank, sizes, table, extra_slot, extra_src, counts)


def lane_conv_prefix(conv: LaneConv, x: Tensor, rows: NestedRows, layer: int) -> Tensor:
    """Layer ``layer`` (1..n) of the map encoder on the rows of S_{layer-1} (x [|S_{layer-1}|, C],
    :class:`NestedRows` order) -> its output [|S_layer|, C] at S_layer: LaneConv.forward's
    formula, the relation sums as the reference's, in its edge order."""
    t, slots, c = rows.sizes[layer], conv.num_relations + 1, conv.channels
    xz = torch.cat([x.new_zeros(1, c), x])
    inputs = xz.index_select(0, rows.table[:t * slots])  # [t·(R+1), C]: x_i, then the sums
    k = rows.extra_counts[layer - 1]
    if k:
        inputs.index_add_(0, rows.extra_slot[:k], xz.index_select(0, rows.extra_src[:k]))
    y = F.linear(inputs.view(t, slots * c), conv.lin.weight)
    return conv.fuse_block(y, x[:t])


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
    if l2a_index.size(1) == 0 and (l2m is None or l2m[0].size(1) == 0):
        return None  # no lane is read
    needed = torch.zeros(num_lanes, dtype=torch.bool, device=lane_x.device)
    needed[l2a_index[0]] = True
    if l2m is not None:
        needed[l2m[0][0]] = True
    convs = list(encoder.convs)
    levels = lane_levels(needed, lane_index, len(convs))
    sizes = set_sizes(levels, len(convs))
    if sum(sizes[1:]) > MAX_SHARE * len(convs) * num_lanes:
        return None  # (nearly) every lane is read: the whole fused encoder is as fast
    rows = nested_rows(levels, sizes, lane_index, lane_type, convs[0].num_relations)
    m = encoder.lane_inputs(lane_x.index_select(0, rows.order))
    if encoder.fusion is not None:
        into = (levels.index_select(0, a2l_index[1]) > 0).nonzero().squeeze(1)  # edges into S_0
        a2l = a2l_index.index_select(1, into)
        ei = torch.stack([a2l[0], rows.rank.index_select(0, a2l[1])])
        m, _ = encoder.fusion(agent_feat, m, ei, a2l_attr.index_select(0, into), False)
    for layer, conv in enumerate(convs, 1):
        m = lane_conv_prefix(conv, m, rows, layer)
    last = rows.rank
    l2a = torch.stack([last.index_select(0, l2a_index[0]), l2a_index[1]])
    l2m_out = None if l2m is None else (torch.stack([last.index_select(0, l2m[0][0]), l2m[0][1]]),
                                        l2m[1])
    return PrunedLanes(m, l2a, l2m_out)


__all__ = ["MAX_SHARE", "NestedRows", "PrunedLanes", "applies", "lane_conv_prefix", "lane_levels",
           "lane_sets", "needed_lanes_map_encoder", "nested_rows", "set_sizes"]
