"""Lane nodes and lane->lane edges of a scene (LaneGCN-style), vectorised.

A lane with P centerline points gives P - 1 nodes, one per segment. Edge conventions follow
docs/schema.md: ``edge_index`` [2, E], row 0 = source, row 1 = target.

* ``pre_d``: source is d hops before the target along the node-level chain (within a lane, and from
  the last node of a lane to the first node of each successor lane);
* ``suc_d``: source is d hops after the target;
* ``left`` / ``right``: source is the nearest node of the target's left/right neighbour lane (or of
  that lane's predecessor/successor lanes), kept within 6 m and heading difference < pi/4.

The lane-level "next" relation is the union of the successor lists and the inverted predecessor
lists, so a topology recorded on one side only still connects.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import ScenarioError
from .types import Lane, LaneMap, gather_ranges

NEIGHBOUR_MAX_DIST = 6.0
NEIGHBOUR_MAX_ANGLE = np.pi / 4


@dataclass
class LaneNodes:
    """Segment nodes of a LaneMap.

    Attributes:
        ctrs: float64 [L, 2] segment midpoints.
        disp: float64 [L, 2] segment end minus start.
        lane: int64 [L] lane row of each node.
        first: int64 [M] first node of each lane; count: int64 [M] nodes per lane.
    """

    ctrs: np.ndarray
    disp: np.ndarray
    lane: np.ndarray
    first: np.ndarray
    count: np.ndarray

    @property
    def num_nodes(self) -> int:
        return int(self.ctrs.shape[0])


def unique_sorted(keys: np.ndarray) -> np.ndarray:
    """Sorted unique values of int64 [n] (sort-based; faster than np.unique on small arrays)."""
    keys = np.sort(keys)
    head = np.ones(keys.shape[0], dtype=bool)
    head[1:] = keys[1:] != keys[:-1]
    return keys[head]


def lane_map_from_lanes(lanes: list[Lane], feature_names: list[str], source: str = "") -> LaneMap:
    """Pack a list of :class:`Lane` into a LaneMap; bad lanes raise ScenarioError naming ``source``.

    Every lane needs >= 2 finite points and every attribute in ``feature_names``; every referenced
    lane id must be in the list.
    """
    ids = np.array([lane.lane_id for lane in lanes], dtype=np.int64)
    if np.unique(ids).shape[0] != ids.shape[0]:
        raise ScenarioError(source, "duplicate lane ids")
    row = {int(i): r for r, i in enumerate(ids.tolist())}

    def rows(refs: list[int], lane_id: int, what: str) -> list[int]:
        unknown = [ref for ref in refs if ref not in row]
        if unknown:
            raise ScenarioError(source, f"lane {lane_id}: unknown {what} lane(s) {unknown}")
        return [row[ref] for ref in refs]

    cls, attrs, suc, pre, left, right = [], [], [], [], [], []
    for r, lane in enumerate(lanes):
        cl = np.asarray(lane.centerline, dtype=np.float64)
        if cl.ndim != 2 or cl.shape[0] < 2 or cl.shape[1] < 2:
            raise ScenarioError(source, f"lane {lane.lane_id}: centerline needs >= 2 points, "
                                        f"got shape {cl.shape}")
        if not np.isfinite(cl[:, :2]).all():
            raise ScenarioError(source, f"lane {lane.lane_id}: NaN or infinite centerline")
        missing = [n for n in feature_names if n not in lane.attributes]
        if missing:
            raise ScenarioError(source, f"lane {lane.lane_id}: missing attributes {missing}")
        cls.append(cl[:, :2])
        attrs.append([float(lane.attributes[n]) for n in feature_names])
        suc += [(r, j) for j in rows(lane.successors, lane.lane_id, "successor")]
        pre += [(r, j) for j in rows(lane.predecessors, lane.lane_id, "predecessor")]
        nb = [lane.left_neighbor, lane.right_neighbor]
        lr = [rows([n], lane.lane_id, "neighbour")[0] if n is not None else -1 for n in nb]
        left.append(lr[0])
        right.append(lr[1])
    offsets = np.zeros(len(lanes) + 1, dtype=np.int64)
    np.cumsum([c.shape[0] for c in cls], out=offsets[1:])
    return LaneMap(
        lane_ids=ids, points=np.concatenate(cls) if cls else np.zeros((0, 2)), offsets=offsets,
        attributes=np.array(attrs, dtype=np.float32).reshape(len(lanes), len(feature_names)),
        feature_names=list(feature_names),
        suc=np.array(suc, dtype=np.int64).reshape(-1, 2).T,
        pre=np.array(pre, dtype=np.int64).reshape(-1, 2).T,
        left=np.array(left, dtype=np.int64), right=np.array(right, dtype=np.int64), source=source,
    )


def lane_nodes(lanes: LaneMap) -> LaneNodes:
    """One node per centerline segment; ``lanes.points`` may be in any frame."""
    pts, off = lanes.points, lanes.offsets
    count = np.diff(off) - 1
    first = np.zeros_like(count)
    np.cumsum(count[:-1], out=first[1:])
    start = gather_ranges(off[:-1], off[1:] - 1)
    lane = np.repeat(np.arange(lanes.num_lanes, dtype=np.int64), count)
    return LaneNodes(ctrs=0.5 * (pts[start] + pts[start + 1]), disp=pts[start + 1] - pts[start],
                     lane=lane, first=first, count=count)


def next_lanes(lanes: LaneMap) -> np.ndarray:
    """int64 [2, E] unique (lane, next lane) row pairs: successors plus inverted predecessors."""
    pairs = np.concatenate([lanes.suc, lanes.pre[::-1]], axis=1)
    key = unique_sorted(pairs[0] * max(lanes.num_lanes, 1) + pairs[1])
    return np.stack([key // max(lanes.num_lanes, 1), key % max(lanes.num_lanes, 1)])


def _csr(rows: np.ndarray, cols: np.ndarray, n: int) -> sp.csr_matrix:
    """Canonical binary csr [n, n] from (row, col) pairs (duplicates merged)."""
    key = unique_sorted(rows * max(n, 1) + cols)
    indptr = np.searchsorted(key, np.arange(n + 1, dtype=np.int64) * max(n, 1))
    return sp.csr_matrix((np.ones(key.shape[0]), key % max(n, 1), indptr), shape=(n, n))


def _pairs(mat: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) int64 of the stored entries, row-major with sorted columns."""
    n = mat.shape[0]
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(mat.indptr))
    key = np.sort(rows * max(n, 1) + mat.indices)
    return key // max(n, 1), key % max(n, 1)


