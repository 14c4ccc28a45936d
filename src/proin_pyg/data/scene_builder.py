"""The shared scene builder: Tracks + lanes -> ScenarioGraph (docs/schema.md), for any dataset.

A dataset's reader module (:mod:`~proin_pyg.data.av1`, :mod:`~proin_pyg.data.av2`) turns its files
into :class:`~proin_pyg.data.types.Tracks` and lanes, then calls :func:`build_scene`.

Frame: origin = focal position at the last observed step T (rounded to float32, so that
``world = scene @ rotation[0].T + origin`` holds with the stored float32 values); x-axis along the
focal motion T-1 -> T, falling back (displacement < 1 cm or T-1 unobserved) to the recorded heading
at T (AV2), else the last history displacement >= 1 cm, else the identity.

Crop: the closed square ``|x| <= crop and |y| <= crop`` in the scene frame. Agents are kept when
observed at T and inside it (the focal always); lanes when any centerline point is inside it (all of
their segments are kept). Lane relations to lanes outside the crop are dropped. With
``keep_scored`` (the multi-agent task) the square widens to ``max(crop, s + scored_margin)``, s the
largest ``max(|x|, |y|)`` of a scored agent observed at T, so every scored agent is kept with the lanes
within ``scored_margin`` of it (:func:`scored_crop`); the size caps of :class:`SceneLimits` still apply.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Protocol, Sequence, Union

import numpy as np
import torch
from torch_geometric.data import HeteroData

from proin_pyg.files import plain_name

from .errors import LimitError, ScenarioError
from .lanegraph import build_lane_graph, lane_map_from_lanes
from .types import Lane, LaneMap, Tracks, gather_ranges

MIN_HEADING_DISP = 0.01


class ScenarioGraph(HeteroData):
    """HeteroData whose ``data['mode'].agent_index`` is offset by the agent count when batched.

    Batching increments follow :meth:`increment_of`, which both ``__inc__`` (PyG's collation) and
    :func:`~proin_pyg.data.collate.collate_scenes` (the vectorised one) read; it is also a faster
    equivalent of HeteroData's rule for the other keys: 0 for keys without ``index``/``batch``, the
    (source, target) node counts for ``edge_index``.
    """

    @staticmethod
    def increment_of(key: str, store_key: object) -> tuple[str, ...] | None:
        """Node types whose counts offset attribute ``key`` of store ``store_key`` when batched:
        () none, (t,) the count of t, (s, d) one row per type; None: HeteroData's ``__inc__``."""
        if "index" not in key and "batch" not in key:
            return ()
        if key == "agent_index" and store_key == "mode":
            return ("agent",)
        if key == "edge_index" and isinstance(store_key, tuple):
            return (store_key[0], store_key[-1])
        return None

    def __inc__(self, key: str, value: object, store: object = None, *args, **kwargs) -> object:
        store_key = getattr(store, "_key", None)
        types = self.increment_of(key, store_key)
        if types is None:
            return super().__inc__(key, value, store, *args, **kwargs)
        if not types:
            return 0
        nodes = self._node_store_dict
        if len(types) == 1:
            return nodes[types[0]].num_nodes
        return torch.tensor([[nodes[t].num_nodes] for t in types])


@dataclass(frozen=True)
class SceneLimits:
    """Caps on one scene's size, so that no scene needs unbounded memory (issue 23 item 8).

    A scene beyond a cap is a counted skip (:class:`~proin_pyg.data.errors.LimitError`) naming
    the file and the count, found before the edge sets that grow with it are built: the agents
    (kept in the crop) and their ``agents²`` bound on the (agent, to, agent) edges the
    :class:`~proin_pyg.data.InteractionGraph` transform builds, the lane nodes before the lane
    graph, then the edges of each lane relation. The defaults lie far above the largest scenes
    measured (``docs/schema.md``): 58 agents, 2,223 lane nodes and 2,287 edges in one lane
    relation over the 3,300 CSVs of argoverse1-3k (49 agents, 981 lane nodes, 1,027 edges over
    the 23 AV2 samples); with ``InteractionGraph()`` the largest relation had 9,347 edges
    ((lane, to, agent); at most ``agents × lane nodes``).

    Args:
        max_agents: agents kept in the crop (default 1,000).
        max_lane_nodes: lane nodes (centerline segments) in the crop (default 50,000).
        max_relation_edges: edges of one relation, and the ``agents²`` bound of (agent, to,
            agent) (default 1,000,000).
    """

    max_agents: int = 1_000
    max_lane_nodes: int = 50_000
    max_relation_edges: int = 1_000_000

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def problem(self, agents: int | None = None, lane_nodes: int | None = None,
                edges: dict[str, int] | None = None) -> str | None:
        """Why a scene of these sizes is beyond a cap (None when it is not); ``edges``: {what
        (e.g. ``"relation (lane, pre_1, lane)"``): edge count}."""
        if agents is not None and agents > self.max_agents:
            return f"{agents} agents, above the cap max_agents={self.max_agents}"
        if agents is not None and agents * agents > self.max_relation_edges:
            return (f"{agents} agents give up to {agents * agents} (agent, to, agent) edges, above "
                    f"the cap max_relation_edges={self.max_relation_edges}")
        if lane_nodes is not None and lane_nodes > self.max_lane_nodes:
            return f"{lane_nodes} lane nodes, above the cap max_lane_nodes={self.max_lane_nodes}"
        for name, count in (edges or {}).items():
            if count > self.max_relation_edges:
                return (f"{count} edges in {name}, above the cap "
                        f"max_relation_edges={self.max_relation_edges}")
        return None

    def check(self, source: str | os.PathLike[str], **sizes: object) -> None:
        """Raise :class:`LimitError` naming ``source`` when :meth:`problem` finds one."""
        problem = self.problem(**sizes)  # type: ignore[arg-type]
        if problem is not None:
            raise LimitError(source, problem)


class LaneQuery(Protocol):
    """A city map: all its lanes plus a box query (e.g. :class:`proin_pyg.data.av1.Av1CityMap`)."""

    lanes: LaneMap

    def lanes_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray: ...


LaneSource = Union[Sequence[Lane], LaneMap, LaneQuery]


# ----------------------------------------------------------------------------------------------
# Frame
# ----------------------------------------------------------------------------------------------
def _heading(tracks: Tracks, t: int) -> float | None:
    """Focal heading angle at step index ``t`` (None -> identity frame)."""
    p, ok = tracks.positions[tracks.focal_index], tracks.valid[tracks.focal_index]
    if t >= 1 and ok[t - 1]:
        d = p[t] - p[t - 1]
        if np.hypot(d[0], d[1]) >= MIN_HEADING_DISP:
            return float(np.arctan2(d[1], d[0]))
    if tracks.headings is not None and np.isfinite(tracks.headings[tracks.focal_index, t]):
        return float(tracks.headings[tracks.focal_index, t])
    disp = p[1:t + 1] - p[:t]
    good = ok[1:t + 1] & ok[:t] & (np.hypot(disp[:, 0], disp[:, 1]) >= MIN_HEADING_DISP)
    idx = np.flatnonzero(good)
    if idx.size:
        d = disp[idx[-1]]
        return float(np.arctan2(d[1], d[0]))
    return None


def scene_frame(tracks: Tracks, num_hist: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origin float32 [2], rotation float32 [2, 2], inverse float64 [2, 2]).

    ``scene = (world - origin) @ inverse`` inverts ``world = scene @ rotation.T + origin``.
    """
    t = num_hist - 1
    f = tracks.focal_index
    if not tracks.valid[f, t]:
        raise ScenarioError(tracks.source, f"focal track {tracks.track_ids[f]} is not observed at "
                                           f"the last history step {t}")
    theta = _heading(tracks, t)
    c, s = (1.0, 0.0) if theta is None else (np.cos(theta), np.sin(theta))
    rot = np.array([[c, -s], [s, c]], dtype=np.float32)
    origin = tracks.positions[f, t].astype(np.float32)
    return origin, rot, np.linalg.inv(rot.T.astype(np.float64))


# ----------------------------------------------------------------------------------------------
# Agents
# ----------------------------------------------------------------------------------------------
def _agents(tracks: Tracks, origin: np.ndarray, inv: np.ndarray, num_hist: int, num_future: int,
            crop: float, agent_types: list[str]) -> dict[str, object]:
    """Agent arrays: kept tracks, x [N, T, 3], pos [N, 2], y [N, F, 2], y_valid [N, F], ..."""
    t = num_hist - 1
    valid, pos_world = tracks.valid, tracks.positions
    at_t = (pos_world[:, t] - origin) @ inv
    inside = valid[:, t] & (np.abs(at_t) <= crop).all(axis=1)
    inside[tracks.focal_index] = True
    keep = np.flatnonzero(inside)
    steps = min(tracks.num_steps, num_hist + num_future)
    ok = valid[keep, :steps]
    pts = (np.nan_to_num(pos_world[keep, :steps]) - origin) @ inv
    pts[~ok] = 0.0
    hist, hok = pts[:, :num_hist], ok[:, :num_hist]
    x = np.zeros((keep.shape[0], num_hist, 3), dtype=np.float32)
    both = hok[:, 1:] & hok[:, :-1]
    x[:, 1:, :2] = np.where(both[..., None], hist[:, 1:] - hist[:, :-1], 0.0)
    x[:, :, 2] = hok
    y = np.zeros((keep.shape[0], num_future, 2), dtype=np.float32)
    y_valid = np.zeros((keep.shape[0], num_future), dtype=bool)
    y[:, :steps - num_hist] = pts[:, num_hist:]
    y_valid[:, :steps - num_hist] = ok[:, num_hist:]
    vocab = {name: i for i, name in enumerate(agent_types)}
    try:
        types = [vocab[tracks.types[i]] for i in keep.tolist()]
    except KeyError as exc:
        raise ScenarioError(tracks.source, f"object type {exc} not in {agent_types}") from None
    return dict(x=x, pos=hist[:, -1].astype(np.float32), y=y, y_valid=y_valid,
                is_focal=keep == tracks.focal_index, is_scored=tracks.scored[keep],
                type=np.array(types, dtype=np.int64), track_id=[tracks.track_ids[i] for i in keep])


def scored_crop(tracks: Tracks, origin: np.ndarray, inv: np.ndarray, num_hist: int, crop: float,
                margin: float) -> float:
    """The half side that keeps every scored agent observed at T with ``margin`` metres around it:
    ``max(crop, max over those agents of max(|x|, |y|) + margin)`` (scene frame)."""
    t = num_hist - 1
    pick = tracks.scored & tracks.valid[:, t]
    if not pick.any():
        return float(crop)
    at_t = (tracks.positions[pick, t] - origin) @ inv
    return float(max(crop, np.abs(at_t).max() + margin))


def _check_tracks(tracks: Tracks, num_hist: int, num_future: int) -> None:
    src = tracks.source
    if tracks.num_steps not in (num_hist, num_hist + num_future):
        raise ScenarioError(src, f"{tracks.num_steps} steps, expected {num_hist} or "
                                 f"{num_hist + num_future}")
    if not 0 <= tracks.focal_index < len(tracks.track_ids):
        raise ScenarioError(src, "no focal agent")
    if not np.isfinite(tracks.positions[tracks.valid]).all():
        raise ScenarioError(src, "NaN or infinite coordinates at observed steps")
    try:
        plain_name(tracks.scenario_id)  # it becomes a file name in outputs
    except ValueError as err:
        raise ScenarioError(src, str(err)) from err


# ----------------------------------------------------------------------------------------------
# Lanes
# ----------------------------------------------------------------------------------------------
def _crop_lanes(source: LaneSource, origin: np.ndarray, inv: np.ndarray, rot: np.ndarray,
                crop: float, names: Sequence[str], where: str) -> LaneMap:
    """The lanes with at least one centerline point inside the box, points in the scene frame."""
    if isinstance(source, LaneMap):
        lanes, query = source, source.lanes_in_box
    elif hasattr(source, "lanes_in_box") and isinstance(getattr(source, "lanes", None), LaneMap):
        lanes, query = source.lanes, source.lanes_in_box  # type: ignore[union-attr]
    else:
        lanes = lane_map_from_lanes(list(source), list(names), where)
        query = lanes.lanes_in_box
    half = crop * np.abs(rot.astype(np.float64)).sum(axis=1)  # world AABB of the rotated square
    o = origin.astype(np.float64)
    cand = query(o[0] - half[0], o[1] - half[1], o[0] + half[0], o[1] + half[1])
    starts, ends = lanes.offsets[cand], lanes.offsets[cand + 1]
    pts = (lanes.points[gather_ranges(starts, ends)] - origin) @ inv
    inside = (np.abs(pts) <= crop).all(axis=1)
    local = np.zeros(cand.shape[0] + 1, dtype=np.int64)
    np.cumsum(ends - starts, out=local[1:])
    hit = np.add.reduceat(inside, local[:-1]) > 0 if cand.size else np.zeros(0, dtype=bool)
    sub = lanes.subset(cand[hit])
    sub.points = pts[gather_ranges(local[:-1][hit], local[1:][hit])]
    return sub


def _lane_arrays(lanes: LaneMap, names: Sequence[str], dilations: Sequence[int], where: str
                 ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    try:
        cols = [lanes.feature_names.index(n) for n in names]
    except ValueError:
        raise ScenarioError(where, f"lane features {lanes.feature_names} lack some of "
                                   f"{list(names)}") from None
    nodes, edges = build_lane_graph(lanes, tuple(dilations))
    x = np.concatenate([nodes.disp, nodes.ctrs, lanes.attributes[nodes.lane][:, cols]], axis=1)
    return dict(x=x.astype(np.float32), pos=nodes.ctrs.astype(np.float32),
                lane_id=lanes.lane_ids[nodes.lane]), edges


# ----------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------
def build_scene(tracks: Tracks, lanes_or_map_query: LaneSource, *, num_hist: int, num_future: int,
                crop: float = 100.0, dilations: Sequence[int] = (1, 2, 4),
                lane_feature_names: Sequence[str], agent_types: Sequence[str],
                limits: SceneLimits | None = None, keep_scored: bool = False,
                scored_margin: float = 50.0) -> ScenarioGraph:
    """Build the scene graph of docs/schema.md.

    Args:
        tracks: the scenario's tracks (positions city frame).
        lanes_or_map_query: a list of :class:`Lane`, a LaneMap, or a city map with
            ``lanes`` and ``lanes_in_box`` (AV1).
        num_hist / num_future: T and F. A scenario with only T steps (test split) gets zero
            targets and ``y_valid`` all False.
        crop: half side of the square (scene frame) that keeps agents (at T) and lanes (any point).
        dilations: the ``pre_d`` / ``suc_d`` hops to build.
        lane_feature_names / agent_types: attribute columns and the agent type vocabulary.
        limits: size caps (None: :class:`SceneLimits` defaults).
        keep_scored: widen the crop to keep every scored agent (:func:`scored_crop`).
        scored_margin: metres kept around the farthest scored agent with ``keep_scored``.
    Raises:
        ScenarioError: bad tracks or lanes, or no lane inside the crop box; ``LimitError`` (a
            ScenarioError) for a scene beyond a cap of ``limits``.
    """
    src = tracks.source
    _check_tracks(tracks, num_hist, num_future)
    origin, rot, inv = scene_frame(tracks, num_hist)
    if keep_scored:
        crop = scored_crop(tracks, origin, inv, num_hist, crop, scored_margin)
    with np.errstate(over="ignore"):  # overflow to inf is detected right below
        agents = _agents(tracks, origin, inv, num_hist, num_future, crop, list(agent_types))
    if not (np.isfinite(agents["x"]).all() and np.isfinite(agents["y"]).all()):
        raise ScenarioError(src, "agent displacements or futures overflow float32 in the scene frame")
    limits = limits or SceneLimits()
    limits.check(src, agents=len(agents["track_id"]))
    lanes = _crop_lanes(lanes_or_map_query, origin, inv, rot, crop, lane_feature_names, src)
    if lanes.num_lanes == 0:
        raise ScenarioError(src, f"no lane within the +-{crop} m box around the focal agent")
    limits.check(src, lane_nodes=int(lanes.offsets[-1] - lanes.offsets[0]) - lanes.num_lanes)
    lane, edges = _lane_arrays(lanes, lane_feature_names, dilations, lanes.source or src)
    limits.check(src, edges={f"relation (lane, {name}, lane)": int(index.shape[1])
                             for name, index in edges.items()})

    data = ScenarioGraph()
    data.scenario_id = tracks.scenario_id
    data.city = tracks.city
    data.origin = torch.from_numpy(origin[None])
    data.rotation = torch.from_numpy(rot[None])
    store = data["agent"]
    for key, value in agents.items():
        setattr(store, key, value if key == "track_id" else torch.from_numpy(value))
    store = data["lane"]
    for key, value in lane.items():
        setattr(store, key, torch.from_numpy(value))
    for name, index in edges.items():
        data["lane", name, "lane"].edge_index = torch.from_numpy(index)
    return data
