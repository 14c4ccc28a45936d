"""Compact, exact, atomic serialisation of one scenario graph (one file per scene).

Container (``.scene``, format version 2), chosen because loading must cost well under a
millisecond: ``torch.load`` of a zip archive or ``np.load`` of an ``.npz`` spends its time in
archive bookkeeping (a directory entry and a header per array) and stores those per array, and
neither gives pickle-free raw views (bench/data.py measures the loading rate and the bytes per
scene of this format: bench/README.md, "Data processing and loading"). The layout (integers little-endian) is::

    b"PSG2" | uint32 header length H | uint64 file length | uint32 CRC-32 of everything after
    these 20 bytes | H bytes of zlib-compressed UTF-8 JSON | padding | payload

The file length and the checksum make an empty, truncated, extended or bit-flipped file a
:class:`CorruptSceneError` naming the file (checking them is one CRC-32 pass over bytes already read,
included in bench/data.py's loading rate); a dataset rebuilds
such a scene from its raw input.

The header lists every stored value in insertion order as
``[store, attribute, codec, dtype, shape, offset, nbytes, extra]`` (``store``: null for graph
attributes, a node type string, or an edge type list); array data lie in the payload at 8-byte
aligned offsets and are read back as zero-copy views of one buffer, then cast to their original
dtype. Codecs (all exact; the encoder verifies every derived value and falls back otherwise):

- ``raw``: the bytes as they are (float32 positions and features).
- ``int``: integers narrowed to the smallest of uint8 / int16 / int32 / int64 that holds them
  (edge indices, agent types).
- ``bits``: booleans bit-packed with ``numpy.packbits``.
- ``zeros``: an all-zero tensor, no payload (test-split futures).
- ``json``: non-tensor values (strings, numbers, ``track_id`` lists) inside the header.
- ``flag``: ``agent.x`` [N, T, 3] as float32 displacements + bit-packed valid flags.
- ``lanex``: ``lane.x`` [L, 4 + A] as float32 geometry + bit-packed binary attributes, one row
  per lane (run of equal ``lane_id``) when they are constant along the lane, else per node.
- ``rle``: ``lane.lane_id`` as one id per run + run lengths.
- ``same``: ``lane.pos`` when it equals ``lane.x[:, 2:4]`` (the schema: pos = (Cx, Cy)).
- ``chain``: ``('lane', 'pre_d', 'lane').edge_index`` as only its edges that are not the
  within-lane chain i -> i + d (those follow from ``lane_id``: a lane's nodes are consecutive),
  when the edges are sorted by (source, target); only the edges that leave a lane remain, more of
  them the larger d.
- ``rev``: ``('lane', 'suc_d', 'lane').edge_index`` when it is ``pre_d``'s edge_index with its
  two rows swapped (source d hops after the target = reversed pre_d edge).

Files are written atomically by :func:`proin_pyg.files.atomic_path`: a temporary file in the
destination folder, fsynced, then renamed onto the final name (a crash, kill or power loss never
leaves a partial file under the final name).
"""
from __future__ import annotations

import copy
import json
import math
import os
import re
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from proin_pyg.files import TEMP_PREFIX, atomic_write_bytes

MAGIC = b"PSG2"
OLD_MAGICS = (b"PSG1",)
SUFFIX = ".scene"
_PREFIX = struct.Struct("<4sIQI")  # magic, header length, file length, CRC-32 of the rest
_ALIGN = 8
_INT_TYPES = (np.uint8, np.int16, np.int32, np.int64)

StoreKey = str | tuple[str, str, str] | None


# ----------------------------------------------------------------------------------------------
# encoding