def successor_matrix(nodes: LaneNodes, nxt: np.ndarray) -> sp.csr_matrix:
    """csr [L, L] with A[i, j] = 1 iff node j directly follows node i."""
    n = nodes.num_nodes
    last = nodes.first + nodes.count - 1
    inner = np.flatnonzero(np.arange(n) != last[nodes.lane])
    rows = np.concatenate([inner, last[nxt[0]]])
    cols = np.concatenate([inner + 1, nodes.first[nxt[1]]])
    return _csr(rows, cols, n)


def dilated_edges(succ: sp.csr_matrix, dilations: tuple[int, ...] | list[int]
                  ) -> dict[str, np.ndarray]:
    """``pre_d`` / ``suc_d`` edge_index [2, E] for each d, from powers of the successor matrix.

    ``succ^d[i, j] != 0`` means j is d hops after i: a ``pre_d`` edge i -> j and a ``suc_d`` edge
    j -> i.
    """
    edges: dict[str, np.ndarray] = {}
    power, hops = succ, 1
    for d in sorted(set(int(d) for d in dilations)):
        if d < 1:
            raise ValueError(f"dilations must be >= 1, got {d}")
        while hops < d:
            power, hops = (power @ power, 2 * hops) if 2 * hops <= d else (power @ succ, hops + 1)
            power.data[:] = 1.0
        power.eliminate_zeros()
        src, dst = _pairs(power)
        edges[f"pre_{d}"] = np.stack([src, dst])
        edges[f"suc_{d}"] = np.stack([dst, src])
    return edges


