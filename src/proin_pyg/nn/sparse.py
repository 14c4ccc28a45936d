"""Fast gather / scatter for message passing on CPU, with CSR sparse-matrix backward passes.

torch's index_add / scatter_add (the backward of a gather and the forward of a scatter-sum) are the
slowest per-edge ops on CPU; a CSR sparse x dense product computes the same sums several times faster.
:class:`EdgeSet` sorts the edges of one edge type by target once per forward and keeps the CSR
incidence matrices, so every layer on that edge type reuses them. First-order autograd only.
"""
from __future__ import annotations

import warnings
from typing import Any, Optional

import torch
from torch import Tensor


def _csr(crow: Tensor, col: Tensor, shape: tuple[int, int], dtype: torch.dtype) -> Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(crow, col, torch.ones(col.numel(), dtype=dtype,
                                                             device=col.device), shape)


def _crow(sorted_rows: Tensor, num_rows: int) -> Tensor:
    counts = torch.bincount(sorted_rows, minlength=num_rows)
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def _argsort(keys: Tensor) -> Optional[Tensor]:
    """Stable argsort of non-negative integer keys; None when they are already sorted."""
    if keys.numel() < 2 or bool((keys[1:] >= keys[:-1]).all()):
        return None
    small = keys.to(torch.int32) if keys.numel() and int(keys.max()) < 2**31 else keys
    return torch.sort(small, stable=True).indices


def _csr_by_row(row: Tensor, col: Tensor, num_rows: int) -> tuple[Tensor, Tensor]:
    """(crow, col) of the 0/1 matrix with entries (row[e], col[e]); columns unsorted within a row."""
    order = _argsort(row)
    if order is not None:
        row, col = row[order], col[order]
    return _crow(row, num_rows), col


class SparseOp:
    """A linear map y = M x with M a 0/1 matrix given by (row, col) pairs, and its transpose.

    A side with a ``*_index`` set is a row selection (x[index]) and runs as index_select; the other
    side is a CSR sparse x dense product, built on first use and cached per dtype.
    """

    def __init__(self, row: Tensor, col: Tensor, shape: tuple[int, int],
                 gather_index: Optional[Tensor] = None,
                 gather_index_t: Optional[Tensor] = None,
                 csr: Optional[tuple[Tensor, Tensor]] = None,
                 csr_t: Optional[tuple[Tensor, Tensor]] = None) -> None:
        self.row, self.col, self.shape = row, col, shape
        self.gather_index, self.gather_index_t = gather_index, gather_index_t
        self._struct = {False: csr, True: csr_t}  # known (crow, col) structures
        self._cache: dict[Any, Tensor] = {}

    def _get(self, transpose: bool, dtype: torch.dtype) -> Tensor:
        key = (transpose, dtype)
        if key not in self._cache:
            row, col, (n_rows, n_cols) = self.row, self.col, self.shape
            if transpose:
                row, col, n_rows, n_cols = col, row, n_cols, n_rows
            if self._struct[transpose] is None:
                self._struct[transpose] = _csr_by_row(row, col, n_rows)
            crow, ccol = self._struct[transpose]
            self._cache[key] = _csr(crow, ccol, (n_rows, n_cols), dtype)
        return self._cache[key]

    def apply(self, x: Tensor) -> Tensor:
        """M x: [shape[1], C] -> [shape[0], C]."""
        if self.gather_index is not None:
            return x.index_select(0, self.gather_index)
        return self._get(False, x.dtype) @ x.contiguous()

    def apply_t(self, g: Tensor) -> Tensor:
        """M^T g: [shape[0], C] -> [shape[1], C]."""
        if self.gather_index_t is not None:
            return g.index_select(0, self.gather_index_t)
        return self._get(True, g.dtype) @ g.contiguous()


