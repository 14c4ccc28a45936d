"""The layers' neighbourhood sum, written as ``index_add_`` (issue 25).

PyG's sum aggregation broadcasts the index and calls ``scatter_add_``, which ONNX exports as
``ScatterElements`` (slow in onnxruntime: one update per element, not per row); the same sum as
``index_add_`` exports as ``ScatterND`` with a row index (docs/export.md, "Sums that export well",
has the timings of ``bench/export_layers.py``). Eager
results are the same sums (float32 rounding: the order of the additions may differ).
"""
from __future__ import annotations

from typing import Optional

from torch import Tensor


def index_sum(src: Tensor, index: Tensor, dim_size: Optional[int] = None) -> Tensor:
    """out[i] = Σ_{e: index[e] = i} src[e].

    Shapes: src [E, *], index long [E] -> [dim_size, *] (``dim_size`` default: index.max() + 1).
    """
    if dim_size is None:
        dim_size = int(index.max()) + 1 if index.numel() else 0
    return src.new_zeros((dim_size, *src.shape[1:])).index_add_(0, index, src)


def segment_softmax(src: Tensor, index: Tensor, num_nodes: Optional[int] = None) -> Tensor:
    """Softmax of ``src`` over the entries of each target (PyG's ``softmax(src, index)``, the same
    formula: max-shifted, + 1e-16 in the denominator), its sum as :func:`index_sum` (ONNX
    ScatterND); the maximum stays PyG's ``scatter(reduce="max")`` (ONNX ScatterElements, max).

    Shapes: src [E, C], index long [E] -> [E, C].
    """
    from torch_geometric.utils import scatter

    if num_nodes is None:
        num_nodes = int(index.max()) + 1 if index.numel() else 0
    src_max = scatter(src.detach(), index, 0, dim_size=num_nodes, reduce="max")
    out = (src - src_max.index_select(0, index)).exp()
    out_sum = index_sum(out, index, num_nodes) + 1e-16
    return out / out_sum.index_select(0, index)
