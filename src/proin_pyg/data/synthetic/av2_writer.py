"""Write generated data in the Argoverse 2 formats (FORMATS.md §B2 parquet, §B3 map JSON)."""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .geometry import left_normal, resample
from .output import write_file
from .roads import RoadNetwork, road_radius
from .scene import Scene

CITY = "synthetic"
MAP_RADIUS = 75.0  # the local map holds the lanes within this distance of the focal agent at T
CORRIDOR = 30.0  # ... and those within this distance of the focal and AV trajectories
SCHEMA = pa.schema([
    ("observed", pa.bool_()),
    ("track_id", pa.string()),
    ("object_type", pa.string()),
    ("object_category", pa.int64()),
    ("timestep", pa.int64()),
    ("position_x", pa.float64()),
    ("position_y", pa.float64()),
    ("heading", pa.float64()),
    ("velocity_x", pa.float64()),
    ("velocity_y", pa.float64()),
    ("scenario_id", pa.string()),
    ("start_timestamp", pa.float64()),
    ("end_timestamp", pa.float64()),
    ("num_timestamps", pa.int64()),
    ("focal_track_id", pa.string()),
    ("city", pa.string()),
])


def _pt(xy: np.ndarray) -> dict[str, float]:
    """A map Point rounded to 2 decimals like the real files (z = 0)."""
    return {"x": round(float(xy[0]), 2), "y": round(float(xy[1]), 2), "z": 0.0}


def _line(points: np.ndarray) -> list[dict[str, float]]:
    """A polyline as a list of Points."""
    return [_pt(p) for p in points]


def _points_json(points: np.ndarray) -> str:
    """JSON list of Point objects (2 decimals, z = 0), formatted like ``json.dumps``."""
    return "[" + ", ".join(f'{{"x": {x!r}, "y": {y!r}, "z": 0.0}}'
                           for x, y in np.round(points, 2).tolist()) + "]"


def _boundaries(net: RoadNetwork) -> tuple[np.ndarray, np.ndarray]:
    """Left and right lane boundaries [L, P, 2] of all lanes (offset centerlines), cached."""
    if "av2_bounds" not in net.memo:
        lines = np.stack([lane.centerline for lane in net.lanes])
        tangent = np.gradient(lines, axis=1)
        tangent /= np.linalg.norm(tangent, axis=2, keepdims=True)
        normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=2)
        half = np.array([lane.width / 2 for lane in net.lanes])[:, None, None]
        net.memo["av2_bounds"] = (lines + half * normal, lines - half * normal)
    return net.memo["av2_bounds"]