class _SpMM(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor, op: SparseOp) -> Tensor:  # type: ignore[override]
        ctx.op = op
        return op.apply(x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        return ctx.op.apply_t(grad), None


def spmm(op: SparseOp, x: Tensor) -> Tensor:
    """Differentiable ``op.apply(x)`` whose backward is the transposed sparse product."""
    return _SpMM.apply(x, op)


class EdgeSet:
    """One edge type's edges sorted by target, with gather/scatter operators.

    Args:
        edge_index: long [2, E] (source, target).
        num_src, num_dst: node counts Ns, Nd.

    Attributes:
        perm: long [E] original edge id of each sorted edge.
        src, dst: long [E] sorted edges; ptr: long [Nd + 1] CSR offsets of the targets.
    """

    def __init__(self, edge_index: Tensor, num_src: int, num_dst: int) -> None:
        self.num_src, self.num_dst = num_src, num_dst
        e = edge_index.size(1)
        eid = torch.arange(e, device=edge_index.device)
        perm = _argsort(edge_index[1])
        self.perm = eid if perm is None else perm
        self.src, self.dst = (edge_index[0], edge_index[1]) if perm is None else edge_index[:, perm]
        self.ptr = _crow(self.dst, num_dst)
        self._identity = perm is None
        by_dst = (self.ptr, eid)  # CSR of the [Nd, E] incidence: edges are sorted by target
        self._gather_src = SparseOp(eid, self.src, (e, num_src), gather_index=self.src)
        self._gather_dst = SparseOp(eid, self.dst, (e, num_dst), gather_index=self.dst, csr_t=by_dst)
        self._scatter_dst = SparseOp(self.dst, eid, (num_dst, e), gather_index_t=self.dst, csr=by_dst)

        self.group_op: Optional[SparseOp] = None
        self.group_first: Optional[Tensor] = None

    def share_edge_features(self, key: Tensor) -> None:
        """Declare that sorted edges with equal ``key`` [E] have equal edge features.

        Layers then compute per-edge features once per group and gather them (e.g. lane->mode
        edges repeat each lane->agent edge K times with the same Δd).
        """
        e = key.numel()
        uniq, inverse = torch.unique(key, return_inverse=True)
        eid = torch.arange(e, device=key.device)
        self.group_op = SparseOp(eid, inverse, (e, uniq.numel()), gather_index=inverse)
        self.group_first = torch.full((uniq.numel(),), e, device=key.device).scatter_reduce_(
            0, inverse, eid, "amin")

    @property
    def num_edges(self) -> int:
        return self.perm.numel()

    def gather_src(self, x: Tensor) -> Tensor:
        """[Ns, C] -> [E, C] (x at each sorted edge's source)."""
        return spmm(self._gather_src, x)

    def gather_dst(self, x: Tensor) -> Tensor:
        """[Nd, C] -> [E, C]."""
        return spmm(self._gather_dst, x)

    def scatter_sum(self, msg: Tensor) -> Tensor:
        """[E, C] -> [Nd, C], sum over each target's edges."""
        return spmm(self._scatter_dst, msg)

    def segment_max(self, x: Tensor) -> Tensor:
        """[E, C] -> [Nd, C] max over each target's edges (no gradient; empty targets give 0)."""
        with torch.no_grad():
            if x.size(0) == 0:
                return x.new_zeros(self.num_dst, x.size(1))
            out = torch.segment_reduce(x, "max", offsets=self.ptr, axis=0)
            return torch.nan_to_num(out, neginf=0.0)

    def sort(self, edge_values: Tensor) -> Tensor:
        """Values [E, *] in the original edge order -> sorted order."""
        return edge_values if self._identity else edge_values.index_select(0, self.perm)

    def unsort(self, edge_values: Tensor) -> Tensor:
        """Values of the sorted edges [E, *] back in the original edge order."""
        if self._identity:
            return edge_values
        return torch.empty_like(edge_values).index_copy_(0, self.perm, edge_values)


class LaneAdjacency:
    """The stacked lane relations as one sparse operator [L*R, L] (see LaneConv)."""

    def __init__(self, stacked_index: Tensor, num_lanes: int, num_relations: int) -> None:
        self.op = SparseOp(stacked_index[1], stacked_index[0], (num_lanes * num_relations, num_lanes))

    def aggregate(self, x: Tensor) -> Tensor:
        """[L, C] -> [L*R, C] sums of source features per (target, relation)."""
        return spmm(self.op, x)