def _candidate_lanes(lanes: LaneMap, nxt: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """int64 [2, C] (lane, candidate lane): the neighbour ``nbr[lane]`` and its pre/suc lanes."""
    m = lanes.num_lanes
    own = np.arange(m, dtype=np.int64)
    around = np.concatenate([np.stack([own, own]), nxt, nxt[::-1]], axis=1)  # (n, n or pre/suc of n)
    key = unique_sorted(around[0] * max(m, 1) + around[1])
    hub, cand = key // max(m, 1), key % max(m, 1)
    ptr = np.searchsorted(hub, np.arange(m + 1))
    has = np.flatnonzero(nbr >= 0)
    n = nbr[has]
    sizes = ptr[n + 1] - ptr[n]
    return np.stack([np.repeat(has, sizes), cand[gather_ranges(ptr[n], ptr[n + 1])]])


def neighbour_edges(lanes: LaneMap, nodes: LaneNodes, nxt: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """edge_index [2, E] (neighbour node -> node) for one side; ``nbr`` int64 [M] rows or -1.

    For every node u of a lane with a neighbour, all candidate nodes form one contiguous block, so
    the nearest candidate is a segmented min (no sort, no dense matrix).
    """
    pairs = _candidate_lanes(lanes, nxt, nbr)  # sorted by target lane
    if pairs.shape[1] == 0:
        return np.zeros((2, 0), dtype=np.int64)
    first, count = nodes.first, nodes.count
    cand = gather_ranges(first[pairs[1]], first[pairs[1]] + count[pairs[1]])
    pair_start = np.flatnonzero(np.concatenate([[True], pairs[0, 1:] != pairs[0, :-1]]))
    targets = pairs[0, pair_start]
    cand_start = np.concatenate([[0], np.cumsum(count[pairs[1]])])
    vstart = cand_start[pair_start]
    vsize = np.diff(np.concatenate([vstart, [cand.shape[0]]]))
    u = gather_ranges(first[targets], first[targets] + count[targets])
    size = np.repeat(vsize, count[targets])
    ustart = np.repeat(vstart, count[targets])
    v = cand[gather_ranges(ustart, ustart + size)]
    uu = np.repeat(u, size)
    diff = nodes.ctrs[uu] - nodes.ctrs[v]
    d2 = np.einsum("ij,ij->i", diff, diff)
    block = np.zeros(u.shape[0], dtype=np.int64)
    np.cumsum(size[:-1], out=block[1:])
    best = np.minimum.reduceat(d2, block)
    hits = np.flatnonzero(d2 == np.repeat(best, size))
    v = v[hits[np.searchsorted(hits, block)]]
    tu = np.arctan2(nodes.disp[u, 1], nodes.disp[u, 0])
    tv = np.arctan2(nodes.disp[v, 1], nodes.disp[v, 0])
    dt = np.abs(tu - tv)
    dt = np.where(dt > np.pi, np.abs(dt - 2 * np.pi), dt)
    keep = (best < NEIGHBOUR_MAX_DIST ** 2) & (dt < NEIGHBOUR_MAX_ANGLE)
    return np.stack([v[keep], u[keep]])


def build_lane_graph(lanes: LaneMap, dilations: tuple[int, ...] | list[int] = (1, 2, 4)
                     ) -> tuple[LaneNodes, dict[str, np.ndarray]]:
    """Nodes and all lane->lane edge types (``pre_d``, ``suc_d``, ``left``, ``right``)."""
    nodes = lane_nodes(lanes)
    nxt = next_lanes(lanes)
    edges = dilated_edges(successor_matrix(nodes, nxt), dilations)
    edges["left"] = neighbour_edges(lanes, nodes, nxt, lanes.left)
    edges["right"] = neighbour_edges(lanes, nodes, nxt, lanes.right)
    return nodes, edges