def _lane_parts(net: RoadNetwork, i: int, ids: np.ndarray) -> tuple[str, str, str]:
    """Serialised JSON of lane ``i`` split around its two neighbour fields (cached per network).

    The record's keys are sorted as in the real files; the neighbour ids depend on which lanes a
    crop keeps, so they are filled in by :func:`_lane_json`. Straight road lanes get 2- and 3-point
    boundaries, connectors 10 and 8 points (real boundaries differ in point count too).
    """
    key = ("av2_lane", i, int(ids[0]))
    if key in net.memo:
        return net.memo[key]
    lane = net.lanes[i]
    lefts, rights = _boundaries(net)
    left, right = lefts[i], rights[i]
    if lane.is_intersection:
        right = resample(right, 8)
    else:
        left, right = left[[0, -1]], right[[0, len(right) // 2, -1]]
    centre = resample(lane.centerline, int(math.ceil(float(net.lengths[i]) / 2.0)) + 1)
    marks = ("NONE", "NONE") if lane.is_intersection else (lane.left_mark, lane.right_mark)
    head = (f'"centerline": {_points_json(centre)}, "id": {int(ids[i])}, '
            f'"is_intersection": {"true" if lane.is_intersection else "false"}, '
            f'"lane_type": "{lane.lane_type}", '
            f'"left_lane_boundary": {_points_json(left)}, "left_lane_mark_type": "{marks[0]}"')
    middle = (f'"predecessors": {json.dumps([int(ids[p]) for p in lane.predecessors])}, '
              f'"right_lane_boundary": {_points_json(right)}, "right_lane_mark_type": "{marks[1]}"')
    tail = f'"successors": {json.dumps([int(ids[s]) for s in lane.successors])}'
    net.memo[key] = (head, middle, tail)
    return head, middle, tail


def _lane_json(net: RoadNetwork, i: int, ids: np.ndarray, kept: set[int]) -> str:
    """The JSON record of lane ``i``; neighbours outside the crop become null."""
    head, middle, tail = _lane_parts(net, i, ids)

    def nb(v: int | None) -> str:
        return str(int(ids[v])) if v is not None and v in kept else "null"

    lane = net.lanes[i]
    return (f'{{{head}, "left_neighbor_id": {nb(lane.left)}, {middle}, '
            f'"right_neighbor_id": {nb(lane.right)}, {tail}}}')


def _road_polygon(net: RoadNetwork, road: int) -> np.ndarray:
    """Drivable-area rectangle of a road (both directions), not closed."""
    a, e, n_lanes, _ = net.roads[road]
    pa_, pe = net.junctions[a].pos, net.junctions[e].pos
    d = (pe - pa_) / np.linalg.norm(pe - pa_)
    n = left_normal(d) * (n_lanes * net.lanes[0].width + 0.5)
    r = road_radius(int(n_lanes))
    p0, p1 = pa_ + r * d, pe - r * d
    return np.array([p0 - n, p1 - n, p1 + n, p0 + n])


def _junction_polygon(net: RoadNetwork, node: int) -> np.ndarray:
    """Drivable-area 12-gon around a junction centre, not closed."""
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    radius = road_radius(2) + 0.5
    return net.junctions[node].pos + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _crossings(net: RoadNetwork, node: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """One crosswalk per arm of a signalised junction, just outside the stop lines."""
    out = []
    j = net.junctions[node]
    for road in j.arms:
        a, e, n_lanes, _ = net.roads[road]
        other = net.junctions[e if a == node else a].pos
        d = (other - j.pos) / np.linalg.norm(other - j.pos)
        n = left_normal(d) * (n_lanes * net.lanes[0].width + 1.0)
        c = j.pos + (road_radius(int(n_lanes)) - 4.0) * d
        out.append((np.array([c - n, c + n]), np.array([c - n + 3.0 * d, c + n + 3.0 * d])))
    return out


def map_json(net: RoadNetwork, discs: list[tuple[np.ndarray, float]], ids: np.ndarray,
             rng: np.random.Generator) -> str:
    """The local map: lanes reaching into any (centre, radius) disc, their drivable areas, crossings."""
    centres = np.array([c for c, _ in discs])
    kept_list = [int(i) for i in net.lanes_near_any(centres, np.array([r for _, r in discs]))]
    kept = set(kept_list)
    lane_items = sorted((str(ids[i]), i) for i in kept_list)
    lanes = ", ".join(f'"{key}": {_lane_json(net, i, ids, kept)}' for key, i in lane_items)
    roads = sorted({net.lanes[i].road for i in kept_list if net.lanes[i].road >= 0})
    nodes = sorted({net.lanes[i].node for i in kept_list if net.lanes[i].is_intersection})
    polys = [_road_polygon(net, r) for r in roads] + [_junction_polygon(net, n) for n in nodes]
    area_base = int(rng.integers(1_000_000, 9_000_000))
    areas = {str(area_base + k): {"area_boundary": _line(p), "id": area_base + k}
             for k, p in enumerate(polys)}
    walks = [w for n in nodes if net.junctions[n].controlled for w in _crossings(net, n)]
    walk_base = area_base + len(polys) + 1
    crossings = {
        str(walk_base + k): {"edge1": _line(e1), "edge2": _line(e2), "id": walk_base + k}
        for k, (e1, e2) in enumerate(walks)
    }
    return (f'{{"drivable_areas": {json.dumps(areas, sort_keys=True)}, "lane_segments": {{{lanes}}}, '
            f'"pedestrian_crossings": {json.dumps(crossings, sort_keys=True)}}}')


def _categories(scene: Scene, num_hist: int, rng: np.random.Generator) -> list[int]:
    """focal 3, scored 2 (fully observed movers), unscored 1, fragment 0; the AV is unscored."""
    cats = []
    for i, tr in enumerate(scene.tracks):
        full = bool(tr.valid.all())
        if i == scene.focal:
            cats.append(3)
        elif i == scene.av:
            cats.append(1)
        elif full and tr.kind not in ("static",) and rng.random() < 0.5:
            cats.append(2)
        elif tr.valid[num_hist - 1] and tr.valid.mean() >= 0.5:
            cats.append(1)
        else:
            cats.append(0)
    return cats


def _track_ids(scene: Scene, rng: np.random.Generator) -> list[str]:
    """Numeric-string track ids; the ego vehicle is ``AV``."""
    numbers = int(rng.integers(1000, 300000)) + np.cumsum(rng.integers(1, 30, size=len(scene.tracks)))
    ids = [str(int(n)) for n in numbers]
    ids[scene.av] = "AV"
    return ids


def scenario_table(scene: Scene, scenario_id: str, num_hist: int, num_steps: int,
                   rng: np.random.Generator) -> pa.Table:
    """Rows of the first ``num_steps`` steps, tracks in lexicographic id order (``AV`` last)."""
    cats = _categories(scene, num_hist, rng)
    ids = _track_ids(scene, rng)
    total = len(scene.tracks[scene.focal].valid)
    start = int(rng.integers(315_960_000, 315_990_000)) * 10**9 + int(rng.integers(0, 10**9))
    order = sorted(range(len(ids)), key=lambda i: ids[i])
    tracks = [scene.tracks[i] for i in order]
    valid = np.stack([tr.valid[:num_steps] for tr in tracks])
    row, step = np.nonzero(valid)
    pos = np.stack([tr.positions[:num_steps] for tr in tracks])[row, step]
    vel = np.stack([tr.velocities[:num_steps] for tr in tracks])[row, step]
    heading = np.stack([tr.headings[:num_steps] for tr in tracks])[row, step]
    n = len(row)

    def const(value: object) -> pa.Array:
        return pa.repeat(pa.scalar(value), n) if n else pa.array([], type=pa.scalar(value).type)

    columns = [
        pa.array(step < num_hist),
        pa.array(np.array([ids[i] for i in order], dtype=object)[row], type=pa.string()),
        pa.array(np.array([tr.kind for tr in tracks], dtype=object)[row], type=pa.string()),
        pa.array(np.array([cats[i] for i in order], dtype=np.int64)[row]),
        pa.array(step.astype(np.int64)),
        pa.array(pos[:, 0]), pa.array(pos[:, 1]),
        pa.array(np.angle(np.exp(1j * heading))),
        pa.array(vel[:, 0]), pa.array(vel[:, 1]),
        const(scenario_id), const(float(start)), const(float(start + (total - 1) * 10**8)),
        const(total), const(ids[scene.focal]), const(CITY),
    ]
    return pa.Table.from_arrays([c.cast(f.type) for c, f in zip(columns, SCHEMA)], schema=SCHEMA)


def write_scenario(scene: Scene, net: RoadNetwork, folder: Path, scenario_id: str, num_hist: int,
                   num_steps: int, lane_ids: np.ndarray, rng: np.random.Generator) -> None:
    """Write ``scenario_<id>.parquet`` and ``log_map_archive_<id>.json`` into ``folder``."""
    table = scenario_table(scene, scenario_id, num_hist, num_steps, rng)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="snappy", write_statistics=False)
    write_file(folder / f"scenario_{scenario_id}.parquet", buf.getvalue())
    write_file(folder / f"log_map_archive_{scenario_id}.json",
                      map_json(net, map_discs(scene, num_hist), lane_ids, rng))


def map_discs(scene: Scene, num_hist: int) -> list[tuple[np.ndarray, float]]:
    """Map coverage: MAP_RADIUS around the focal agent at T, plus a corridor along focal and AV."""
    discs = [(scene.tracks[scene.focal].positions[num_hist - 1], MAP_RADIUS)]
    for i in (scene.focal, scene.av):
        pos = scene.tracks[i].positions
        discs += [(pos[k], CORRIDOR) for k in [*range(0, len(pos), 20), len(pos) - 1]]
    return discs
