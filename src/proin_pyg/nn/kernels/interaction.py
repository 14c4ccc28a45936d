"""Fused kernels of G (:class:`~proin_pyg.nn.interaction.InteractionConv`): same parameters, same
values (tested against the reference, tests/test_kernels.py), less work per edge on a CPU.
:class:`FusedInteractionConv` and :class:`FusedInteractionBlock` are the layers' fused twins; they
read the reference layer through its documented backend hook only.

What differs from the reference (docs/performance.md):

- φ2's first Linear is split over the concatenation [a_i W1, m_j, φ1(Δd)]: the a_i and m_j parts
  are computed once per node and gathered; W1 and φ1's last Linear are folded into φ2's blocks.
- φ2's last Linear is folded into W3 and into φ3's first Linear: g itself is never formed. The
  bias of g W3 is added after the sum (the weights of a target sum to 1).
- The edges are sorted by target once per block (:class:`~.sparse.EdgeSet`); gathers, scatters
  and their backward passes run as row selections and CSR products.
- With ``copies`` = K (the lane->mode stage), φ1 and the m_j part are computed once per
  lane->agent edge and shared by its K mode copies.
- Softmax: shifted by each target's own max (a segment max), normalised after the sum.
"""
from __future__ import annotations

import weakref
from typing import NamedTuple, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint as recompute_in_backward

from ..interaction import InteractionBlock, InteractionConv
from .base import use_fused
from .sparse import EdgeSet, shared_edge_set, spmm


class Folded(NamedTuple):
    """Weight products of the folded G ([h, *] matrices and [h] biases). ``dst_bias`` is φ2's
    first bias plus the folded φ1 bias, added once per target node instead of once per edge."""

    dst: Tensor
    dst_bias: Tensor
    src: Tensor
    edge: Tensor
    logit: Tensor
    logit_bias: Tensor
    value: Tensor
    value_bias: Tensor


_CACHE: "weakref.WeakKeyDictionary[InteractionConv, tuple[tuple, Tensor, Folded]]" = \
    weakref.WeakKeyDictionary()


def fold(conv: InteractionConv) -> Folded:
    """The products of ``conv``'s weights that the fused G uses.

    Formed on every call while autograd records. Otherwise (inference) reused while every input
    weight has the same storage, version counter and sum: an optimizer step bumps the version,
    and an in-place ``p.data`` edit (an EMA / SWA callback), which bumps no version counter,
    changes the sum. Saves batch-1 inference a dozen small matrix products per layer.
    """
    if torch.is_grad_enabled():
        return _fold(conv)
    params = _fold_inputs(conv)
    key = tuple((p.data_ptr(), p._version, p.dtype) for p in params)
    sums = torch.stack([p.sum() for p in params])  # no graph: autograd records nothing here
    hit = _CACHE.get(conv)
    if hit is not None and hit[0] == key and torch.equal(hit[1], sums):
        return hit[2]
    folded = _fold(conv)
    _CACHE[conv] = (key, sums, folded)
    return folded


#: the parameters :func:`_fold` reads: (submodule path, parameter name)
FOLD_INPUTS = ((("w1",), "weight"), (("w3",), "weight"), (("phi1", "lin2"), "weight"),
               (("phi1", "lin2"), "bias"), (("phi2", "lin1"), "weight"), (("phi2", "lin1"), "bias"),
               (("phi2", "lin2"), "weight"), (("phi2", "lin2"), "bias"), (("phi3", "lin1"), "weight"),
               (("phi3", "lin1"), "bias"))


def _fold_inputs(conv: InteractionConv) -> list[Tensor]:
    """The :data:`FOLD_INPUTS` of ``conv``, read from the modules' own dicts on every call (so a
    reassigned parameter or submodule is seen): ``nn.Module.__getattr__`` costs ~1.5 µs a name,
    ~25 µs a layer."""
    out = []
    for path, name in FOLD_INPUTS:
        mod = conv
        for part in path:
            mod = mod._modules[part]
        out.append(mod._parameters[name])
    return out


