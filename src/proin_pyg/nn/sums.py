"""The layers' neighbourhood sums, written as ``index_add_``, and the softmax's maximum (issue 25).

PyG's sum aggregation broadcasts the index and calls ``scatter_add_``, which ONNX exports as
``ScatterElements`` (slow in onnxruntime: one update per element, not per row); the same sum as
``index_add_`` exports as ``ScatterND`` with a row index (docs/export.md, "Sums that export well",
has the timings of ``bench/export_layers.py``). Eager
results are the same sums (float32 rounding: the order of the additions may differ).

The softmax's maximum runs PyG's ``scatter(reduce="max")`` in eager PyTorch; under ONNX export it
is :func:`index_max`, which :func:`proin_pyg.export.translations` writes as one ``ScatterND``
with ``reduction="max"`` (PyG's export form is two ``ScatterElements``, slow in onnxruntime).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def index_sum(src: Tensor, index: Tensor, dim_size: Optional[int] = None) -> Tensor:
    """out[i] = Σ_{e: index[e] = i} src[e].

    Shapes: src [E, *], index long [E] -> [dim_size, *] (``dim_size`` default: index.max() + 1).
    """
    if dim_size is None:
        dim_size = int(index.max()) + 1 if index.numel() else 0
    return src.new_zeros((dim_size, *src.shape[1:])).index_add_(0, index, src)


def index_max(src: Tensor, index: Tensor, dim_size: int) -> Tensor:
    """out[i] = max_{e: index[e] = i} src[e] (per channel); -inf where no entry has index i.

    ``index_reduce_(0, index, src, "amax")`` into a -inf table: under ONNX export
    (:func:`proin_pyg.export.translations`) one ``ScatterND`` with ``reduction="max"`` and a row
    index. Shapes: src [E, *], index long [E] -> [dim_size, *].
    """
    return src.new_full((dim_size, *src.shape[1:]), float("-inf")).index_reduce_(0, index, src, "amax")


def segment_softmax(src: Tensor, index: Tensor, num_nodes: Optional[int] = None) -> Tensor:
    """Softmax of ``src`` over the entries of each target (PyG's ``softmax(src, index)``, the same
    formula: max-shifted, + 1e-16 in the denominator), its sum as :func:`index_sum` (ONNX
    ScatterND); the maximum is PyG's ``scatter(reduce="max")`` in eager PyTorch (unchanged bits
    and speed) and :func:`index_max` under ONNX export (ScatterND, max). The two maxima differ
    only at targets without entries (0 and -inf), which no entry reads.

    Shapes: src [E, C], index long [E] -> [E, C].
    """
    from torch_geometric.utils import scatter

    if num_nodes is None:
        num_nodes = int(index.max()) + 1 if index.numel() else 0
    if torch.onnx.is_in_onnx_export():  # (PyG's is_in_onnx_export() is False under dynamo=True)
        src_max = index_max(src.detach(), index, num_nodes)
    else:
        src_max = scatter(src.detach(), index, 0, dim_size=num_nodes, reduce="max")
    out = (src - src_max.index_select(0, index)).exp()
    out_sum = index_sum(out, index, num_nodes) + 1e-16
    return out / out_sum.index_select(0, index)
