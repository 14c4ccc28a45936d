"""Per-sample transforms on a scenario graph (see ``docs/schema.md``): the graph-building ones here
(interaction edges, mode nodes, lane edge attributes, flat histories), the train-time augmentation
(:class:`RandomFlip`, :class:`RandomHistoryMask`) in :mod:`~proin_pyg.data.augment`, importable
from here too.

Interaction edges are built here rather than stored, so that radii change without reprocessing.
Every edge type added here carries ``edge_attr`` float32 [E, 2] = source position − target position.

Order (what :class:`proin_pyg.data.ScenarioDataModule` uses)::

    train:       RandomFlip -> RandomHistoryMask -> InteractionGraph -> AddModeNodes
    val / test:  InteractionGraph -> AddModeNodes

For a model of your own, ``InteractionGraph()`` alone gives node types ``agent`` and ``lane`` with
features and incoming edges (ready for ``to_hetero``); :class:`FlattenHistory` makes the agent
``x`` 2-D and ``InteractionGraph(lane_edge_attr=True)`` adds ``edge_attr`` to the lane relations.

The flip goes before the interaction edges, so that those are built in the flipped scene and
nothing derived has to be fixed up (as a safety net the flip also negates the y of any
``edge_attr`` [E, 2] already present, so the other order gives the same geometry). The history
mask only touches the first steps, which the interaction edges do not read. The random transforms
draw from ``torch.rand`` so that ``lightning.seed_everything`` (and the DataLoader's per-worker
seeding) controls them.

``AddLaneAgentEdges``' δ defaults to 6 m: LaneGCN's fixed map-to-actor distance, so that a
stationary agent (D = 0) sees exactly the lanes LaneGCN's M2A sees, and a moving one sees a disc
stretched ahead of it (ProIn §III-D, D = 25 steps of its current velocity).

All transforms are vectorised (no Python loop over agents or lanes) and never mutate their input:
PyG's ``BaseTransform.__call__`` hands ``forward`` a shallow copy, and tensors are replaced, never
written in place.
"""
from __future__ import annotations


import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.transforms import BaseTransform, Compose

# augmentation lives in augment.py; its names stay importable from here, and its classes pickle
# under this module's name as before (the very string object of this module's classes: pickle
# shares one copy of it, so a pre_transform's bytes, and its processed folder's hash, are unchanged)
from .augment import (NUM_LANE_GEOMETRY, RandomFlip, RandomHistoryMask, flip,  # noqa: F401
                      flip_permutation, mask_history)

RandomFlip.__module__ = RandomHistoryMask.__module__ = __name__

LANE_TO_AGENT = ("lane", "to", "agent")
AGENT_TO_AGENT = ("agent", "to", "agent")
AGENT_TO_LANE = ("agent", "to", "lane")
LANE_TO_MODE = ("lane", "to", "mode")

def transform_fresh(transform: object, data: HeteroData) -> HeteroData:
    """``transform(data)`` for a graph that nothing else holds (one just loaded from disk).

    ``BaseTransform.__call__`` shallow-copies its input so that ``forward`` cannot change the
    caller's graph; a ``Compose`` copies once more, and each copy walks every store of a scenario
    graph (paid per scene; bench/data.py's loading rate includes this path). For a fresh graph that
    protection guards nothing, so a
    ``BaseTransform`` with the default ``__call__`` gets ``forward(data)``, a ``Compose`` each of
    its transforms in turn; anything else is called as usual.
    """
    if type(transform) is Compose:
        for t in transform.transforms:
            data = transform_fresh(t, data)
        return data
    if isinstance(transform, BaseTransform) and type(transform).__call__ is BaseTransform.__call__:
        return transform.forward(data)
    return transform(data)  # type: ignore[operator]


