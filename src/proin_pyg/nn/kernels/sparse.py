"""Fast gather / scatter for message passing on CPU, with CSR sparse-matrix backward passes
(the fused kernels' edge structures; docs/performance.md).

torch's index_add / scatter_add (the backward of a gather and the forward of a scatter-sum) are the
slowest per-edge ops on CPU; a CSR sparse x dense product computes the same sums row by row, each
target's edges contiguous (the fused against the reference backend: bench/README.md, "Network
backends").
:class:`EdgeSet` sorts the edges of one edge type by target once per forward and keeps the CSR
incidence matrices, so every layer on that edge type reuses them. First-order autograd only.
"""
from __future__ import annotations

import contextlib
import warnings
from collections import OrderedDict
from typing import Any, Optional

import torch
from torch import Tensor


#: the most rows a target-sorted scatter sums with ``index_add_`` on a CPU (:class:`SparseOp`):
#: a batch-1 layer's edges. There it beats the CSR product at 1 and 2 threads (its fixed cost
#: dominates: e.g. 13 agents x 359 edges x 768 columns 40 against 60 µs at 1 thread); with more
#: edges, at 2 threads, the CSR product's row-parallel kernel can be faster (a batch's 416 agents
#: x 4,000+ edges x 128 columns: 80 against 120 µs)
INDEX_SUM_MAX_ROWS = 4096


def _csr(crow: Tensor, col: Tensor, shape: tuple[int, int], dtype: torch.dtype) -> Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(crow, col, torch.ones(col.numel(), dtype=dtype,
                                                             device=col.device), shape)


