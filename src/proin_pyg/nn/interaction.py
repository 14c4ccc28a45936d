"""The interaction graph convolution G of ProIn (eq. 3 and 4) and a stack of them.

    g_ij  = phi2(concat[a_i W1, m_j, phi1(Δd_ij)])                               (eq. 3)
    a_i'  = a_i W2 + Σ_{j ∈ N(i)} softmax_j(phi3(g_ij)) ⊙ (g_ij W3)                 (eq. 4)

phi1, phi2, phi3 are two-layer MLPs (Linear -> LayerNorm -> ReLU -> Linear) with ``hidden`` (128)
hidden and output units; W1, W2, W3 are bias-free Linear maps; the softmax runs over the neighbours
j of each target i, separately for each of the ``hidden`` channels.

After G (``post="lanegcn"``, the default, as LaneGCN's attention blocks):
    out = ReLU(a + Linear(ReLU(Norm(a'))))     with Norm = LayerNorm by default
``post="none"`` returns a' itself.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import softmax

from .mlp import MLP, make_norm
from .sparse import EdgeSet, spmm


class _Folded(NamedTuple):
    """Weight products of the folded G: phi2's blocks times W1 / phi1.lin2, phi3.lin1 and W3
    times phi2.lin2 ([h, *] matrices and [h] biases). ``dst_bias`` is phi2's first bias plus the
    bias of the folded phi1 part, added once per target node instead of once per edge."""

    dst: Tensor
    dst_bias: Tensor
    src: Tensor
    edge: Tensor
    logit: Tensor
    logit_bias: Tensor
    value: Tensor
    value_bias: Tensor


class InteractionConv(MessagePassing):
    """One bipartite interaction layer G (source -> target), e.g. lane->agent or agent->agent.

    Implementation (identical in value to eq. 3/4): phi2's first Linear is split over the three
    concatenated parts, so the a_i W1 and m_j parts are computed once per node and gathered; only the
    phi1(Δd) part is per edge, with phi1's last Linear folded into it (once per group of edges
    that share Δd and source, e.g. the K lane->mode copies of a lane->agent edge: then the m_j
    part is added per group too). phi2's last Linear is folded
    into W3 and into phi3's first Linear (g itself is never formed). The default ``fast`` path sorts
    the edges by target and uses CSR products for scatters and gather backwards, and adds no
    per-channel constant per edge: the bias of the value g W3 is added after the sum (the weights
    of each target sum to 1), and phi3's last bias only shifts every logit of a channel, which the
    softmax ignores (it stays in the autograd graph, with its exact gradient, zero up to rounding).
    ``fast=False`` is the plain ``propagate`` + ``torch_geometric.utils.softmax`` reference.

    Args:
        src_channels: source feature size S (m_j).
        dst_channels: target feature size D (a_i).
        hidden: size of phi1..phi3 and of G's output (128 in the paper).
        edge_dim: size of Δd (2: source position minus target position).
        post: ``"lanegcn"`` (Norm, ReLU, Linear, residual add of a_i, ReLU) or ``"none"``.
        norm: norm of the post block, ``"layer"``, ``"group"`` or ``"none"``.
        num_groups: groups for ``norm="group"``.
        zero_init: start the post block's residual branch at zero (its last norm's scale, or the
            Linear when ``norm="none"``), so that the layer begins as out = ReLU(a_i): a stage added
            to a network starts as (nearly) the identity and learns what to add.
        checkpoint: run the per-edge attention in target ranges of ``chunk_edges`` edges, each
            checkpointed: only the per-node inputs are kept for the backward pass, where each
            range's [E, hidden] activations are recomputed (less memory in training and
            inference, one more forward of the edge work in training).
        chunk_edges: edges per range with ``checkpoint``.
    """

    def __init__(self, src_channels: int, dst_channels: int, hidden: int = 128, edge_dim: int = 2,
                 post: str = "lanegcn", norm: str = "layer", num_groups: int = 1,
                 zero_init: bool = False, checkpoint: bool = False,
                 chunk_edges: int = 32768) -> None:
        super().__init__(aggr="sum", node_dim=0)
        self.checkpoint, self.chunk_edges = checkpoint, int(chunk_edges)
        if post not in ("lanegcn", "none"):
            raise ValueError(f"unknown post block {post!r} (use 'lanegcn' or 'none')")
        self.src_channels, self.dst_channels, self.hidden = src_channels, dst_channels, hidden
        self.w1 = nn.Linear(dst_channels, hidden, bias=False)
        self.w2 = nn.Linear(dst_channels, hidden, bias=False)
        self.w3 = nn.Linear(hidden, hidden, bias=False)
        self.phi1 = MLP(edge_dim, hidden, hidden)
        self.phi2 = MLP(2 * hidden + src_channels, hidden, hidden)
        self.phi3 = MLP(hidden, hidden, hidden)
        self.post = post
        if post == "lanegcn":
            self.post_norm = make_norm(norm, hidden, num_groups)
            self.post_lin = nn.Linear(hidden, dst_channels, bias=False)
            self.post_lin_norm = make_norm(norm, dst_channels, num_groups)
        self.zero_init = zero_init
        self._alpha: Optional[Tensor] = None
        self._fold_cache: Optional[tuple[tuple, _Folded]] = None
        self._zero_residual()

    def _zero_residual(self) -> None:
        if not (self.zero_init and self.post == "lanegcn"):
            return
        last = self.post_lin_norm if hasattr(self.post_lin_norm, "weight") else self.post_lin
        nn.init.zeros_(last.weight)

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False, edges: Optional[EdgeSet] = None,
                fast: bool = True) -> Tensor | tuple[Tensor, Tensor]:
        """
        Args:
            x_src: [Ns, S] source features m.
            x_dst: [Nd, D] target features a.
            edge_index: long [2, E], row 0 source, row 1 target.
            edge_attr: [E, edge_dim] Δd = source position - target position.
            return_attention: also return the softmax weights.
            edges: the :class:`~proin_pyg.nn.sparse.EdgeSet` of ``edge_index`` (built if None), so
                stacked layers share the sorting and the sparse operators.
            fast: the sorted-edge CSR path (default); False runs the reference
                ``MessagePassing.propagate`` path with ``torch_geometric.utils.softmax``.

        Returns:
            [Nd, D] (post="lanegcn") or [Nd, hidden] (post="none"); with ``return_attention`` also
            the weights [E, hidden] (input edge order), which sum to 1 over the edges of each
            target, per channel.
        """
        fw = self._folded()
        dst_part = F.linear(x_dst, fw.dst, fw.dst_bias)  # [Nd, h]
        self_part = F.linear(x_dst, self.w2.weight)
        src_part = F.linear(x_src, fw.src)  # [Ns, h]
        if fast:
            if edges is None:
                edges = EdgeSet(edge_index, x_src.size(0), x_dst.size(0))
            out, alpha = self._fast(src_part, dst_part, edges.sort(edge_attr), edges, fw,
                                    return_attention)
        else:
            out = self.propagate(edge_index, x=(src_part, dst_part), edge_attr=edge_attr,
                                 size=(x_src.size(0), x_dst.size(0)))
            alpha, self._alpha = self._alpha, None
        out = out + self_part
        if self.post == "lanegcn":
            out = self.post_lin_norm(self.post_lin(F.relu(self.post_norm(out))))
            out = F.relu(out + x_dst)
        if return_attention:
            return out, alpha
        return out

    def _folded(self) -> _Folded:
        """The products of weights that the folded eq. 3/4 uses (see the class docstring).

        Recomputed on every call while autograd records (training); otherwise cached until a
        parameter changes (in place, e.g. an optimizer step, or by moving the module), which
        saves batch-1 inference a dozen small matrix products per layer.
        """
        if torch.is_grad_enabled():
            return self._fold()
        params = list(self.parameters())
        key = tuple((p.data_ptr(), p._version) for p in params)
        if self._fold_cache is None or self._fold_cache[0] != key:
            with torch.no_grad():
                self._fold_cache = (key, self._fold())
        return self._fold_cache[1]

    def _fold(self) -> _Folded:
        """In float32 even under autocast: the products are then exact to float32 and a cached
        one serves autocast and plain calls alike (autocast casts it for each matrix product)."""
        with torch.autocast(self.w1.weight.device.type, enabled=False):
            return self._fold_float()

    def _fold_float(self) -> _Folded:
        h, s = self.hidden, self.src_channels
        w = self.phi2.lin1.weight  # [h, 2h + S]: a-block, m-block, Δd-block
        w_e = w[:, h + s:]
        w_g, b_g = self.phi2.lin2.weight, self.phi2.lin2.bias
        l1 = self.phi3.lin1
        return _Folded(
            dst=w[:, :h] @ self.w1.weight, dst_bias=self.phi2.lin1.bias + w_e @ self.phi1.lin2.bias,
            src=w[:, h:h + s], edge=w_e @ self.phi1.lin2.weight,
            logit=l1.weight @ w_g, logit_bias=l1.weight @ b_g + l1.bias,
            value=self.w3.weight @ w_g, value_bias=self.w3.weight @ b_g)

    def _edge_part(self, edge_attr: Tensor, fw: _Folded) -> Tensor:
        """phi1(Δd) times phi2's Δd block, with phi1's last Linear folded in (its bias is in
        ``fw.dst_bias``): [E, h]."""
        return F.linear(self.phi1.hidden(edge_attr), fw.edge)

    def _logit_value(self, hid: Tensor, fw: _Folded, biases: bool = True) -> tuple[Tensor, Tensor]:
        """From phi2's hidden activation [E, h]: (phi3(g), g W3) with g = phi2.lin2(hid) folded;
        ``biases=False`` leaves out the two per-channel constants (phi3's last bias and the value
        bias; see the class docstring)."""
        z = F.linear(hid, fw.logit, fw.logit_bias)
        value = F.linear(hid, fw.value, fw.value_bias if biases else None)
        lin2 = self.phi3.lin2
        return F.linear(F.relu_(self.phi3.norm(z)), lin2.weight, lin2.bias if biases else None), value

    def _fast(self, src_part: Tensor, dst_part: Tensor, attr: Tensor, edges: EdgeSet, fw: _Folded,
              return_attention: bool) -> tuple[Tensor, Optional[Tensor]]:
        """Aggregate on target-sorted edges: Σ_j e_ij v_ij / Σ_j e_ij with e = exp(logit - max_i)."""
        if edges.group_op is not None:  # edges with equal Δd share phi1: compute once per group
            edge_part = self._edge_part(attr.index_select(0, edges.group_first), fw)
            if edges.group_src is not None:  # ... and their source: add its part per group too
                edge_part = edge_part.add_(edges.gather_group_src(src_part))
                src_part = None
        else:
            edge_part = self._edge_part(attr, fw)
        if self.checkpoint and edges.num_edges > self.chunk_edges:
            return self._chunked(src_part, dst_part, edge_part, edges, fw, return_attention)
        return self._attend(src_part, dst_part, edge_part, edges, fw, return_attention)

    def _chunked(self, src_part: Optional[Tensor], dst_part: Tensor, edge_part: Tensor,
                 edges: EdgeSet, fw: _Folded, return_attention: bool
                 ) -> tuple[Tensor, Optional[Tensor]]:
        """:meth:`_attend` over target ranges of ``chunk_edges`` edges, each checkpointed: only
        the per-node inputs are kept for backward, and at most one range's [E, hidden]
        activations exist at a time, in the forward and in the backward pass."""
        chunks = edges.chunks(self.chunk_edges)
        # split, not sliced: the backward of a split is one concatenation, not a zero-filled
        # full-size gradient per slice
        dst_parts = dst_part.split([t1 - t0 for t0, t1, _ in chunks])
        if edges.group_op is None:
            edge_parts = edge_part.split([part.num_edges for _, _, part in chunks])
        else:
            edge_parts = [edge_part] * len(chunks)
        outs, alphas = [], []
        for (t0, t1, part), dst_chunk, edge_chunk in zip(chunks, dst_parts, edge_parts):
            args = (src_part, dst_chunk, edge_chunk, part, fw, return_attention)
            if torch.is_grad_enabled():
                out, alpha = checkpoint(self._attend, *args, use_reentrant=False)
            else:
                out, alpha = self._attend(*args)
            outs.append(out)
            alphas.append(alpha)
        alpha = edges.unsort(torch.cat(alphas)) if return_attention else None
        return torch.cat(outs), alpha

    def _attend(self, src_part: Optional[Tensor], dst_part: Tensor, edge_part: Tensor,
                edges: EdgeSet, fw: _Folded, return_attention: bool
                ) -> tuple[Tensor, Optional[Tensor]]:
        """Softmax-weighted sum over each target's edges. ``edge_part`` is [E, h], or [G, h] per
        group of ``edges.group_op``; ``src_part`` [Ns, h] is None when it is already in the
        groups' rows (groups sharing their source)."""
        pre = edges.gather_dst(dst_part)
        if src_part is not None:
            pre.add_(edges.gather_src(src_part))
        pre.add_(spmm(edges.group_op, edge_part) if edges.group_op is not None else edge_part)
        logit, value = self._logit_value(F.relu_(self.phi2.norm(pre)), fw, biases=False)
        # Any per-(target, channel) shift leaves the softmax (and its gradient) unchanged. Shift by
        # the per-channel max over all edges (one cheap pass); only if some target's logits lie so
        # far below it that its sum of exps drops under 1e-20, redo with the exact per-target max.
        # phi3's last bias is such a shift: it enters as value 0 (bias - bias.detach()), so it
        # keeps its (vanishing) gradient without a pass over the edges.
        b = self.phi3.lin2.bias
        b_zero = b - b.detach()
        with torch.no_grad():
            shift = logit.amax(0, keepdim=True) if logit.size(0) else logit.new_zeros(1, logit.size(1))
        e = (logit - (shift - b_zero)).exp_()  # exp in place: one [E, h] buffer less
        den = edges.scatter_sum(e)  # [Nd, h]; 0 only for targets without edges
        has_edges = edges.ptr[1:] > edges.ptr[:-1]
        if bool((den[has_edges] < 1e-20).any()):
            shift = edges.segment_max(logit).index_select(0, edges.dst)
            e = torch.exp(logit - (shift - b_zero))
            den = edges.scatter_sum(e)
        # Σ_j alpha_ij (v_ij + b_v) = Σ_j alpha_ij v_ij + b_v on targets with edges
        weighted = value.mul_(e) if not torch.is_grad_enabled() else e * value  # in place: inference
        out = torch.addcmul(edges.scatter_sum(weighted) / den.clamp_min(1e-30),
                            has_edges.unsqueeze(1).to(den.dtype), fw.value_bias)
        alpha = None
        if return_attention:
            alpha = edges.unsort((e / den.index_select(0, edges.dst)).detach())
        return out, alpha

    def message(self, x_j: Tensor, x_i: Tensor, edge_attr: Tensor, index: Tensor,
                ptr: Optional[Tensor], size_i: Optional[int]) -> Tensor:
        """Reference path (``fast=False``): [E, h] messages alpha ⊙ (g W3)."""
        fw = self._folded()
        pre = x_i + x_j + self._edge_part(edge_attr, fw)
        logit, value = self._logit_value(F.relu_(self.phi2.norm(pre)), fw)
        alpha = softmax(logit, index, ptr, size_i)
        self._alpha = alpha
        return alpha * value

    def reset_parameters(self) -> None:
        super().reset_parameters()
        for m in self.modules():
            if m is not self and hasattr(m, "reset_parameters"):
                m.reset_parameters()
        self._zero_residual()


