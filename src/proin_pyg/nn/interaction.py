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

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import softmax

from .mlp import MLP, make_norm
from .sparse import EdgeSet, spmm


class InteractionConv(MessagePassing):
    """One bipartite interaction layer G (source -> target), e.g. lane->agent or agent->agent.

    Implementation (identical in value to eq. 3/4): phi2's first Linear is split over the three
    concatenated parts, so the a_i W1 and m_j parts are computed once per node and gathered; only the
    phi1(Δd) part is per edge, with phi1's last Linear folded into it. phi2's last Linear is folded
    into W3 and into phi3's first Linear (g itself is never formed). The default ``fast`` path sorts
    the edges by target and uses CSR products for scatters and gather backwards; ``fast=False`` is
    the plain ``propagate`` + ``torch_geometric.utils.softmax`` reference.

    Args:
        src_channels: source feature size S (m_j).
        dst_channels: target feature size D (a_i).
        hidden: size of phi1..phi3 and of G's output (128 in the paper).
        edge_dim: size of Δd (2: source position minus target position).
        post: ``"lanegcn"`` (Norm, ReLU, Linear, residual add of a_i, ReLU) or ``"none"``.
        norm: norm of the post block, ``"layer"``, ``"group"`` or ``"none"``.
        num_groups: groups for ``norm="group"``.
    """

    def __init__(self, src_channels: int, dst_channels: int, hidden: int = 128, edge_dim: int = 2,
                 post: str = "lanegcn", norm: str = "layer", num_groups: int = 1) -> None:
        super().__init__(aggr="sum", node_dim=0)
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
        self._alpha: Optional[Tensor] = None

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
        h = self.hidden
        w = self.phi2.lin1.weight  # [h, 2h + S]
        w_a, w_m = w[:, :h], w[:, h:h + self.src_channels]
        # a_i W1 folded into phi2's a-block, computed in one GEMM together with a_i W2
        both = F.linear(x_dst, torch.cat([w_a @ self.w1.weight, self.w2.weight], 0))  # [Nd, 2h]
        dst_part, self_part = both[:, :h] + self.phi2.lin1.bias, both[:, h:]
        src_part = F.linear(x_src, w_m)  # [Ns, h]
        if fast:
            if edges is None:
                edges = EdgeSet(edge_index, x_src.size(0), x_dst.size(0))
            out, alpha = self._fast(src_part, dst_part, edges.sort(edge_attr), edges,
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

    def _edge_part(self, edge_attr: Tensor) -> Tensor:
        """phi1(Δd) times phi2's Δd block, with phi1's last Linear folded in: [E, h]."""
        w_e = self.phi2.lin1.weight[:, self.hidden + self.src_channels:]
        return F.linear(self.phi1.hidden(edge_attr), w_e @ self.phi1.lin2.weight,
                        w_e @ self.phi1.lin2.bias)

    def _logit_value(self, hid: Tensor) -> tuple[Tensor, Tensor]:
        """From phi2's hidden activation [E, h]: (phi3(g), g W3) with g = phi2.lin2(hid) folded."""
        w_g, b_g = self.phi2.lin2.weight, self.phi2.lin2.bias
        l1 = self.phi3.lin1
        z = F.linear(hid, l1.weight @ w_g, l1.weight @ b_g + l1.bias)
        value = F.linear(hid, self.w3.weight @ w_g, self.w3.weight @ b_g)
        return self.phi3.lin2(F.relu_(self.phi3.norm(z))), value

    def _fast(self, src_part: Tensor, dst_part: Tensor, attr: Tensor, edges: EdgeSet,
              return_attention: bool) -> tuple[Tensor, Optional[Tensor]]:
        """Aggregate on target-sorted edges: Σ_j e_ij v_ij / Σ_j e_ij with e = exp(logit - max_i)."""
        if edges.group_op is not None:  # edges with equal Δd share phi1: compute once per group
            edge_part = spmm(edges.group_op, self._edge_part(attr.index_select(0, edges.group_first)))
        else:
            edge_part = self._edge_part(attr)
        pre = edges.gather_dst(dst_part).add_(edges.gather_src(src_part)).add_(edge_part)
        logit, value = self._logit_value(F.relu_(self.phi2.norm(pre)))
        # Any per-(target, channel) shift leaves the softmax (and its gradient) unchanged. Shift by
        # the per-channel max over all edges (one cheap pass); only if some target's logits lie so
        # far below it that its sum of exps drops under 1e-20, redo with the exact per-target max.
        with torch.no_grad():
            shift = logit.amax(0, keepdim=True) if logit.size(0) else logit.new_zeros(1, logit.size(1))
        e = torch.exp(logit - shift)
        den = edges.scatter_sum(e)  # [Nd, h]; 0 only for targets without edges
        if bool((den[edges.ptr[1:] > edges.ptr[:-1]] < 1e-20).any()):
            e = torch.exp(logit - edges.segment_max(logit).index_select(0, edges.dst))
            den = edges.scatter_sum(e)
        out = edges.scatter_sum(e * value) / den.clamp_min(1e-30)
        alpha = None
        if return_attention:
            alpha = edges.unsort((e / den.index_select(0, edges.dst)).detach())
        return out, alpha

    def message(self, x_j: Tensor, x_i: Tensor, edge_attr: Tensor, index: Tensor,
                ptr: Optional[Tensor], size_i: Optional[int]) -> Tensor:
        """Reference path (``fast=False``): [E, h] messages alpha ⊙ (g W3)."""
        pre = x_i + x_j + self._edge_part(edge_attr)
        logit, value = self._logit_value(F.relu_(self.phi2.norm(pre)))
        alpha = softmax(logit, index, ptr, size_i)
        self._alpha = alpha
        return alpha * value

    def reset_parameters(self) -> None:
        super().reset_parameters()
        for m in self.modules():
            if m is not self and hasattr(m, "reset_parameters"):
                m.reset_parameters()


class InteractionBlock(nn.Module):
    """``num_layers`` stacked :class:`InteractionConv` layers updating the target features.

    Shapes: x_src [Ns, S], x_dst [Nd, D], edge_index [2, E], edge_attr [E, 2] -> [Nd, D] and, with
    ``return_attention``, a list of ``num_layers`` weight tensors [E, hidden].
    """

    def __init__(self, num_layers: int, src_channels: int, dst_channels: int, hidden: int = 128,
                 edge_dim: int = 2, norm: str = "layer", num_groups: int = 1) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError("num_layers must be >= 1")
        self.layers = nn.ModuleList(
            InteractionConv(src_channels, dst_channels, hidden, edge_dim, "lanegcn", norm, num_groups)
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