class _Writer:
    """Accumulates header entries and the aligned payload."""

    def __init__(self) -> None:
        self.entries: list[list[Any]] = []
        self.chunks: list[bytes] = []
        self.size = 0
        self.memo: dict[str, Any] = {}  # values several codecs derive (lane run ends)

    def array(self, arr: np.ndarray) -> tuple[str, list[int], int, int]:
        """Append ``arr``; returns (numpy dtype name, shape, offset, nbytes)."""
        arr = np.ascontiguousarray(arr)
        pad = -self.size % _ALIGN
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        offset = self.size
        data = arr.tobytes()
        self.chunks.append(data)
        self.size += len(data)
        return arr.dtype.name, list(arr.shape), offset, len(data)

    def add(self, store: StoreKey, name: str, codec: str, arrays: list[np.ndarray],
            dtype: str, shape: list[int], extra: Any = None) -> None:
        """One header entry; ``arrays`` go to the payload (their dtypes/offsets ride in extra)."""
        parts = [self.array(a) for a in arrays]
        key = list(store) if isinstance(store, tuple) else store
        self.entries.append([key, name, codec, dtype, shape, parts, extra])

    def tobytes(self) -> bytes:
        header = zlib.compress(json.dumps({"v": 2, "e": self.entries}, separators=(",", ":")).encode(), 6)
        body = [header, *self._payload(len(header))]
        crc = 0
        for part in body:
            crc = zlib.crc32(part, crc)
        size = _PREFIX.size + sum(len(part) for part in body)
        return b"".join([_PREFIX.pack(MAGIC, len(header), size, crc), *body])

    def _payload(self, header_len: int) -> list[bytes]:
        # Align the payload start so that in-payload offsets stay aligned in the file.
        start = _PREFIX.size + header_len
        return [b"\0" * (-start % _ALIGN), *self.chunks]


def _narrow(arr: np.ndarray) -> np.ndarray:
    """Integers in the smallest of uint8/int16/int32/int64 that holds their range."""
    if arr.size == 0:
        return arr.astype(np.uint8)
    lo, hi = int(arr.min()), int(arr.max())
    for t in _INT_TYPES:
        info = np.iinfo(t)
        if info.min <= lo and hi <= info.max:
            return arr.astype(t)
    return arr


