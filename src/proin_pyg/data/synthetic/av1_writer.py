"""Write generated data in the Argoverse 1 formats (FORMATS.md §A1 CSV, §A2.2-A2.3 map files)."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .output import write_file
from .roads import RoadNetwork
from .scene import Scene

CITY = "SYN"
CITY_ID = 10000
LANE_ID_BASE = 9_000_000
AV_TRACK_ID = "00000000-0000-0000-0000-000000000000"
HALLUC_MARGIN = 1.9  # half lane width of the API's hallucinated lane polygon


def lane_ids(net: RoadNetwork) -> np.ndarray:
    """AV1 integer lane ids of the network's lanes (by lane index)."""
    return LANE_ID_BASE + np.arange(len(net.lanes))


def _way_xml(net: RoadNetwork, index: int, node0: int, ids: np.ndarray) -> str:
    """One ``<way>``: the 5 unique tags, the ``nd`` refs, then predecessor and successor tags."""
    lane = net.lanes[index]

    def opt(v: int | None) -> str:
        return "None" if v is None else str(int(ids[v]))

    lines = [
        f'  <way lane_id="{ids[index]}">',
        f'    <tag k="has_traffic_control" v="{lane.has_traffic_control}" />',
        f'    <tag k="turn_direction" v="{lane.turn_direction}" />',
        f'    <tag k="is_intersection" v="{lane.is_intersection}" />',
        f'    <tag k="l_neighbor_id" v="{opt(lane.left)}" />',
        f'    <tag k="r_neighbor_id" v="{opt(lane.right)}" />',
    ]
    lines += [f'    <nd ref="{node0 + k}" />' for k in range(len(lane.centerline))]
    lines += [f'    <tag k="predecessor" v="{ids[p]}" />' for p in lane.predecessors]
    lines += [f'    <tag k="successor" v="{ids[s]}" />' for s in lane.successors]
    lines.append("  </way>")
    return "\n".join(lines)


def map_xml(net: RoadNetwork) -> str:
    """The vector map XML: all nodes first, then one way per lane (k before v, literal booleans)."""
    ids = lane_ids(net)
    out = io.StringIO()
    out.write('<?xml version="1.0" encoding="utf-8"?>\n<ArgoverseVectorMap>\n')
    for k, (x, y) in enumerate(net.points):
        out.write(f'  <node id="{k}" x="{x:.6f}" y="{y:.6f}" />\n')
    node0 = np.concatenate([[0], np.cumsum([len(l.centerline) for l in net.lanes])])
    for i in range(len(net.lanes)):
        out.write(_way_xml(net, i, int(node0[i]), ids))
        out.write("\n")
    out.write("</ArgoverseVectorMap>\n")
    return out.getvalue()


def write_map(net: RoadNetwork, map_dir: Path) -> None:
    """Write the vector map, the halluc bbox table and the table-index-to-lane-id JSON."""
    ids = lane_ids(net)
    prefix = f"{CITY}_{CITY_ID}"
    write_file(map_dir / f"pruned_argoverse_{prefix}_vector_map.xml", map_xml(net))
    rounded = np.round(net.points, 6)
    lo = np.full((len(net.lanes), 2), np.inf)
    hi = np.full((len(net.lanes), 2), -np.inf)
    np.minimum.at(lo, net.point_lane, rounded)
    np.maximum.at(hi, net.point_lane, rounded)
    table = np.concatenate([lo - HALLUC_MARGIN, hi + HALLUC_MARGIN], axis=1).astype(np.float64)
    buf = io.BytesIO()
    np.save(buf, table)
    write_file(map_dir / f"{prefix}_halluc_bbox_table.npy", buf.getvalue())
    index = {str(i): int(lane_id) for i, lane_id in enumerate(ids)}
    write_file(map_dir / f"{prefix}_tableidx_to_laneid_map.json", json.dumps(index))


def _track_ids(scene: Scene, rng: np.random.Generator) -> list[str]:
    """AV gets the all-zero id; the others uuid-like ids with increasing random numbers."""
    numbers = int(rng.integers(1000, 80000)) + np.cumsum(rng.integers(1, 40, size=len(scene.tracks)))
    ids = [f"00000000-0000-0000-0000-{n:012d}" for n in numbers]
    ids[scene.av] = AV_TRACK_ID
    return ids


def scene_csv(scene: Scene, rng: np.random.Generator, num_steps: int) -> str:
    """The forecasting CSV of a scene, its first ``num_steps`` steps, sorted by time then track id."""
    ids = _track_ids(scene, rng)
    types = ["OTHERS"] * len(ids)
    types[scene.focal], types[scene.av] = "AGENT", "AV"
    base = float(rng.uniform(315_960_000.0, 315_990_000.0))
    stamps = [repr(base + 0.1 * k) for k in range(num_steps)]
    order = sorted(range(len(ids)), key=lambda i: ids[i])
    rows = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n"]
    for k in range(num_steps):
        for i in order:
            tr = scene.tracks[i]
            if tr.valid[k]:
                x, y = tr.positions[k]
                rows.append(f"{stamps[k]},{ids[i]},{types[i]},{float(x)!r},{float(y)!r},{CITY}\n")
    return "".join(rows)


def write_scene(scene: Scene, path: Path, rng: np.random.Generator, num_steps: int) -> None:
    """Write one AV1 CSV atomically."""
    write_file(path, scene_csv(scene, rng, num_steps))