def _crow(sorted_rows: Tensor, num_rows: int) -> Tensor:
    counts = torch.bincount(sorted_rows, minlength=num_rows)
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def _needs_float(x: Tensor) -> bool:
    """Half-precision values on a CPU, where the sparse kernels have no half versions."""
    return x.device.type == "cpu" and x.dtype in (torch.float16, torch.bfloat16)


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
    side is a CSR sparse x dense product, built on first use and cached per dtype. With
    ``sparse_rows_t`` (a transpose whose rows hold at most one entry, nearly all of them, as the
    lane relations' M^T: one row per (lane, relation)) the transpose runs as one row selection plus a
    sum of the few extra entries (:meth:`_gather_t`): a CSR product with that many output rows
    spends most of its time zero-filling and copying its output.

    A side with a ``sum_index*`` set sums the rows of x into the rows that index names (its
    columns are the identity and the index is sorted: a target-sorted scatter); up to
    :data:`INDEX_SUM_MAX_ROWS` rows on a CPU it runs as ``index_add_`` (:meth:`_index_sum`), the
    same sums in the same order, without the CSR product's per-call cost.
    """

    def __init__(self, row: Tensor, col: Tensor, shape: tuple[int, int],
                 gather_index: Optional[Tensor] = None,
                 gather_index_t: Optional[Tensor] = None,
                 csr: Optional[tuple[Tensor, Tensor]] = None,
                 csr_t: Optional[tuple[Tensor, Tensor]] = None,
                 sparse_rows_t: bool = False,
                 sum_index: Optional[Tensor] = None,
                 sum_index_t: Optional[Tensor] = None) -> None:
        self.row, self.col, self.shape = row, col, shape
        self.gather_index, self.gather_index_t = gather_index, gather_index_t
        self._sum_index = {False: sum_index, True: sum_index_t}
        self._struct = {False: csr, True: csr_t}  # known (crow, col) structures
        self._cache: dict[Any, Tensor] = {}
        self.sparse_rows_t = sparse_rows_t
        self._plan_t: Optional[tuple[Tensor, Tensor, Tensor]] = None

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
        return self._product(False, x)

    def apply_t(self, g: Tensor) -> Tensor:
        """M^T g: [shape[0], C] -> [shape[1], C]."""
        if self.gather_index_t is not None:
            return g.index_select(0, self.gather_index_t)
        if self.sparse_rows_t:
            return self._gather_t(g)
        return self._product(True, g)

    def _gather_t(self, g: Tensor) -> Tensor:
        """M^T g as (g with a zero row appended)[first] + the rows' further entries, summed in."""
        if self._plan_t is None:
            n = self.shape[1]
            order = _argsort(self.col)
            col, row = (self.col, self.row) if order is None else (self.col[order], self.row[order])
            is_first = torch.ones_like(col, dtype=torch.bool)
            is_first[1:] = col[1:] != col[:-1]
            first = torch.full((n,), self.shape[0], dtype=torch.long, device=col.device)
            first[col[is_first]] = row[is_first]  # rows without entries read the zero row
            self._plan_t = (first, col[~is_first], row[~is_first])
        first, extra_at, extra_from = self._plan_t
        if _needs_float(g):
            g = g.float()  # summed in float32, as in _product
        out = torch.cat([g, g.new_zeros(1, g.size(1))]).index_select(0, first)
        if extra_at.numel():
            out.index_add_(0, extra_at, g.index_select(0, extra_from))
        return out

    @staticmethod
    def _index_sum(index: Tensor, x: Tensor, rows: int) -> Tensor:
        """[rows, C]: Σ of x's rows into the rows ``index`` (sorted) names, as ``index_add_``; half
        precision summed in float32, as in :meth:`_product`."""
        if _needs_float(x):
            x = x.float()
        return x.new_zeros(rows, x.size(1)).index_add_(0, index, x)

    def _product(self, transpose: bool, x: Tensor) -> Tensor:
        """CSR x dense (or :meth:`_index_sum`, see the class). On a CPU, half-precision input
        (bfloat16 autocast) is summed in float32: CPU has no half CSR kernels; the result is then
        float32. Other devices keep the dtype."""
        index = self._sum_index[transpose]
        if index is not None and x.size(0) <= INDEX_SUM_MAX_ROWS and x.device.type == "cpu":
            return self._index_sum(index, x, self.shape[1] if transpose else self.shape[0])
        if _needs_float(x):
            x = x.float()
        # under autocast, which would cast the product back to half (entered only then: it costs)
        off = (torch.autocast(x.device.type, enabled=False)
               if torch.is_autocast_enabled(x.device.type) else contextlib.nullcontext())
        with off:
            return self._get(transpose, x.dtype) @ x.contiguous()


class _SpMM(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor, op: SparseOp) -> Tensor:  # type: ignore[override]
        ctx.op = op
        return op.apply(x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        return ctx.op.apply_t(grad), None


def spmm(op: SparseOp, x: Tensor) -> Tensor:
    """Differentiable ``op.apply(x)`` whose backward is the transposed sparse product (a plain
    ``op.apply(x)`` where no gradient is recorded: inference skips the autograd.Function)."""
    if x.requires_grad and torch.is_grad_enabled():
        return _SpMM.apply(x, op)
    return op.apply(x)


class EdgeSet:
    """One edge type's edges sorted by target, with gather/scatter operators.

    Args:
        edge_index: long [2, E] (source, target).
        num_src, num_dst: node counts Ns, Nd.

    Attributes:
        perm: long [E] original edge id of each sorted edge.
        src, dst: long [E] sorted edges; ptr: long [Nd + 1] CSR offsets of the targets.
        group_op: with edge features shared by groups of edges (:meth:`repeat_targets`), the
            gather from the G groups to the E edges, else None.
        group_src: the gather of each group's source (the copies of an edge share it), else None.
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
        self._gather_dst = SparseOp(eid, self.dst, (e, num_dst), gather_index=self.dst, csr_t=by_dst,
                                    sum_index_t=self.dst)
        self._scatter_dst = SparseOp(self.dst, eid, (num_dst, e), gather_index_t=self.dst, csr=by_dst,
                                     sum_index=self.dst)

        self.group_op: Optional[SparseOp] = None
        self.group_src: Optional[SparseOp] = None
        self._chunks: dict[int, list[tuple[int, int, "EdgeSet"]]] = {}
        self._repeated: dict[int, tuple["EdgeSet", Tensor]] = {}
        self._masks: dict[Any, Tensor] = {}

    def _group_src_op(self, group_src: Tensor) -> SparseOp:
        """Row selection of the source feature of each group (groups sharing one source)."""
        gid = torch.arange(group_src.numel(), device=group_src.device)
        return SparseOp(gid, group_src, (group_src.numel(), self.num_src), gather_index=group_src)

    def gather_group_src(self, x: Tensor) -> Tensor:
        """[Ns, C] -> [G, C]: x at the source shared by each group's edges (:attr:`group_src`)."""
        if self.group_src is None:
            raise ValueError("the edge groups do not share their sources")
        return spmm(self.group_src, x)

    def repeat_targets(self, k: int) -> tuple["EdgeSet", Tensor]:
        """The edges of every target i repeated for its ``k`` copies i·k + c (c = 0..k−1).

        Builds e.g. the lane->mode edges of K modes per agent from the lane->agent edges without
        sorting: target-major, so already sorted. The ``k`` copies of an edge form a group that
        shares its edge features (one row per sorted edge of this set) and its source.

        Returns:
            (edges over ``num_dst * k`` targets, base [E·k] index of each new sorted edge into
            this set's sorted edges: new attr = sorted attr[base]); built once per ``k``.
        """
        if k not in self._repeated:
            self._repeated[k] = self._repeat_targets(k)
        return self._repeated[k]

    def _repeat_targets(self, k: int) -> tuple["EdgeSet", Tensor]:
        counts = self.ptr[1:] - self.ptr[:-1]  # [Nd]
        dst = torch.arange(self.num_dst * k, device=self.ptr.device).repeat_interleave(
            counts.repeat_interleave(k), output_size=self.num_edges * k)
        new_ptr = _crow(dst, self.num_dst * k)
        base = self.ptr[dst // k] + torch.arange(dst.numel(), device=dst.device) - new_ptr[dst]
        out = EdgeSet(torch.stack([self.src[base], dst]), self.num_src, self.num_dst * k)
        out.group_op = SparseOp(torch.arange(dst.numel(), device=dst.device), base,
                                (dst.numel(), self.num_edges), gather_index=base)
        out.group_src = out._group_src_op(self.src)  # the copies of an edge keep its source
        return out, base

    def chunks(self, max_edges: int) -> list[tuple[int, int, "EdgeSet"]]:
        """Split into consecutive target ranges of about ``max_edges`` edges each (cached).

        Returns:
            (t0, t1, part) per range: ``part`` holds the sorted edges of targets t0..t1-1, with
            targets renumbered from 0 and sources unchanged; its edge features are shared through
            this set's groups, if any (``part.group_op`` maps its edges to the same group rows).
        """
        if max_edges not in self._chunks:
            e, nd = self.num_edges, self.num_dst
            cuts = torch.searchsorted(self.ptr, torch.arange(max_edges, e, max_edges,
                                                             device=self.ptr.device))
            bounds = [0] + sorted(set(int(c) for c in cuts.tolist()) - {0, nd}) + [nd]
            parts = []
            for t0, t1 in zip(bounds[:-1], bounds[1:]):
                e0, e1 = int(self.ptr[t0]), int(self.ptr[t1])
                part = EdgeSet(torch.stack([self.src[e0:e1], self.dst[e0:e1] - t0]), self.num_src,
                               t1 - t0)
                if self.group_op is not None:
                    index = self.group_op.gather_index[e0:e1]
                    part.group_op = SparseOp(torch.arange(e1 - e0, device=index.device), index,
                                             (e1 - e0, self.group_op.shape[1]), gather_index=index)
                parts.append((t0, t1, part))
            self._chunks[max_edges] = parts
        return self._chunks[max_edges]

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

    def has_edges(self, dtype: torch.dtype = torch.bool) -> Tensor:
        """[Nd, 1]: whether each target has an edge (in ``dtype``: 1 / 0), built once per dtype."""
        if dtype not in self._masks:
            has = (self.ptr[1:] > self.ptr[:-1]).unsqueeze(1)
            self._masks[dtype] = has if dtype == torch.bool else has.to(dtype)
        return self._masks[dtype]

    def no_edges(self, dtype: torch.dtype = torch.bool) -> Tensor:
        """[Nd, 1]: whether each target has no edge (in ``dtype``: 1 / 0), built once per dtype."""
        key = ("none", dtype)
        if key not in self._masks:
            none = ~self.has_edges()
            self._masks[key] = none if dtype == torch.bool else none.to(dtype)
        return self._masks[key]

    def segment_max(self, x: Tensor) -> Tensor:
        """[E, C] -> [Nd, C] max over each target's edges (no gradient; -inf for targets without
        edges). A scatter-reduce, not ``torch.segment_reduce`` (slower on a CPU: docs/performance.md,
        "Measured and not kept"; no bench script measures it)."""
        with torch.no_grad():
            out = x.new_full((self.num_dst, x.size(1)), float("-inf"))
            if "dst" not in self._masks:
                self._masks["dst"] = self.dst[:, None]
            return out.scatter_reduce_(0, self._masks["dst"].expand_as(x), x, "amax")

    def sort(self, edge_values: Tensor) -> Tensor:
        """Values [E, *] in the original edge order -> sorted order."""
        return edge_values if self._identity else edge_values.index_select(0, self.perm)

    def unsort(self, edge_values: Tensor) -> Tensor:
        """Values of the sorted edges [E, *] back in the original edge order."""
        if self._identity:
            return edge_values
        return torch.empty_like(edge_values).index_copy_(0, self.perm, edge_values)


#: the edge sets last built by :func:`shared_edge_set`: (id of the edge_index tensor, inference
#: mode) -> (that tensor, a copy of its values, num_src, num_dst, its EdgeSet)
_SHARED: "OrderedDict[tuple[int, bool], tuple[Tensor, Tensor, int, int, EdgeSet]]" = OrderedDict()
SHARED_EDGE_SETS = 8  #: how many :func:`shared_edge_set` keeps (a forward reads 3 edge types)


def shared_edge_set(edge_index: Tensor, num_src: int, num_dst: int) -> EdgeSet:
    """``EdgeSet(edge_index, num_src, num_dst)``, built once for the blocks that read the same
    tensor (M2A_e, M2A_s and M2A_m all read the lane -> agent edges).

    The last :data:`SHARED_EDGE_SETS` are kept with a reference to their tensor and a copy of its
    values; one is reused for the same tensor object holding the same values (an in-place edit
    is seen: inference tensors have no version counter), the same node counts, and calls both
    inside ``torch.inference_mode`` or both outside it (its tensors cannot be saved for a
    backward pass). Another tensor with equal values gets its own: nothing is shared across
    scenes that are not the same objects.
    """
    key = (id(edge_index), torch.is_inference_mode_enabled())
    hit = _SHARED.pop(key, None)  # pop and put back: the most recent last, no lookup to race
    if not (hit is not None and hit[0] is edge_index and hit[2:4] == (num_src, num_dst)
            and hit[1].shape == edge_index.shape and torch.equal(hit[1], edge_index)):
        hit = (edge_index, edge_index.clone(), num_src, num_dst,
               EdgeSet(edge_index, num_src, num_dst))
    _SHARED[key] = hit
    while len(_SHARED) > SHARED_EDGE_SETS:
        try:
            _SHARED.popitem(last=False)
        except KeyError:  # emptied meanwhile (another thread)
            break
    return hit[4]


class LaneAdjacency:
    """The stacked lane relations as sparse operators (see LaneConv).

    ``stacked_index`` rows: source lane j, ``target * R + r``. Relations whose edges start at
    ``sparse_below`` or more of the lanes are *dense*: their features come as one table
    [L*D, C] over all lanes, row ``j * D + d`` for the d-th dense relation. The others (e.g. left
    and right, ~26 % of the lanes each on AV1) are *sparse*: only the rows of their source lanes
    are formed, [S_r, C] for each (stacked in relation order), provided that saves at least
    ``sparse_min_rows`` rows in all (a batch; in a single scene the few extra operations cost
    more than the rows they save, measured in bench/README.md). The operators sum, for every target
    lane i, the rows of its relation-r sources j: ``(A z)_i = Σ_r Σ_{j ∈ N_r(i)} z_{row(j, r)}``.

    Attributes:
        dense_relations: the D dense relation ids, in order.
        sparse_sources: (relation id, long [S_r] sorted source lanes) of each sparse relation.
    """

    def __init__(self, stacked_index: Tensor, num_lanes: int, num_relations: int,
                 sparse_below: float = 0.5, sparse_min_rows: int = 4096) -> None:
        r, device = num_relations, stacked_index.device
        src, target, rel = stacked_index[0], stacked_index[1] // r, stacked_index[1] % r
        used = torch.zeros(r, num_lanes, dtype=torch.bool, device=device)
        used[rel, src] = True
        counts = used.sum(1).tolist()
        sparse = [i for i in range(r) if 0 < counts[i] < sparse_below * num_lanes]
        if sum(num_lanes - counts[i] for i in sparse) < sparse_min_rows:
            sparse = []
        dense = [i for i in range(r) if counts[i] and i not in sparse]
        self.dense_relations = dense
        self.sparse_sources = [(i, used[i].nonzero().squeeze(1)) for i in sparse]
        self.dense_op: Optional[SparseOp] = None
        self.sparse_op: Optional[SparseOp] = None
        if sparse:
            is_sparse = torch.zeros(r, dtype=torch.bool, device=device)
            is_sparse[sparse] = True
            on_sparse = is_sparse[rel]  # [E]
            # row of (j, r) in the stacked sparse table: offset of r + rank of j among r's sources
            offset = torch.zeros(r, dtype=torch.long, device=device)
            offset[sparse] = torch.tensor([0] + [counts[i] for i in sparse[:-1]],
                                          device=device).cumsum(0)
            rank = used.cumsum(1) - 1  # [R, L]
            s_src, s_rel = src[on_sparse], rel[on_sparse]
            self.sparse_op = SparseOp(target[on_sparse], offset[s_rel] + rank[s_rel, s_src],
                                      (num_lanes, sum(counts[i] for i in sparse)), sparse_rows_t=True)
            src, target, rel = src[~on_sparse], target[~on_sparse], rel[~on_sparse]
        if dense:
            pos = torch.full((r,), -1, dtype=torch.long, device=device)  # place among the dense
            pos[dense] = torch.arange(len(dense), device=device)
            self.dense_op = SparseOp(target, src * len(dense) + pos[rel],
                                     (num_lanes, num_lanes * len(dense)), sparse_rows_t=True)

    def propagate(self, dense: Optional[Tensor], sparse: Optional[Tensor]) -> Optional[Tensor]:
        """Sums per target lane [L, C] of the dense table [L*D, C] and the stacked sparse rows
        [ΣS_r, C] (each None when there are no such relations); None when both are."""
        out = spmm(self.dense_op, dense) if self.dense_op is not None else None
        if self.sparse_op is not None:
            part = spmm(self.sparse_op, sparse)
            out = part if out is None else out + part
        return out