def _runs(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run-length encoding of [L] ids -> (run values [R], run lengths [R])."""
    if ids.size == 0:
        return ids[:0], np.zeros(0, np.int64)
    change = np.empty(ids.size, dtype=bool)
    change[0] = True
    np.not_equal(ids[1:], ids[:-1], out=change[1:])
    starts = np.flatnonzero(change)
    lengths = np.diff(starts, append=ids.size)
    return ids[starts], lengths


def _is_binary(a: np.ndarray) -> bool:
    return bool(((a == 0) | (a == 1)).all())


def _encode_tensor(w: _Writer, store: StoreKey, name: str, t: Tensor) -> None:
    """Generic codecs: zeros / bits / int / raw."""
    dtype = str(t.dtype).removeprefix("torch.")
    shape = list(t.shape)
    arr = t.detach().cpu().numpy()
    if t.numel() > 0 and not arr.any():
        w.add(store, name, "zeros", [], dtype, shape)
    elif t.dtype == torch.bool:
        w.add(store, name, "bits", [np.packbits(arr.reshape(-1))], dtype, shape)
    elif not t.is_floating_point() and not t.is_complex():
        w.add(store, name, "int", [_narrow(arr)], dtype, shape)
    else:
        w.add(store, name, "raw", [arr], dtype, shape)


def _encode_agent_x(w: _Writer, t: Tensor) -> bool:
    arr = t.numpy()
    if t.dtype != torch.float32 or t.dim() != 3 or t.size(-1) != 3 or not _is_binary(arr[..., 2]):
        return False
    flags = np.packbits(arr[..., 2].astype(bool).reshape(-1))
    w.add("agent", "x", "flag", [arr[..., :2], flags], "float32", list(t.shape))
    return True


def _encode_lane_x(w: _Writer, t: Tensor, lane_id: Tensor | None) -> bool:
    arr = t.numpy()
    if t.dtype != torch.float32 or t.dim() != 2 or t.size(1) < 4 or not _is_binary(arr[:, 4:]):
        return False
    attrs = arr[:, 4:].astype(bool)
    per_lane = False
    if lane_id is not None and lane_id.numel() == t.size(0) and t.size(0) > 0:
        _, lengths = _runs(lane_id.numpy())
        starts = np.r_[0, np.cumsum(lengths)[:-1]]
        rows = attrs[starts]
        if np.array_equal(np.repeat(rows, lengths, axis=0), attrs):
            attrs, per_lane = rows, True
    bits = np.packbits(attrs.reshape(-1))
    w.add("lane", "x", "lanex", [arr[:, :4], bits], "float32", list(t.shape),
          [per_lane, list(attrs.shape)])
    return True


def _run_end(lengths: np.ndarray) -> np.ndarray:
    """[L] index one past the last node of each node's run."""
    return np.repeat(np.cumsum(lengths), lengths)


def _chain_edges(run_end: np.ndarray, hops: int) -> np.ndarray:
    """Sorted keys src·L + dst of the within-lane ``pre_hops`` edges (i -> i + hops, same run)."""
    num = run_end.size
    src = np.flatnonzero(np.arange(hops, num + hops) < run_end)
    return src * (num + 1) + hops


def _encode_chain(w: _Writer, data: HeteroData, store: tuple[str, str, str], value: Tensor) -> bool:
    """``pre_d`` as the within-lane chain (derived from ``lane_id``) + the other edges.

    Applies when the edges are sorted by (source, target), unique, and include every
    within-lane edge i -> i + d (nodes of a lane are consecutive, in driving order).
    """
    lane_id = data["lane"].get("lane_id")
    if not isinstance(lane_id, Tensor) or lane_id.dim() != 1 or value.dtype != torch.int64 \
            or value.dim() != 2 or value.size(0) != 2 or lane_id.numel() == 0:
        return False
    hops, num = int(store[1][4:]), lane_id.numel()
    index = value.numpy()
    keys = index[0] * num + index[1]
    if keys.size and (index.min() < 0 or index.max() >= num or np.any(np.diff(keys) <= 0)):
        return False
    run_end = w.memo.get("run_end")
    if run_end is None:
        run_end = w.memo["run_end"] = _run_end(_runs(lane_id.numpy())[1])
    chain = _chain_edges(run_end, hops)
    # both sorted and unique: membership by binary search (np.isin sorts them again)
    pos = np.searchsorted(keys, chain)
    if chain.size and (pos[-1] >= keys.size or not np.array_equal(keys[pos], chain)):
        return False
    inside = np.zeros(keys.size, dtype=bool)
    inside[pos] = True
    rest = index[:, ~inside]
    w.add(store, "edge_index", "chain", [_narrow(rest)], "int64", list(value.shape), hops)
    return True


def _encode_special(w: _Writer, data: HeteroData, store: StoreKey, name: str, value: Tensor) -> bool:
    """Scene-specific codecs; False when none applies (the value is then stored generically)."""
    if store == "agent" and name == "x":
        return _encode_agent_x(w, value)
    if store == "lane" and name == "x":
        return _encode_lane_x(w, value, data["lane"].get("lane_id"))
    if store == "lane" and name == "lane_id" and value.dim() == 1 and not value.is_floating_point():
        ids, lengths = _runs(value.numpy())
        w.add("lane", name, "rle", [_narrow(ids), _narrow(lengths)],
              str(value.dtype).removeprefix("torch."), list(value.shape))
        return True
    if store == "lane" and name == "pos":
        x = data["lane"].get("x")
        if isinstance(x, Tensor) and x.dim() == 2 and x.size(1) >= 4 and x.dtype == value.dtype \
                and torch.equal(x[:, 2:4], value):
            w.add("lane", name, "same", [], str(value.dtype).removeprefix("torch."), list(value.shape))
            return True
        return False
    if isinstance(store, tuple) and name == "edge_index" and store[0] == store[2] == "lane" \
            and re.fullmatch(r"pre_\d+", store[1]):
        return _encode_chain(w, data, store, value)
    if isinstance(store, tuple) and name == "edge_index" and store[1].startswith("suc_"):
        pre = ("lane", "pre_" + store[1][4:], "lane")
        if pre in data.edge_types:
            pre_index = data[pre].get("edge_index")
            if isinstance(pre_index, Tensor) and pre_index.dtype == value.dtype \
                    and torch.equal(pre_index.flip(0), value):
                w.add(store, name, "rev", [], str(value.dtype).removeprefix("torch."),
                      list(value.shape), list(pre))
                return True
    return False


def _json_value(value: Any) -> bool:
    if isinstance(value, (str, int, float, bool)) or value is None:
        return True
    if isinstance(value, (list, tuple)):
        return all(isinstance(v, (str, int, float, bool)) for v in value)
    return False


def encode_scene(data: HeteroData) -> bytes:
    """Serialise a scenario graph (any HeteroData of tensors and JSON-able values) to bytes.

    Raises:
        TypeError: a value is neither a tensor nor a str / number / bool / list of those.
    """
    w = _Writer()
    for store in data.stores:
        key: StoreKey = store._key
        for name, value in store.items():
            if isinstance(value, Tensor):
                if not _encode_special(w, data, key, name, value):
                    _encode_tensor(w, key, name, value)
            elif _json_value(value):
                kind = "tuple" if isinstance(value, tuple) else None
                w.add(key, name, "json", [], kind or type(value).__name__, [],
                      list(value) if isinstance(value, tuple) else value)
            else:
                raise TypeError(f"cannot store {key}.{name} of type {type(value).__name__}")
    return w.tobytes()


# ----------------------------------------------------------------------------------------------
# decoding


def _view(buf: bytearray, base: int, part: list[Any]) -> np.ndarray:
    dtype, shape, offset, nbytes = part
    count = nbytes // np.dtype(dtype).itemsize
    return np.frombuffer(buf, dtype=dtype, count=count, offset=base + offset).reshape(shape)


_TORCH_DTYPES: dict[str, torch.dtype] = {}
_NUMPY_CASTS = {name: np.dtype(name) for name in
                ("int64", "int32", "int16", "uint8", "int8", "float32", "float64")}


def _torch_dtype(name: str) -> torch.dtype:
    dtype = _TORCH_DTYPES.get(name)
    if dtype is None:
        dtype = _TORCH_DTYPES[name] = getattr(torch, name)
        if not isinstance(dtype, torch.dtype):
            raise ValueError(f"not a torch dtype: {name!r}")
    return dtype


def _tensor(arr: np.ndarray, dtype: str) -> Tensor:
    """Torch tensor of ``arr`` cast to ``dtype`` (no copy when it already matches)."""
    cast = _NUMPY_CASTS.get(dtype)
    if cast is not None and arr.dtype != cast:
        return torch.from_numpy(arr.astype(cast))  # numpy's cast is cheaper for small arrays
    target = _torch_dtype(dtype)
    t = torch.from_numpy(arr)
    return t if t.dtype == target else t.to(target)


def _unbits(bits: np.ndarray, shape: list[int]) -> np.ndarray:
    count = math.prod(shape)
    return np.unpackbits(bits, count=count).reshape(shape)


def _decode_value(entry: list[Any], buf: bytearray, base: int, stores: dict) -> Any:
    store, name, codec, dtype, shape, parts, extra = entry
    arrays = [_view(buf, base, p) for p in parts]
    if codec == "raw" or codec == "int":
        return _tensor(arrays[0], dtype)
    if codec == "json":
        return tuple(extra) if dtype == "tuple" else extra
    if codec == "zeros":
        return torch.zeros(shape, dtype=_torch_dtype(dtype))
    if codec == "bits":
        return torch.from_numpy(_unbits(arrays[0], shape).view(np.bool_))
    if codec == "flag":
        out = np.empty(shape, np.float32)
        out[..., :2] = arrays[0]
        out[..., 2] = _unbits(arrays[1], shape[:-1])
        return torch.from_numpy(out)
    if codec == "lanex":
        return _decode_lane_x(arrays, shape, extra, stores)
    if codec == "rle":
        lengths = arrays[1].astype(np.int64)
        stores[_LENGTHS] = lengths
        return _tensor(np.repeat(arrays[0].astype(np.int64), lengths), dtype)
    if codec == "same":
        return stores["lane"]["x"][:, 2:4].clone()
    if codec == "chain":
        run_end = stores.get(_RUN_END)
        if run_end is None:
            run_end = stores[_RUN_END] = _run_end(_lane_lengths(stores))
        num = run_end.size
        rest = arrays[0].astype(np.int64)
        keys = np.concatenate([_chain_edges(run_end, int(extra)), rest[0] * num + rest[1]])
        keys.sort(kind="stable")  # two sorted runs: a merge
        out = np.empty((2, keys.size), dtype=np.int64)
        np.divmod(keys, num, out=(out[0], out[1]))
        return torch.from_numpy(out)
    if codec == "rev":
        return stores[tuple(extra)]["edge_index"].flip(0)
    raise ValueError(f"unknown codec {codec!r}")


def _decode_lane_x(arrays: list[np.ndarray], shape: list[int], extra: list[Any],
                   stores: dict) -> Tensor:
    per_lane, attr_shape = extra
    out = np.empty(shape, np.float32)
    out[:, :4] = arrays[0]
    attrs = _unbits(arrays[1], attr_shape)
    if per_lane:
        attrs = np.repeat(attrs, _lane_lengths(stores), axis=0)
    out[:, 4:] = attrs
    return torch.from_numpy(out)


_LENGTHS = "#lane-run-lengths"  # decode-time caches inside the ``stores`` dict
_RUN_END = "#lane-run-end"


def _lane_lengths(stores: dict) -> np.ndarray:
    """Run lengths of the decoded ``lane.lane_id`` (kept from its ``rle`` codec when possible)."""
    lengths = stores.get(_LENGTHS)
    if lengths is None:
        lane_id = stores.get("lane", {}).get("lane_id")
        if lane_id is None:
            raise ValueError("lane codecs need lane.lane_id stored")
        lengths = stores[_LENGTHS] = _runs(lane_id.numpy())[1]
    return lengths


_RANK = {"rle": 0, "rev": 3, "same": 2, "lanex": 1, "chain": 2}


def _order(entries: list[list[Any]]) -> list[int]:
    """Decoding order: values that others derive from first (lane_id, lane.x, pre_d)."""
    return sorted(range(len(entries)), key=lambda i: _RANK.get(entries[i][2], 1))


class CorruptSceneError(ValueError):
    """A ``.scene`` file (or buffer) that is empty, truncated, altered or of another format."""

    def __init__(self, path: str | os.PathLike | None, problem: str) -> None:
        self.path, self.problem = path, problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


def check_scene(buf: bytes | bytearray, path: str | os.PathLike | None = None) -> int:
    """Verify magic, length and checksum of a serialised scene; returns the header length.

    Raises:
        CorruptSceneError: naming ``path`` and what is wrong.
    """
    if len(buf) == 0:
        raise CorruptSceneError(path, "empty scene file")
    if bytes(buf[:4]) in OLD_MAGICS:
        raise CorruptSceneError(path, "scene file of an older storage format (rebuild the processed folder)")
    if len(buf) < _PREFIX.size or bytes(buf[:4]) != MAGIC:
        raise CorruptSceneError(path, "not a proin_pyg scene file (bad magic)")
    _, hlen, size, crc = _PREFIX.unpack_from(buf, 0)
    if size != len(buf):
        raise CorruptSceneError(path, f"truncated or extended scene file ({len(buf)} bytes, header says {size})")
    if zlib.crc32(memoryview(buf)[_PREFIX.size:]) != crc:
        raise CorruptSceneError(path, "scene file fails its checksum (altered on disk)")
    return hlen


def decode_scene(buf: bytes | bytearray, cls: type[HeteroData] | None = None,
                 path: str | os.PathLike | None = None) -> HeteroData:
    """Inverse of :func:`encode_scene`; ``cls`` defaults to :class:`ScenarioGraph`.

    Raises:
        CorruptSceneError: (naming ``path``) the bytes are not an intact scene.
    """
    hlen = check_scene(buf, path)
    if not isinstance(buf, bytearray):
        buf = bytearray(buf)  # writable, so torch.from_numpy views raise no warning
    try:
        entries = json.loads(zlib.decompress(buf[_PREFIX.size:_PREFIX.size + hlen]))["e"]
    except (zlib.error, ValueError, KeyError, TypeError) as exc:
        raise CorruptSceneError(path, f"unreadable scene header: {exc}") from exc
    base = _PREFIX.size + hlen
    base += -base % _ALIGN
    stores: dict[Any, dict[str, Any]] = {}
    values: list[Any] = [None] * len(entries)
    for i in _order(entries):
        store, name = entries[i][0], entries[i][1]
        key = tuple(store) if isinstance(store, list) else store
        values[i] = _decode_value(entries[i], buf, base, stores)
        stores.setdefault(key, {})[name] = values[i]
    return _assemble(entries, values, cls or _scenario_graph())


_TEMPLATES: dict[tuple, HeteroData] = {}


def _template(cls: type[HeteroData], keys: tuple) -> HeteroData:
    """An empty graph with the stores ``keys`` (copying one is faster than creating stores)."""
    template = _TEMPLATES.get((cls, keys))
    if template is None:
        template = cls()
        for key in keys:
            template[key]._mapping  # creates the (empty) store
        _TEMPLATES[(cls, keys)] = template
    return copy.copy(template)


def _assemble(entries: list[list[Any]], values: list[Any], cls: type[HeteroData]) -> HeteroData:
    """Build the graph with stores and attributes in their original insertion order."""
    keys: dict[Any, None] = {}
    for entry in entries:
        store = entry[0]
        if store is not None:
            keys[tuple(store) if isinstance(store, list) else store] = None
    out = _template(cls, tuple(keys))
    glob = out._global_store._mapping
    stores = {key: out[key]._mapping for key in keys}
    for entry, value in zip(entries, values):
        store = entry[0]
        # Filling the stores' mappings directly is what ``store[name] = value`` does for
        # non-None values, without its per-attribute dispatch (a third of the decode time).
        if store is None:
            glob[entry[1]] = value
        else:
            stores[tuple(store) if isinstance(store, list) else store][entry[1]] = value
    return out


def _scenario_graph() -> type[HeteroData]:
    from proin_pyg.data.scene_builder import ScenarioGraph

    return ScenarioGraph


# ----------------------------------------------------------------------------------------------
# files


def save_scene(data: HeteroData, path: str | os.PathLike) -> int:
    """Atomically write ``data`` to ``path``; returns the number of bytes written."""
    payload = encode_scene(data)
    atomic_write_bytes(path, payload)
    return len(payload)


def load_scene(path: str | os.PathLike, cls: type[HeteroData] | None = None) -> HeteroData:
    """Read a scene written by :func:`save_scene`.

    Raises:
        CorruptSceneError: the file is empty, truncated, altered or of an older format (names it).
    """
    with open(path, "rb") as f:
        buf = bytearray(os.fstat(f.fileno()).st_size)
        f.readinto(buf)
    return decode_scene(buf, cls, path)
