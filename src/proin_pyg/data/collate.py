"""Batching scenario graphs: ``Batch.from_data_list``'s result, one vectorised step per attribute.

PyG's collation handles any attribute generically: per attribute it asks every scene for its
increment (``__inc__``) and adds it scene by scene before one concatenation. For
:class:`~proin_pyg.data.scene.ScenarioGraph`, whose increments are node counts by a fixed rule
(:meth:`~proin_pyg.data.scene.ScenarioGraph.increment_of`), :func:`collate_scenes` reads the node
counts once per batch and adds all offsets of an attribute in one operation; values that are not
tensors go through PyG's own collation. The result is a ``torch_geometric.data.Batch`` with the same
attributes, slices and increments as ``Batch.from_data_list`` (tested), so ``get_example``,
``to_data_list`` and device transfer work as usual. Faster: no per-scene, per-attribute
``__inc__`` call and addition (bench/collate.py against ``Batch.from_data_list``: bench/README.md,
"Batching").
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import get_worker_info
from torch_geometric.data import Batch, HeteroData
from torch_geometric.data.collate import _collate as pyg_collate
from torch_geometric.data.storage import NodeStorage


def _cumsum(counts: Tensor) -> Tensor:
    """[B] -> [B + 1] exclusive prefix sums (PyG's slice layout)."""
    out = counts.new_zeros(counts.numel() + 1)
    torch.cumsum(counts, 0, out=out[1:])
    return out


def _cat(values: Sequence[Tensor], dim: int) -> Tensor:
    """``torch.cat``; in a DataLoader worker straight into shared memory (as PyG does), which
    saves the copy that sending the batch to the main process would make."""
    out = None
    if get_worker_info() is not None:
        elem = values[0]
        shape = list(elem.shape)
        shape[dim] = sum(v.shape[dim] for v in values)
        nbytes = math.prod(shape) * elem.element_size()
        storage = elem.untyped_storage()._new_shared(nbytes, device=elem.device)
        out = elem.new(storage).resize_(*shape)
    return torch.cat(values, dim=dim, out=out)


def collate_scenes(data_list: Sequence[HeteroData]) -> Batch:
    """Batch scenario graphs (a ``collate_fn`` for ``torch.utils.data.DataLoader``).

    Args:
        data_list: scenes of one class with the same stores and attributes (as a dataset yields
            them). Scenes of a class without ``increment_of`` (plain ``HeteroData``) are handed to
            ``Batch.from_data_list``.

    Returns:
        the ``Batch`` that ``Batch.from_data_list(data_list)`` returns.
    """
    first = data_list[0]
    rule = getattr(type(first), "increment_of", None)
    if rule is None or isinstance(first, Batch):
        return Batch.from_data_list(list(data_list))
    out = Batch(_base_cls=type(first))
    out.stores_as(first)
    by_key: dict[Any, list] = {store._key: [] for store in first.stores}
    for data in data_list:
        for store in data.stores:
            by_key[store._key].append(store)
    counts = {t: torch.tensor([d._node_store_dict[t].num_nodes for d in data_list])
              for t in first.node_types}
    offsets: dict[Any, Tensor] = {t: _cumsum(c) for t, c in counts.items()}  # [B + 1]
    slice_dict: dict[Any, dict] = {}
    inc_dict: dict[Any, dict] = {}
    for out_store in out.stores:
        key = out_store._key
        stores = by_key[key]
        for attr in stores[0].keys():
            values = [store[attr] for store in stores]
            if attr == "num_nodes":
                out_store._num_nodes = values
                out_store.num_nodes = sum(values)
                continue
            if attr == "ptr":
                continue
            elem = values[0]
            inc_types = rule(attr, key)
            if (inc_types is not None and isinstance(elem, Tensor) and elem.layout == torch.strided
                    and elem.dim() > 0):
                value, slices, incs = _collate_tensor(first, attr, values, stores[0], inc_types,
                                                      offsets)
            else:  # strings, lists, scalars, or an increment only __inc__ knows
                value, slices, incs = pyg_collate(attr, values, list(data_list), stores, True)
            out_store[attr] = value
            if key is None:
                slice_dict[attr], inc_dict[attr] = slices, incs
            else:
                slice_dict.setdefault(key, {})[attr] = slices
                inc_dict.setdefault(key, {})[attr] = incs
        if isinstance(stores[0], NodeStorage) and stores[0].can_infer_num_nodes:
            out_store.batch = torch.from_numpy(np.repeat(np.arange(len(stores)), counts[key].numpy()))
            out_store.ptr = offsets[key].clone()  # its own tensor, as PyG makes it
    out._num_graphs = len(data_list)
    out._slice_dict = slice_dict
    out._inc_dict = inc_dict
    return out


def _collate_tensor(first: HeteroData, attr: str, values: list[Tensor], store: Any,
                    inc_types: tuple[str, ...], offsets: dict[Any, Tensor]
                    ) -> tuple[Tensor, Tensor, Tensor]:
    """One tensor attribute: (concatenation with offsets added, slices [B + 1], increments).

    ``inc_types``: () no increment, (t,) node counts of type t, (s, d) one row per type.
    ``offsets``: node type -> [B + 1] prefix sums of the node counts (pairs of types are added)."""
    cat_dim = first.__cat_dim__(attr, values[0], store)
    if cat_dim is None:  # stacked along a new leading dimension
        values, cat_dim = [v.unsqueeze(0) for v in values], 0
    dim = cat_dim if cat_dim >= 0 else values[0].dim() + cat_dim
    sizes = np.fromiter((v.shape[dim] for v in values), np.int64, len(values))
    slices = torch.from_numpy(np.concatenate([np.zeros(1, np.int64), np.cumsum(sizes)]))
    if not inc_types:
        return _cat(values, dim), slices, torch.zeros(len(values), dtype=torch.long)
    value = _cat(values, dim)
    if len(inc_types) == 1:  # scalar increments
        incs = offsets[inc_types[0]][:-1]
        _add_increments(value, incs, sizes, dim)
        return value, slices, incs
    # (source type, target type): one row per type, e.g. edge_index [2, E]; formed once per
    # batch for each pair of types (kept in ``offsets`` under the pair)
    incs = offsets.get(inc_types)
    if incs is None:
        incs = offsets[inc_types] = torch.stack([offsets[t][:-1] for t in inc_types], 1)  # [B, rows]
    _add_increments(value, incs, sizes, dim)
    return value, slices, incs.unsqueeze(-1)


def _add_increments(value: Tensor, incs: Tensor, sizes: np.ndarray, dim: int) -> None:
    """In place: ``value`` += each item's increment, repeated over its ``sizes`` entries along
    ``dim``. ``incs`` [B] (one per item) or [B, rows] (one per row of ``value``'s other dimension,
    e.g. edge_index [2, E]). numpy's repeat and in-place add on the CPU (less per-call overhead than
    torch's ``repeat_interleave`` at these sizes; part of bench/collate.py's figure), torch's
    elsewhere."""
    if not value.numel():
        return
    if value.device.type != "cpu" or value.requires_grad:
        counts = torch.from_numpy(sizes).to(value.device)
        per_item = incs.repeat_interleave(counts, dim=0).to(value.dtype)  # [total] or [total, rows]
        if per_item.dim() == 1:
            shape = [1] * value.dim()
            shape[dim] = -1
            value += per_item.view(shape)
        else:
            value += per_item.t() if dim == value.dim() - 1 else per_item
        return
    out = value.numpy()
    inc = incs.numpy().astype(out.dtype, copy=False)
    if inc.ndim == 1:
        shape = [1] * out.ndim
        shape[dim] = -1
        out += np.repeat(inc, sizes).reshape(shape)
    elif dim == out.ndim - 1:  # [rows, total]
        out += np.repeat(inc.T, sizes, axis=1)
    else:  # [total, rows]
        out += np.repeat(inc, sizes, axis=0)