class InteractionBlock(nn.Module):
    """``num_layers`` stacked :class:`InteractionConv` layers updating the target features.

    Shapes: x_src [Ns, S], x_dst [Nd, D], edge_index [2, E], edge_attr [E, 2] -> [Nd, D] and, with
    ``return_attention``, a list of ``num_layers`` weight tensors [E, hidden].
    """

    def __init__(self, num_layers: int, src_channels: int, dst_channels: int, hidden: int = 128,
                 edge_dim: int = 2, norm: str = "layer", num_groups: int = 1,
                 zero_init: bool = False, checkpoint: bool = False,
                 chunk_edges: int = 32768) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError("num_layers must be >= 1")
        self.layers = nn.ModuleList(
            InteractionConv(src_channels, dst_channels, hidden, edge_dim, "lanegcn", norm, num_groups,
                            zero_init, checkpoint, chunk_edges)
            for _ in range(num_layers))

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False, edges: Optional[EdgeSet] = None
                ) -> tuple[Tensor, list[Tensor]]:
        if edges is None:
            edges = EdgeSet(edge_index, x_src.size(0), x_dst.size(0))
        weights: list[Tensor] = []
        for layer in self.layers:
            if return_attention:
                x_dst, alpha = layer(x_src, x_dst, edge_index, edge_attr, True, edges)
                weights.append(alpha)
            else:
                x_dst = layer(x_src, x_dst, edge_index, edge_attr, False, edges)
        return x_dst, weights