def _fold(conv: InteractionConv) -> Folded:
    """In float32 even under autocast: the products are exact to float32 and autocast casts them
    for each product (so a cached one serves autocast and plain calls alike)."""
    with torch.autocast(conv.w1.weight.device.type, enabled=False):
        h, s = conv.hidden, conv.src_channels
        w = conv.phi2.lin1.weight  # [h, 2h + S]: a-block, m-block, Δd-block
        w_e = w[:, h + s:]
        w_g, b_g = conv.phi2.lin2.weight, conv.phi2.lin2.bias
        l1 = conv.phi3.lin1
        return Folded(
            dst=w[:, :h] @ conv.w1.weight, dst_bias=torch.addmv(conv.phi2.lin1.bias, w_e,
                                                               conv.phi1.lin2.bias),
            src=w[:, h:h + s], edge=w_e @ conv.phi1.lin2.weight,
            logit=l1.weight @ w_g, logit_bias=torch.addmv(l1.bias, l1.weight, b_g),
            value=conv.w3.weight @ w_g, value_bias=conv.w3.weight @ b_g)


def interaction(conv: InteractionConv, x_src: Tensor, x_dst: Tensor, edge_index: Tensor,
                edge_attr: Tensor, return_attention: bool) -> tuple[Tensor, Optional[Tensor]]:
    """One layer: (a' [Nd, hidden] before the post block, α [E, hidden] in input order or None)."""
    edges = shared_edge_set(edge_index, x_src.size(0), x_dst.size(0))
    out, alpha = attend(conv, x_src, x_dst, edges, edges.sort(edge_attr), return_attention)
    return out, (edges.unsort(alpha) if alpha is not None else None)