def _radius_pairs(src_pos: np.ndarray, dst_pos: np.ndarray,
                  radius: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs with ‖src − dst‖ ≤ radius (numpy: less per-call overhead than torch at these sizes).

    Args:
        src_pos: [S, 2] source positions.
        dst_pos: [D, 2] target positions (centres).
        radius: scalar or [D] per-target radius.

    Returns:
        (src, dst) int64 [E] each, sorted by target then source.
    """
    # contiguous source columns: the broadcast subtraction reads them with unit stride
    sx, sy = np.ascontiguousarray(src_pos[:, 0]), np.ascontiguousarray(src_pos[:, 1])
    dist2 = np.subtract(dst_pos[:, 0:1], sx)  # [D, S], reused in place below
    dist2 *= dist2
    dy = np.subtract(dst_pos[:, 1:2], sy)
    dy *= dy
    dist2 += dy
    limit = np.square(radius)[:, None] if isinstance(radius, np.ndarray) else radius * radius
    flat = np.flatnonzero(dist2 <= limit)
    dst, src = np.divmod(flat, src_pos.shape[0])
    return src, dst


def _set_edges(data: HeteroData, edge_type: tuple[str, str, str], src: np.ndarray, dst: np.ndarray,
               src_pos: np.ndarray, dst_pos: np.ndarray) -> None:
    """Store ``edge_index`` [2, E] and ``edge_attr`` = src_pos[src] − dst_pos[dst] (float32 [E, 2])."""
    index = np.empty((2, src.size), dtype=np.int64)
    index[0] = src
    index[1] = dst
    attr = np.take(src_pos, src, axis=0)
    attr -= np.take(dst_pos, dst, axis=0)
    # the store's mapping directly: what ``store.edge_index = ...`` does for a tensor, minus the
    # attribute dispatch (a tenth of the loading time)
    data[edge_type]._mapping.update(edge_index=torch.from_numpy(index),
                                    edge_attr=torch.from_numpy(attr.astype(np.float32, copy=False)))


def _np(t: Tensor) -> np.ndarray:
    if t.device.type == "cpu" and not t.requires_grad:
        return t.numpy()
    return t.detach().cpu().numpy()


def _dynamic_range(data: HeteroData, delta: float, horizon: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(agent positions [N, 2], lane positions [L, 2], centres p + D [N, 2], radii ‖D‖ + δ [N])."""
    agent, lane = data["agent"], data["lane"]
    x = _np(agent.x)
    agent_pos, lane_pos = _np(agent.pos), _np(lane.pos)
    known = x[:, -1, 2:3] * x[:, -2, 2:3] if x.shape[1] > 1 else x[:, -1, 2:3] * 0
    shift = x[:, -1, :2] * (known * float(horizon))  # D [N, 2]
    radius = np.sqrt((shift * shift).sum(1)) + float(delta)
    return agent_pos, lane_pos, agent_pos + shift, radius


def add_lane_agent_edges(data: HeteroData, delta: float, horizon: int) -> None:
    """In place: ('lane', 'to', 'agent') by the ProIn dynamic range (§III-D).

    Agent i sees lane node j when ‖pos_j − (p_i(T) + D_i)‖ ≤ ‖D_i‖ + δ with
    D_i = horizon · (p_i(T) − p_i(T−1)) = horizon · x[i, -1, :2], zero when step T−1 or T is
    missing (the schema already zeroes that displacement; the valid flags are checked again).
    Edges are sorted by agent, then lane.
    """
    agent_pos, lane_pos, centre, radius = _dynamic_range(data, delta, horizon)
    src, dst = _radius_pairs(lane_pos, centre, radius)
    _set_edges(data, LANE_TO_AGENT, src, dst, lane_pos, agent_pos)


def add_agent_agent_edges(data: HeteroData, radius: float, self_loops: bool = False) -> None:
    """In place: ('agent', 'to', 'agent') between agents within ``radius`` m, with the pair
    (i, i) (Δd = 0) only when ``self_loops`` (LaneGCN keeps it; ProIn's default leaves it out).

    Edges are sorted by target, then source.
    """
    pos = _np(data["agent"].pos)
    src, dst = _radius_pairs(pos, pos, float(radius))
    keep = slice(None) if self_loops else src != dst
    _set_edges(data, AGENT_TO_AGENT, src[keep], dst[keep], pos, pos)


def add_agent_lane_edges(data: HeteroData, radius: float) -> None:
    """In place: ('agent', 'to', 'lane') from agents within ``radius`` m of a lane node.

    Edges are sorted by agent (source), then lane.
    """
    agent_pos, lane_pos = _np(data["agent"].pos), _np(data["lane"].pos)
    lane, agent = _radius_pairs(lane_pos, agent_pos, float(radius))
    _set_edges(data, AGENT_TO_LANE, agent, lane, agent_pos, lane_pos)


def add_mode_nodes(data: HeteroData, num_modes: int, lane_mode_edges: bool = False) -> None:
    """In place: ``data['mode']`` (agent-major, node i·K + k), optionally ('lane', 'to', 'mode').

    With ``lane_mode_edges`` every lane→agent edge (j → i) is repeated for k = 0..K−1 as
    j → i·K + k (edge-major: the K copies of an edge are consecutive), with the same
    ``edge_attr``; this requires ('lane', 'to', 'agent') (raises ``KeyError`` otherwise). ProIn does
    not need them: without them it builds the same edges from the lane→agent edges, which keeps
    batches K times smaller on that edge type.
    """
    k = int(num_modes)
    n = data["agent"].num_nodes
    nodes = np.arange(n * k)
    # the store's mapping directly (as in _set_edges)
    data["mode"]._mapping.update(agent_index=torch.from_numpy(nodes // k),
                                 mode_index=torch.from_numpy(nodes % k), num_nodes=n * k)
    if not lane_mode_edges:
        return
    if LANE_TO_AGENT not in data.edge_types:
        raise KeyError("lane_mode_edges needs ('lane', 'to', 'agent') edges: apply "
                       "AddLaneAgentEdges first")
    l2a = data[LANE_TO_AGENT]
    index = _np(l2a.edge_index)
    out = np.empty((2, index.shape[1], k), dtype=np.int64)
    out[0] = index[0][:, None]
    out[1] = index[1][:, None] * k + np.arange(k)
    store = data[LANE_TO_MODE]
    store.edge_index = torch.from_numpy(out.reshape(2, -1))
    store.edge_attr = torch.from_numpy(_repeat_rows(_np(l2a.edge_attr), k))


def _repeat_rows(attr: np.ndarray, k: int) -> np.ndarray:
    """Each row of ``attr`` [E, C] repeated ``k`` times in place -> [E·k, C]."""
    if attr.dtype == np.float32 and attr.ndim == 2 and attr.shape[1] == 2 \
            and attr.flags.c_contiguous:
        # A (float32, float32) row is one 8-byte element: np.repeat copies one item per row, not two
        # along an axis.
        packed = attr.view(np.int64)[:, 0]
        return np.repeat(packed, k).view(np.float32).reshape(-1, 2)
    return np.repeat(attr, k, axis=0)


def pin_num_nodes(data: HeteroData) -> None:
    """In place: set ``num_nodes`` of the agent and lane stores explicitly.

    PyG infers a store's node count by scanning its attributes, once per edge type and scene
    during collation; an explicit ``num_nodes`` spares that scan (batching is measured by
    bench/collate.py: bench/README.md, "Batching"). The count
    comes from ``pos`` [n, 2] when present (every scenario graph has it).
    """
    stores = data._node_store_dict
    for node_type in ("agent", "lane"):
        store = stores.get(node_type)
        if store is None:
            continue
        mapping = store._mapping
        if "num_nodes" not in mapping:
            pos = mapping.get("pos")
            mapping["num_nodes"] = pos.shape[0] if isinstance(pos, Tensor) else store.num_nodes


class AddLaneAgentEdges(BaseTransform):
    """('lane', 'to', 'agent') within the dynamic range: centre p(T) + D, radius ‖D‖ + δ.

    ``delta`` defaults to 6 m, LaneGCN's fixed map-to-actor distance, so that a stationary agent
    (D = 0) sees exactly the lanes LaneGCN's M2A would; ``horizon`` = 25 steps (ProIn §III-D).
    """

    def __init__(self, delta: float = 6.0, horizon: int = 25) -> None:
        self.delta = float(delta)
        self.horizon = int(horizon)

    def forward(self, data: HeteroData) -> HeteroData:
        add_lane_agent_edges(data, self.delta, self.horizon)
        return data

    def __repr__(self) -> str:
        return f"{type(self).__name__}(delta={self.delta}, horizon={self.horizon})"


class AddAgentAgentEdges(BaseTransform):
    """('agent', 'to', 'agent') within ``radius`` m (100 m in ProIn); self loops (i, i) only
    with ``self_loops``."""

    def __init__(self, radius: float = 100.0, self_loops: bool = False) -> None:
        self.radius = float(radius)
        self.self_loops = bool(self_loops)

    def forward(self, data: HeteroData) -> HeteroData:
        add_agent_agent_edges(data, self.radius, self.self_loops)
        return data

    def __repr__(self) -> str:
        return f"{type(self).__name__}(radius={self.radius}, self_loops={self.self_loops})"


class AddAgentLaneEdges(BaseTransform):
    """('agent', 'to', 'lane') within ``radius`` m (map-encoder fusion, LaneGCN's A2M range 7 m)."""

    def __init__(self, radius: float = 7.0) -> None:
        self.radius = float(radius)

    def forward(self, data: HeteroData) -> HeteroData:
        add_agent_lane_edges(data, self.radius)
        return data

    def __repr__(self) -> str:
        return f"{type(self).__name__}(radius={self.radius})"


class AddModeNodes(BaseTransform):
    """``data['mode']`` with ``agent_index`` / ``mode_index`` [N·K]; with ``lane_mode_edges`` also
    ('lane', 'to', 'mode'), K copies of each lane→agent edge (see :func:`add_mode_nodes`)."""

    def __init__(self, num_modes: int = 6, lane_mode_edges: bool = False) -> None:
        self.num_modes = int(num_modes)
        self.lane_mode_edges = bool(lane_mode_edges)

    def forward(self, data: HeteroData) -> HeteroData:
        add_mode_nodes(data, self.num_modes, self.lane_mode_edges)
        return data

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(num_modes={self.num_modes}, "
                f"lane_mode_edges={self.lane_mode_edges})")


class InteractionGraph(BaseTransform):
    """All interaction edges, in schema order: lane→agent, agent→agent, agent→lane.

    The output is a plain heterogeneous graph for any PyG model: node types ``agent`` and
    ``lane``, both with features ``x`` and incoming edges, so ``to_hetero(model,
    data.metadata())`` and ``HeteroConv`` apply to it directly (with :class:`FlattenHistory` for a
    2-D agent ``x``). Mode nodes are not part of it: ProIn builds the K lane→mode copies itself,
    and :class:`AddModeNodes` adds them for a model that wants them.

    Args:
        delta / horizon: :class:`AddLaneAgentEdges`.
        a2a_radius: :class:`AddAgentAgentEdges` radius (m).
        a2a_self_loops: keep each agent's pair (i, i) among the agent→agent edges (LaneGCN does).
        a2l_radius: :class:`AddAgentLaneEdges` radius (m).
        lane_edge_attr: also give every lane→lane relation ``edge_attr`` [E, 2] = source − target
            position (:class:`AddLaneEdgeAttr`; ProIn does not read it).
    """

    def __init__(self, delta: float = 6.0, horizon: int = 25, a2a_radius: float = 100.0,
                 a2l_radius: float = 7.0, lane_edge_attr: bool = False,
                 a2a_self_loops: bool = False) -> None:
        self.delta = float(delta)
        self.horizon = int(horizon)
        self.a2a_radius = float(a2a_radius)
        self.a2a_self_loops = bool(a2a_self_loops)
        self.a2l_radius = float(a2l_radius)
        self.lane_edge_attr = bool(lane_edge_attr)

    def forward(self, data: HeteroData) -> HeteroData:
        pin_num_nodes(data)
        add_lane_agent_edges(data, self.delta, self.horizon)
        add_agent_agent_edges(data, self.a2a_radius, self.a2a_self_loops)
        add_agent_lane_edges(data, self.a2l_radius)
        if self.lane_edge_attr:
            add_lane_edge_attr(data)
        return data

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(delta={self.delta}, horizon={self.horizon}, "
                f"a2a_radius={self.a2a_radius}, a2l_radius={self.a2l_radius}, "
                f"lane_edge_attr={self.lane_edge_attr}, a2a_self_loops={self.a2a_self_loops})")


def add_lane_edge_attr(data: HeteroData) -> None:
    """In place: ``edge_attr`` float32 [E, 2] = source − target position on every lane→lane
    relation (``pre_d``, ``suc_d``, ``left``, ``right``)."""
    pos = _np(data["lane"].pos)
    for edge_type in data.edge_types:
        if edge_type[0] == "lane" and edge_type[2] == "lane":
            index = _np(data[edge_type].edge_index)
            _set_edges(data, edge_type, index[0], index[1], pos, pos)


class AddLaneEdgeAttr(BaseTransform):
    """``edge_attr`` [E, 2] = source − target position on the lane→lane relations (as the
    interaction edges carry), for models that read edge features."""

    def forward(self, data: HeteroData) -> HeteroData:
        add_lane_edge_attr(data)
        return data


class FlattenHistory(BaseTransform):
    """A 2-D ``x`` for generic PyG models: every node type's ``x`` of more than two dimensions is
    reshaped to [n, -1]; the agent history [N, T, 3] becomes [N, 3·T], step-major
    (dx_0, dy_0, valid_0, dx_1, ...). Lane ``x`` [L, 4 + A] is already 2-D and stays.

    Use it after :class:`InteractionGraph` for models such as ``to_hetero(GraphSAGE(...))``;
    ProIn reads the 3-D history, so it is not part of the project's pipeline.
    """

    def forward(self, data: HeteroData) -> HeteroData:
        for store in data.node_stores:
            x = store.get("x")
            if isinstance(x, Tensor) and x.dim() > 2:
                store.x = x.reshape(x.size(0), -1)
        return data
