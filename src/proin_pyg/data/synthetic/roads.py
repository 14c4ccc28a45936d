"""Procedural road networks: jittered street grids with multi-lane roads and intersections.

A network is a set of lane segments (10-point centerlines, right-hand traffic) with the topology the
Argoverse maps carry: successors/predecessors, same-direction left/right neighbours, turn direction,
intersection and traffic-control flags. Intersections get straight, left and right connector lanes;
dropped grid edges make three-way junctions. The same network feeds the AV1 writer (one shared city)
and the AV2 writer (a small local patch per scenario).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import bezier, heading_change, left_normal

POINTS_PER_LANE = 10
LANE_WIDTH = 3.6
BIKE_WIDTH = 1.8


@dataclass
class SynLane:
    """One generated lane segment.

    Attributes:
        index: position in ``RoadNetwork.lanes``.
        centerline: float64 [10, 2], direction of travel from first to last point.
        width: lane width in metres.
        is_intersection: True for connector lanes inside a junction.
        turn_direction: ``NONE``, ``LEFT`` or ``RIGHT``.
        has_traffic_control: the junction the lane belongs to (or ends at) is signalised.
        left / right: index of the same-direction neighbour lane, or None.
        successors / predecessors: lane indices.
        node: junction id for connectors and for the last piece of an approach, else -1.
        road: index into ``RoadNetwork.roads`` for road lanes, -1 for connectors.
        group: signal group of the approach arm (connectors and approaches), else -1.
        lane_rank: 0 for the innermost lane of a road direction, counting outwards.
        left_mark / right_mark: AV2 lane-mark types.
        lane_type: ``VEHICLE`` or ``BIKE`` (AV2).
        kerb_extra: extra distance from this lane to the kerb (a bike lane lies in between).
    """

    index: int
    centerline: np.ndarray
    width: float = LANE_WIDTH
    is_intersection: bool = False
    turn_direction: str = "NONE"
    has_traffic_control: bool = False
    left: int | None = None
    right: int | None = None
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    node: int = -1
    group: int = -1
    road: int = -1
    lane_rank: int = 0
    left_mark: str = "NONE"
    right_mark: str = "NONE"
    lane_type: str = "VEHICLE"
    kerb_extra: float = 0.0


@dataclass
class Junction:
    """A grid node: position, arms and signal timing (cycle, phase offset; green per arm group)."""

    pos: np.ndarray
    arms: list[int] = field(default_factory=list)
    controlled: bool = False
    cycle: float = 40.0
    offset: float = 0.0


@dataclass
class RoadNetwork:
    """Lanes, junctions and flat point arrays for fast spatial queries.

    ``roads[r]`` is (junction a, junction e, half width in lane widths, pieces per lane): the half
    width counts the vehicle lanes of one direction plus a bike lane (BIKE_WIDTH / LANE_WIDTH).
    """

    lanes: list[SynLane]
    junctions: list[Junction]
    roads: list[tuple[int, int, float, int]]
    points: np.ndarray = field(init=False)
    point_lane: np.ndarray = field(init=False)
    lengths: np.ndarray = field(init=False)
    junction_cycle: np.ndarray = field(init=False)
    junction_offset: np.ndarray = field(init=False)
    memo: dict = field(default_factory=dict, repr=False)  # writers cache per-lane output here

    def __post_init__(self) -> None:
        self.points = np.concatenate([lane.centerline for lane in self.lanes])
        self.point_lane = np.repeat(np.arange(len(self.lanes)), [len(l.centerline) for l in self.lanes])
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        seg[np.diff(self.point_lane) != 0] = 0.0
        self.lengths = np.bincount(self.point_lane[1:], weights=seg, minlength=len(self.lanes))
        self.junction_cycle = np.array([j.cycle for j in self.junctions])
        self.junction_offset = np.array([j.offset for j in self.junctions])
        ends = np.stack([[l.centerline[0], l.centerline[-1]] for l in self.lanes])
        self.lane_centre = ends.mean(axis=1)
        self.lane_radius = np.zeros(len(self.lanes))
        np.maximum.at(self.lane_radius, self.point_lane,
                      np.linalg.norm(self.points - self.lane_centre[self.point_lane], axis=1))
        self.x_order = np.argsort(self.lane_centre[:, 0], kind="stable")
        self.sorted_x = self.lane_centre[self.x_order, 0]
        self.point_start = np.concatenate([[0], np.cumsum([len(l.centerline) for l in self.lanes])])

    def lanes_near(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of lanes with a centerline point within ``radius`` m of ``xy``."""
        return self.lanes_near_any(np.asarray(xy)[None], np.array([radius]))

    def lanes_near_any(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Sorted indices of lanes with a centerline point inside any disc (centres [D, 2], radii [D])."""
        reach = radii.max() + self.lane_radius.max()
        lo, hi = np.searchsorted(self.sorted_x, [centres[:, 0].min() - reach, centres[:, 0].max() + reach])
        slab = self.x_order[lo:hi]
        gap = np.linalg.norm(self.lane_centre[slab][None] - centres[:, None], axis=2) - radii[:, None]
        cand = np.sort(slab[(gap <= self.lane_radius[slab][None]).any(axis=0)])
        if len(cand) == 0:
            return cand
        counts = self.point_start[cand + 1] - self.point_start[cand]
        first = np.repeat(self.point_start[cand] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        idx = first + np.arange(counts.sum())
        d = np.linalg.norm(self.points[idx][None] - centres[:, None], axis=2)
        return np.unique(self.point_lane[idx[(d <= radii[:, None]).any(axis=0)]])

    def is_red(self, node: np.ndarray, group: np.ndarray, t: float | np.ndarray) -> np.ndarray:
        """Whether signal ``group`` of junction ``node`` shows red (or amber) at time ``t`` (s).

        Group 0 is green in the first half of the cycle, group 1 in the second; the last 3 s of
        each half are amber/all-red and count as red.
        """
        cycle = self.junction_cycle[node]
        phase = (t + self.junction_offset[node]) % cycle - np.where(group == 1, cycle / 2, 0.0)
        return ~((phase >= 0.0) & (phase < cycle / 2 - 3.0))


def _grid_positions(rng: np.random.Generator, nx: int, ny: int, spacing: tuple[float, float]) -> np.ndarray:
    """Jittered grid node positions [nx, ny, 2] with irregular block sizes."""
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*spacing, size=nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*spacing, size=ny - 1))])
    pos = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    return pos + rng.normal(0.0, 0.06 * spacing[0], size=pos.shape)


def _grid_edges(rng: np.random.Generator, nx: int, ny: int, drop_prob: float) -> list[tuple[int, int]]:
    """Grid edges between node ids ``i*ny + j``; some are dropped (keeping every degree >= 2)."""
    edges = [(i * ny + j, (i + 1) * ny + j) for i in range(nx - 1) for j in range(ny)]
    edges += [(i * ny + j, i * ny + j + 1) for i in range(nx) for j in range(ny - 1)]
    degree = np.zeros(nx * ny, dtype=int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    kept = []
    for a, b in edges:
        if degree[a] >= 3 and degree[b] >= 3 and rng.random() < drop_prob:
            degree[a] -= 1
            degree[b] -= 1
            continue
        kept.append((a, b))
    return kept


class _Builder:
    """Accumulates lanes while the network is built."""

    def __init__(self) -> None:
        self.lanes: list[SynLane] = []

    def add(self, centerline: np.ndarray, **kwargs: object) -> int:
        lane = SynLane(index=len(self.lanes), centerline=centerline, **kwargs)  # type: ignore[arg-type]
        self.lanes.append(lane)
        return lane.index

    def link(self, a: int, b: int) -> None:
        self.lanes[a].successors.append(b)
        self.lanes[b].predecessors.append(a)


def road_radius(n_lanes: int) -> float:
    """Distance from a junction centre to where a road with ``n_lanes`` per direction starts."""
    return n_lanes * LANE_WIDTH + 6.0


def _bike_row(b: _Builder, p0: np.ndarray, p1: np.ndarray, n_lanes: int, n_pieces: int,
              road: int) -> list[int]:
    """A bike lane right of the kerb-side lane: [piece] -> lane index (not a neighbour of it)."""
    n = left_normal(p1 - p0)
    off = -(n_lanes * LANE_WIDTH + BIKE_WIDTH / 2) * n
    cuts = np.linspace(0.0, 1.0, n_pieces + 1)
    row = []
    for k in range(n_pieces):
        line = np.linspace(p0 + cuts[k] * (p1 - p0), p0 + cuts[k + 1] * (p1 - p0), POINTS_PER_LANE) + off
        row.append(b.add(line, width=BIKE_WIDTH, lane_type="BIKE", lane_rank=n_lanes, road=road,
                         left_mark="SOLID_WHITE", right_mark="NONE"))
        if k:
            b.link(row[k - 1], row[k])
    return row


def _road_direction(
    b: _Builder, p0: np.ndarray, p1: np.ndarray, n_lanes: int, n_pieces: int, marks: tuple[str, str],
    road: int,
) -> list[list[int]]:
    """Lanes of one road direction from ``p0`` to ``p1``: [lane rank][piece] -> lane index."""
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = left_normal(d)
    cuts = np.linspace(0.0, 1.0, n_pieces + 1)
    table: list[list[int]] = []
    for rank in range(n_lanes):
        off = -(rank + 0.5) * LANE_WIDTH * n
        row = []
        for k in range(n_pieces):
            a, c = p0 + cuts[k] * (p1 - p0), p0 + cuts[k + 1] * (p1 - p0)
            line = np.linspace(a, c, POINTS_PER_LANE) + off
            left_mark = marks[0] if rank == 0 else "DASHED_WHITE"
            right_mark = marks[1] if rank == n_lanes - 1 else "DASHED_WHITE"
            row.append(b.add(line, lane_rank=rank, left_mark=left_mark, right_mark=right_mark, road=road))
        table.append(row)
    for rank in range(n_lanes):
        for k in range(n_pieces):
            lane = b.lanes[table[rank][k]]
            lane.left = table[rank - 1][k] if rank > 0 else None
            lane.right = table[rank + 1][k] if rank + 1 < n_lanes else None
            if k + 1 < n_pieces:
                b.link(table[rank][k], table[rank][k + 1])
    return table


@dataclass
class _Arm:
    """A road end at a junction: incoming and outgoing lanes (by rank), bike lanes, arm direction."""

    road: int
    angle: float
    incoming: list[int]
    outgoing: list[int]
    bike_in: int | None = None
    bike_out: int | None = None


def _connector_pairs(n_in: int, n_out: int, kind: str, bend: bool) -> list[tuple[int, int]]:
    """Which incoming lane ranks connect to which outgoing ranks for a movement."""
    if kind == "NONE" or bend:
        return [(i, min(i, n_out - 1)) for i in range(n_in)]
    if kind == "LEFT":
        return [(0, 0)]
    return [(n_in - 1, n_out - 1)]


def _movement(angle_in: float, angle_out: float) -> str:
    """Classify a movement by its turn angle (incoming travel direction to outgoing)."""
    turn = (angle_out - angle_in + np.pi) % (2 * np.pi) - np.pi
    if abs(turn) < np.pi / 4:
        return "NONE"
    return "LEFT" if turn > 0 else "RIGHT"


def _build_junction(b: _Builder, node: int, junction: Junction, arms: list[_Arm]) -> None:
    """Add connector lanes between every incoming arm and every other outgoing arm."""
    ref = arms[0].angle
    bend = len(arms) <= 2
    for arm in arms:
        group = int(round(2 * (arm.angle - ref) / np.pi)) % 2
        for lane_idx in arm.incoming:
            b.lanes[lane_idx].node, b.lanes[lane_idx].group = node, group
            b.lanes[lane_idx].has_traffic_control = junction.controlled
        travel_in = arm.angle + np.pi  # arriving vehicles drive towards the junction centre
        straight: dict[int, int] = {}
        for out in arms:
            if out is arm:
                continue
            kind = _movement(travel_in, out.angle)
            for i, o in _connector_pairs(len(arm.incoming), len(out.outgoing), kind, bend):
                src, dst = b.lanes[arm.incoming[i]], b.lanes[out.outgoing[o]]
                p0, p3 = src.centerline[-1], dst.centerline[0]
                d0 = src.centerline[-1] - src.centerline[-2]
                d3 = dst.centerline[1] - dst.centerline[0]
                line = bezier(p0, d0 / np.linalg.norm(d0), p3, d3 / np.linalg.norm(d3), POINTS_PER_LANE)
                turn = heading_change(line)
                label = "NONE" if abs(turn) < np.radians(30) else ("LEFT" if turn > 0 else "RIGHT")
                idx = b.add(
                    line, is_intersection=True, turn_direction=label, node=node, group=group,
                    has_traffic_control=junction.controlled, lane_rank=i,
                )
                b.link(src.index, idx)
                b.link(idx, dst.index)
                if kind == "NONE" and not bend:
                    straight[i] = idx
        _bike_connectors(b, node, junction, arm, arms, group, bend)
        for i, idx in straight.items():
            b.lanes[idx].left = straight.get(i - 1)
            b.lanes[idx].right = straight.get(i + 1)


def _connect(b: _Builder, src: int, dst: int, node: int, **kwargs: object) -> int:
    """Add a junction connector lane from the end of ``src`` to the start of ``dst``."""
    a, c = b.lanes[src].centerline, b.lanes[dst].centerline
    d0, d3 = a[-1] - a[-2], c[1] - c[0]
    line = bezier(a[-1], d0 / np.linalg.norm(d0), c[0], d3 / np.linalg.norm(d3), POINTS_PER_LANE)
    turn = heading_change(line)
    label = "NONE" if abs(turn) < np.radians(30) else ("LEFT" if turn > 0 else "RIGHT")
    idx = b.add(line, is_intersection=True, turn_direction=label, node=node, **kwargs)
    b.link(src, idx)
    b.link(idx, dst)
    return idx


def _bike_connectors(b: _Builder, node: int, junction: Junction, arm: _Arm, arms: list[_Arm], group: int,
                     bend: bool) -> None:
    """Bike lanes go straight or right, into the next bike lane or else the kerb-side lane."""
    if arm.bike_in is None:
        return
    lane = b.lanes[arm.bike_in]
    lane.node, lane.group, lane.has_traffic_control = node, group, junction.controlled
    for out in arms:
        if out is arm or (_movement(arm.angle + np.pi, out.angle) == "LEFT" and not bend):
            continue
        dst = out.bike_out if out.bike_out is not None else out.outgoing[-1]
        _connect(b, arm.bike_in, dst, node, group=group, has_traffic_control=junction.controlled,
                 width=BIKE_WIDTH, lane_type="BIKE")


def build_grid_network(
    rng: np.random.Generator,
    nx: int,
    ny: int,
    spacing: tuple[float, float] = (80.0, 140.0),
    origin: tuple[float, float] = (0.0, 0.0),
    rotation: float = 0.0,
    drop_prob: float = 0.15,
    control_prob: float = 0.7,
    single_lane_prob: float = 0.25,
    bike_lane_prob: float = 0.0,
) -> RoadNetwork:
    """Build a street grid of ``nx`` x ``ny`` junctions.

    Args:
        rng: random generator (the only source of randomness).
        nx, ny: junction counts along x and y.
        spacing: range of block sizes in metres.
        origin: city-frame offset of the first junction.
        rotation: rotation of the whole grid, radians.
        drop_prob: chance to drop a grid edge (makes three-way junctions).
        control_prob: chance that a junction with 3+ arms is signalised.
        single_lane_prob: chance that a road has one lane per direction instead of two.
        bike_lane_prob: chance that a road has a bike lane on each side (AV2 ``BIKE`` lanes).
    """
    pos = _grid_positions(rng, nx, ny, spacing).reshape(-1, 2)
    c, s = np.cos(rotation), np.sin(rotation)
    pos = pos @ np.array([[c, s], [-s, c]]) + np.asarray(origin)
    edges = _grid_edges(rng, nx, ny, drop_prob)
    junctions = [Junction(pos=p) for p in pos]
    for road, (a, e) in enumerate(edges):
        junctions[a].arms.append(road)
        junctions[e].arms.append(road)
    for j in junctions:
        j.controlled = len(j.arms) >= 3 and rng.random() < control_prob
        j.cycle = float(rng.uniform(30.0, 60.0))
        j.offset = float(rng.uniform(0.0, j.cycle))
    builder = _Builder()
    arms: list[list[_Arm]] = [[] for _ in junctions]
    roads = []
    for road, (a, e) in enumerate(edges):
        n_lanes = 1 if rng.random() < single_lane_prob else 2
        pa, pe = pos[a], pos[e]
        d = (pe - pa) / np.linalg.norm(pe - pa)
        radius = road_radius(n_lanes)
        start, end = pa + radius * d, pe - radius * d
        n_pieces = max(1, int(np.ceil(np.linalg.norm(end - start) / rng.uniform(18.0, 32.0))))
        centre = str(rng.choice(["DOUBLE_SOLID_YELLOW", "SOLID_YELLOW", "DASHED_YELLOW"]))
        edge = str(rng.choice(["SOLID_WHITE", "NONE"]))
        bikes = bike_lane_prob > 0 and rng.random() < bike_lane_prob
        if bikes:
            edge = "SOLID_WHITE"
        fwd = _road_direction(builder, start, end, n_lanes, n_pieces, (centre, edge), road)
        bwd = _road_direction(builder, end, start, n_lanes, n_pieces, (centre, edge), road)
        angle = float(np.arctan2(d[1], d[0]))
        arm_a = _Arm(road, angle, [row[-1] for row in bwd], [row[0] for row in fwd])
        arm_e = _Arm(road, angle + np.pi, [row[-1] for row in fwd], [row[0] for row in bwd])
        if bikes:
            bike_f = _bike_row(builder, start, end, n_lanes, n_pieces, road)
            bike_b = _bike_row(builder, end, start, n_lanes, n_pieces, road)
            arm_a.bike_in, arm_a.bike_out = bike_b[-1], bike_f[0]
            arm_e.bike_in, arm_e.bike_out = bike_f[-1], bike_b[0]
            for lane in fwd[-1] + bwd[-1]:
                builder.lanes[lane].kerb_extra = BIKE_WIDTH
        arms[a].append(arm_a)
        arms[e].append(arm_e)
        roads.append((a, e, n_lanes + (BIKE_WIDTH / LANE_WIDTH if bikes else 0.0), n_pieces))
    for node, node_arms in enumerate(arms):
        if node_arms:
            _build_junction(builder, node, junctions[node], node_arms)
    return RoadNetwork(lanes=builder.lanes, junctions=junctions, roads=roads)