def interaction_block(layers: Sequence[InteractionConv], x_src: Tensor, x_dst: Tensor,
                      edge_index: Tensor, edge_attr: Tensor, return_attention: bool,
                      copies: int) -> tuple[Tensor, list[Tensor]]:
    """:class:`~proin_pyg.nn.interaction.InteractionBlock` on one sorted :class:`EdgeSet` shared
    by its layers; with ``copies`` > 1 the repeated edges are never materialised per feature.

    With ``copies`` = K the K targets i·K + c of an edge's target i are K column blocks of one
    row per edge (:func:`attend` with ``copies``): every gather, max and sum runs on the E edges
    of ``edge_index`` with K·hidden columns. Where a layer recomputes chunks of edges in the
    backward pass (``recompute`` with more than ``chunk_edges`` repeated edges), the edges are
    repeated instead (:meth:`EdgeSet.repeat_targets`)."""
    base = shared_edge_set(edge_index, x_src.size(0), x_dst.size(0) // copies)
    attr = base.sort(edge_attr)  # per sorted edge; with copies, per group of K copies
    edges, order, wide = base, None, 1
    if copies > 1 and not any(layer.recompute and base.num_edges * copies > layer.chunk_edges
                              for layer in layers):
        wide = copies
    elif copies > 1:
        edges, rep = base.repeat_targets(copies)
        if return_attention:  # the weights in repeat_targets' (the reference's) edge order
            order = base.perm.index_select(0, rep) * copies + edges.dst % copies
    weights: list[Tensor] = []
    for layer in layers:
        out, alpha = attend(layer, x_src, x_dst, edges, attr, return_attention, wide)
        x_dst = layer.finish(out, x_dst)
        if alpha is not None:
            if order is not None:
                weights.append(torch.empty_like(alpha).index_copy_(0, order, alpha))
            else:  # [E·K, h] rows e·K + c, e in sorted order: the reference's order once unsorted
                weights.append(edges.unsort(alpha.view(edges.num_edges, -1)).view(alpha.shape))
    return x_dst, weights


def attend(conv: InteractionConv, x_src: Tensor, x_dst: Tensor, edges: EdgeSet, attr: Tensor,
           return_attention: bool, copies: int = 1) -> tuple[Tensor, Optional[Tensor]]:
    """a' = Σ_j α_ij g_ij W3 + a_i W2 on sorted edges; ``attr`` [E, 2] per sorted edge, or [G, 2]
    per group of ``edges.group_op``. α in sorted edge order.

    With ``copies`` = K, ``x_dst`` holds K rows i·K + c per target i of ``edges``, each attending
    over i's edges: the per-edge rows are [E·K, h] (row e·K + c), and α comes that way."""
    fw = fold(conv)
    chunked = conv.recompute and edges.num_edges * copies > conv.chunk_edges
    # fewer edges than targets (agent -> lane): the target part per edge, not per target
    per_edge = copies == 1 and not chunked and edges.num_edges < x_dst.size(0)
    dst_part = F.linear(edges.gather_dst(x_dst) if per_edge else x_dst, fw.dst, fw.dst_bias)  # [Nd or E, h]
    src_part: Optional[Tensor] = F.linear(x_src, fw.src)  # [Ns, h]
    edge_part = F.linear(conv.phi1.hidden(attr), fw.edge)  # [E or G, h]
    if edges.group_src is not None:  # groups share their source: add its part once per group
        edge_part = edge_part.add_(edges.gather_group_src(src_part))
        src_part = None
    elif copies > 1:  # the K copies of an edge share its source: add its part once per edge
        edge_part = edge_part.add_(edges.gather_src(src_part))
        src_part = None
    if chunked:
        out, alpha = _chunked(conv, src_part, dst_part, edge_part, edges, fw, return_attention)
    else:
        out, alpha = _softmax_sum(conv, src_part, dst_part, edge_part, edges, fw, return_attention,
                                  copies, per_edge)
    root = F.linear(x_dst, conv.w2.weight)
    return (out.add_(root) if not torch.is_grad_enabled() else out + root), alpha  # out: a fresh sum


def _chunked(conv: InteractionConv, src_part: Optional[Tensor], dst_part: Tensor,
             edge_part: Tensor, edges: EdgeSet, fw: Folded, return_attention: bool
             ) -> tuple[Tensor, Optional[Tensor]]:
    """:func:`_softmax_sum` over target ranges of ``chunk_edges`` edges, each checkpointed: only
    the per-node inputs are kept for backward, and at most one range's [E, hidden] activations
    exist at a time."""
    chunks = edges.chunks(conv.chunk_edges)
    # split, not sliced: the backward of a split is one concatenation, not a zero-filled
    # full-size gradient per slice
    dst_parts = dst_part.split([t1 - t0 for t0, t1, _ in chunks])
    if edges.group_op is None:
        edge_parts = edge_part.split([part.num_edges for _, _, part in chunks])
    else:
        edge_parts = [edge_part] * len(chunks)
    outs, alphas = [], []
    for (_, _, part), dst_chunk, edge_chunk in zip(chunks, dst_parts, edge_parts):
        args = (conv, src_part, dst_chunk, edge_chunk, part, fw, return_attention)
        if torch.is_grad_enabled():
            out, alpha = recompute_in_backward(_softmax_sum, *args, use_reentrant=False)
        else:
            out, alpha = _softmax_sum(*args)
        outs.append(out)
        alphas.append(alpha)
    return torch.cat(outs), (torch.cat(alphas) if return_attention else None)


def _softmax_sum(conv: InteractionConv, src_part: Optional[Tensor], dst_part: Tensor,
                 edge_part: Tensor, edges: EdgeSet, fw: Folded, return_attention: bool,
                 copies: int = 1, dst_per_edge: bool = False) -> tuple[Tensor, Optional[Tensor]]:
    """Σ_j e_ij v_ij / Σ_j e_ij with e = exp(logit − max over the target's own edges).

    ``dst_per_edge``: ``dst_part`` is [E, h], already per sorted edge (else [Nd, h], gathered).

    With ``copies`` = K (``src_part`` None, ``edge_part`` [E, h] per edge): target i's K rows
    of ``dst_part`` [Nd·K, h] are K column blocks of one [Nd, K·h] row, so every per-target
    gather, max and sum runs on the E edges with K·h columns; the per-edge rows [E·K, h] go
    through the norms and Linears; the result is [Nd·K, h] again."""
    h, inference = dst_part.size(1), not torch.is_grad_enabled()
    if copies > 1:
        pre = edges.gather_dst(dst_part.view(-1, copies * h)).view(-1, copies, h)
        pre = pre.add_(edge_part.unsqueeze(1)).view(-1, h)  # [E·K, h], row e·K + c; in place: a fresh gather
    else:
        pre = dst_part if dst_per_edge else edges.gather_dst(dst_part)
        if src_part is not None:
            pre.add_(edges.gather_src(src_part))
        pre.add_(spmm(edges.group_op, edge_part) if edges.group_op is not None else edge_part)
    hid = F.relu_(conv.phi2.norm(pre))
    if not inference:
        z = F.linear(hid, fw.logit, fw.logit_bias)
        value = F.linear(hid, fw.value).view(-1, copies * h)  # its bias fw.value_bias is added after the sum
        logit = F.linear(F.relu_(conv.phi3.norm(z)), conv.phi3.lin2.weight).view(-1, copies * h)
        shift = edges.segment_max(logit).index_select(0, edges.dst)
    else:  # the same products into the dead per-edge buffers: fewer fresh pages to fault in
        z = torch.addmm(fw.logit_bias, hid, fw.logit.t(), out=pre)
        value = F.linear(hid, fw.value).view(-1, copies * h)
        logit = torch.mm(F.relu_(conv.phi3.norm(z)), conv.phi3.lin2.weight.t(), out=hid).view(-1, copies * h)
        shift = torch.index_select(edges.segment_max(logit), 0, edges.dst, out=z.view(-1, copies * h))
    # a per-(target, channel) shift leaves the softmax and its gradient unchanged; each target's
    # own max keeps its largest term at exp(0) = 1, whatever the other targets (scenes) hold
    e = logit.sub_(shift).exp_()  # in place: the linear's backward does not need its output
    den = edges.scatter_sum(e)  # [Nd, K·h]; >= 1 (the max term is exp(0)), 0 for targets without edges
    # + 1 where a target has no edges, not clamped: it divides its zero sum by 1, in any dtype (a
    # clamp at 1e-30 is 0 in float16, where a GPU keeps these sums: 0/0 = NaN). An add of the 0/1
    # column, not a masked_fill: the same values (x + 0 = x), ~10x faster on a CPU for [Nd, 1] masks
    den = den.add_(edges.no_edges(den.dtype)) if inference else den + edges.no_edges(den.dtype)
    weighted = value.mul_(e) if inference else e * value
    # the bias of g W3 where a target has edges: [Nd, K, h] + [Nd, 1, 1] x [h] (no repeated bias)
    summed = edges.scatter_sum(weighted).div_(den) if inference else edges.scatter_sum(weighted) / den
    out = torch.addcmul(summed.view(-1, copies, h), edges.has_edges(den.dtype).unsqueeze(2), fw.value_bias)
    alpha = (e / den.index_select(0, edges.dst)).detach().view(-1, h) if return_attention else None
    return out.view(-1, h), alpha


class FusedInteractionConv(InteractionConv):
    """:class:`~proin_pyg.nn.interaction.InteractionConv` through the fused kernels
    (:func:`interaction`); same parameters and ``state_dict``. ``backend``: ``"fused"``, or
    ``"auto"`` (the reference ``forward`` where ``x_dst`` is not on a CPU)."""

    backend = "fused"

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        if not use_fused(self.backend, x_dst):
            return super().forward(x_src, x_dst, edge_index, edge_attr, return_attention)
        out, alpha = interaction(self, x_src, x_dst, edge_index, edge_attr, return_attention)
        out = self.finish(out, x_dst)
        return (out, alpha) if return_attention else out


class FusedInteractionBlock(InteractionBlock):
    """:class:`~proin_pyg.nn.interaction.InteractionBlock` through :func:`interaction_block` (one
    sorted edge set for all layers, the ``copies`` never materialised). Supports the blocks whose
    ``layers`` are all :class:`InteractionConv` (or its twin); a block of other layers stays
    reference, its layers on their own backends."""

    backend = "fused"

    @classmethod
    def supports(cls, block: InteractionBlock) -> bool:
        return all(type(layer) in (InteractionConv, FusedInteractionConv) for layer in block.layers)

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False, copies: int = 1) -> tuple[Tensor, list[Tensor]]:
        if not use_fused(self.backend, x_dst):
            return super().forward(x_src, x_dst, edge_index, edge_attr, return_attention, copies)
        return interaction_block(self.layers, x_src, x_dst, edge_index, edge_attr,
                                 return_attention, copies)
