"""Scene graphs: hand-made scenes with hand-computed values, real scenes against raw rows."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from torch_geometric.loader import DataLoader

from proin_pyg.data import av1, scene
from proin_pyg.data.errors import ScenarioError
from proin_pyg.data.lanegraph import build_lane_graph, lane_map_from_lanes
from proin_pyg.data.types import Lane, Tracks

FEATS = ["turn_left", "turn_right", "is_intersection", "has_traffic_control"]
ATTRS = {name: 0.0 for name in FEATS}
SRC = "/hand/made.csv"


def edge_set(edges: dict[str, np.ndarray], name: str) -> set[tuple[int, int]]:
    return set(map(tuple, edges[name].T.tolist()))


def lane(lane_id: int, pts: list[tuple[float, float]], **kw: object) -> Lane:
    return Lane(lane_id, np.array(pts, dtype=float), attributes=dict(ATTRS), **kw)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# lane graph on hand-made maps
# ----------------------------------------------------------------------------------------------
def test_dilated_edges_chain_and_branch() -> None:
    """A -> B -> C (3 points each), and A -> D. Nodes: A 0,1  B 2,3  C 4,5  D 6,7."""
    lanes = [lane(1, [(0, 0), (1, 0), (2, 0)], successors=[2, 4]),
             lane(2, [(2, 0), (3, 0), (4, 0)], successors=[3], predecessors=[1]),
             lane(3, [(4, 0), (5, 0), (6, 0)], predecessors=[2]),
             lane(4, [(2, 0), (3, 1), (4, 2)], predecessors=[1])]
    nodes, edges = build_lane_graph(lane_map_from_lanes(lanes, FEATS, SRC), (1, 2, 4))
    assert nodes.lane.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    pre1 = {(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (1, 6), (6, 7)}
    pre2 = {(0, 2), (1, 3), (2, 4), (3, 5), (0, 6), (1, 7)}
    pre4 = {(0, 4), (1, 5)}
    for d, want in [(1, pre1), (2, pre2), (4, pre4)]:
        assert edge_set(edges, f"pre_{d}") == want
        assert edge_set(edges, f"suc_{d}") == {(b, a) for a, b in want}
    assert set(edges) == {"pre_1", "suc_1", "pre_2", "suc_2", "pre_4", "suc_4", "left", "right"}


def test_topology_recorded_on_one_side_only_connects() -> None:
    """B lists A as predecessor but A lists no successor: the chain still crosses A -> B."""
    lanes = [lane(1, [(0, 0), (1, 0)]), lane(2, [(1, 0), (2, 0)], predecessors=[1])]
    _, edges = build_lane_graph(lane_map_from_lanes(lanes, FEATS, SRC), (1, 2))
    assert edge_set(edges, "pre_1") == {(0, 1)} and edge_set(edges, "pre_2") == set()


def test_left_right_neighbour_edges() -> None:
    """R (y=0, 4 segments) has left neighbour L1 (y=3.5, 2 segments) whose successor is L2."""
    lanes = [
        lane(10, [(0, 0), (10, 0), (20, 0), (30, 0), (40, 0)], left_neighbor=11),  # nodes 0-3
        lane(11, [(0, 3.5), (10, 3.5), (20, 3.5)], successors=[12], right_neighbor=10),  # 4, 5
        lane(12, [(20, 3.5), (30, 3.5), (40, 3.5)], predecessors=[11]),  # nodes 6, 7
        lane(13, [(0, 20), (10, 20)], left_neighbor=14),  # node 8: neighbour 10 m away
        lane(14, [(0, 30), (10, 30)]),  # node 9
        lane(15, [(0, -40), (10, -40)], right_neighbor=16),  # node 10: opposite direction
        lane(16, [(10, -43), (0, -43)]),  # node 11
    ]
    _, edges = build_lane_graph(lane_map_from_lanes(lanes, FEATS, SRC), (1,))
    # source = nearest node of the neighbour (or its pre/suc lanes), target = the node itself
    assert edge_set(edges, "left") == {(4, 0), (5, 1), (6, 2), (7, 3)}
    # from L1's nodes the nearest right candidates are R's first two nodes
    assert edge_set(edges, "right") == {(0, 4), (1, 5)}


# ----------------------------------------------------------------------------------------------
# hand-made scene: frame, agent features, lanes
# ----------------------------------------------------------------------------------------------
def hand_tracks(num_steps: int = 50) -> Tracks:
    """Focal moves +y 1 m/step, at (10, 39) at T=19. Other tracks: see the asserts."""
    t = np.arange(num_steps, dtype=float)
    n = 5
    pos = np.full((n, num_steps, 2), np.nan)
    valid = np.zeros((n, num_steps), dtype=bool)
    pos[0] = np.stack([np.full(num_steps, 10.0), 20.0 + t], 1)  # focal ("b")
    pos[1] = np.stack([np.full(num_steps, 13.0), 20.0 + t], 1)  # 3 m east of it: scene (0, -3)
    pos[2] = 500.0  # far away
    pos[3] = np.stack([np.full(num_steps, 12.0), 20.0 + t], 1)  # close but missing at T
    pos[4] = np.stack([np.full(num_steps, 7.0), 20.0 + t], 1)
    valid[:] = True
    valid[1, [0, 1, 2, 5, 30]] = False
    valid[3, 19] = False
    pos[~valid] = np.nan
    return Tracks(scenario_id="hand", city="PIT", track_ids=["b", "c", "d", "e", "f"],
                  positions=pos, valid=valid, types=["AGENT", "OTHERS", "OTHERS", "OTHERS", "AV"],
                  focal_index=0, scored=np.array([True, False, False, False, False]), num_hist=20,
                  source=SRC)


def hand_lanes() -> list[Lane]:
    return [
        lane(1, [(10, 0), (10, 50), (10, 100)]),  # along the focal path
        lane(2, [(1000, 1000), (1010, 1000)]),  # far away
        lane(3, [(10, 138.9), (10, 300)], successors=[], predecessors=[]),  # one point inside
        lane(4, [(-200, 39), (300, 39)]),  # crosses the box, no point inside
    ]


def build_hand(tracks: Tracks, lanes: list[Lane] | None = None, **kw: object) -> scene.ScenarioGraph:
    return scene.build_scene(tracks, hand_lanes() if lanes is None else lanes, num_hist=20,
                             num_future=30, lane_feature_names=FEATS,
                             agent_types=scene.AV1_AGENT_TYPES, **kw)  # type: ignore[arg-type]


def test_hand_scene_frame_agents_lanes() -> None:
    data = build_hand(hand_tracks())
    np.testing.assert_array_equal(data.origin.numpy(), [[10, 39]])
    np.testing.assert_allclose(data.rotation[0].numpy(), [[0, -1], [1, 0]], atol=1e-7)
    ag = data["agent"]
    assert ag.track_id == ["b", "c", "f"]
    assert ag.is_focal.tolist() == [True, False, False] and ag.is_scored.tolist() == [True, False, False]
    assert ag.type.tolist() == [1, 2, 0]
    np.testing.assert_allclose(ag.pos.numpy(), [[0, 0], [0, -3], [0, 3]], atol=1e-6)
    x = ag.x.numpy()
    assert x.shape == (3, 20, 3)
    np.testing.assert_allclose(x[0, 0], [0, 0, 1])
    np.testing.assert_allclose(x[0, 1:], np.tile([1, 0, 1], (19, 1)), atol=1e-6)
    want = np.tile([1.0, 0, 1], (20, 1))
    want[[0, 1, 2, 5]] = 0  # missing steps: flag 0, displacement 0
    want[[3, 6]] = [0, 0, 1]  # first valid step and the step after a gap: displacement 0
    np.testing.assert_allclose(x[1], want, atol=1e-6)
    y, yv = ag.y.numpy(), ag.y_valid.numpy()
    np.testing.assert_allclose(y[0], np.stack([np.arange(1, 31), np.zeros(30)], 1), atol=1e-5)
    assert yv[0].all() and not yv[1, 30 - 20] and yv[1].sum() == 29
    np.testing.assert_array_equal(y[1, 10], [0, 0])
    ln = data["lane"]
    assert ln.lane_id.tolist() == [1, 1, 3]
    np.testing.assert_allclose(ln.x.numpy()[:2], [[50, 0, -14, 0, 0, 0, 0, 0], [50, 0, 36, 0, 0, 0, 0, 0]],
                               atol=1e-4)
    np.testing.assert_allclose(ln.pos.numpy(), ln.x.numpy()[:, 2:4])
    assert edge_set({"e": data["lane", "pre_1", "lane"].edge_index.numpy()}, "e") == {(0, 1)}


def test_test_split_tracks_have_no_targets() -> None:
    tracks = hand_tracks()
    tracks.positions, tracks.valid = tracks.positions[:, :20], tracks.valid[:, :20]
    data = build_hand(tracks)
    assert data["agent"].y.shape == (3, 30, 2)
    assert not data["agent"].y_valid.any() and not data["agent"].y.any()


def test_frame_fallbacks() -> None:
    tracks = hand_tracks()
    tracks.positions[0, 18] = tracks.positions[0, 17] + [-0.002, 0.0]  # < 1 cm before T-1
    tracks.positions[0, 19] = tracks.positions[0, 18] + [0.003, 0.0]  # < 1 cm at T
    # AV1: last history displacement >= 1 cm is 16 -> 17 (+y)
    np.testing.assert_allclose(build_hand(tracks).rotation[0].numpy(), [[0, -1], [1, 0]], atol=1e-7)
    tracks.headings = np.full(tracks.valid.shape, np.pi)  # AV2: recorded heading at T wins
    np.testing.assert_allclose(build_hand(tracks).rotation[0].numpy(), [[-1, 0], [0, -1]], atol=1e-7)
    tracks.headings = None
    tracks.positions[0, :20] = tracks.positions[0, 19]  # never moves: identity
    np.testing.assert_allclose(build_hand(tracks).rotation[0].numpy(), np.eye(2))


@pytest.mark.parametrize("case,problem", [
    ("focal_missing_at_T", "not observed at the last history step"),
    ("nan", "NaN or infinite"),
    ("no_lanes", "no lane within"),
    ("one_point_lane", "needs >= 2 points"),
    ("unknown_ref", "unknown successor"),
    ("unknown_type", "not in"),
    ("no_focal", "no focal agent"),
    ("steps", "40 steps"),
    ("missing_attribute", "missing attributes"),
])
def test_bad_scene_input(case: str, problem: str) -> None:
    tracks, lanes = hand_tracks(), hand_lanes()
    if case == "focal_missing_at_T":
        tracks.valid[0, 19] = False
    elif case == "nan":
        tracks.positions[4, 3] = [np.inf, 0.0]
    elif case == "no_lanes":
        lanes = [lanes[1]]
    elif case == "one_point_lane":
        lanes.append(lane(9, [(10, 10)]))
    elif case == "unknown_ref":
        lanes[0].successors = [77]
    elif case == "unknown_type":
        tracks.types[4] = "BUS"
    elif case == "no_focal":
        tracks.focal_index = -1
    elif case == "steps":
        tracks.positions, tracks.valid = tracks.positions[:, :40], tracks.valid[:, :40]
    elif case == "missing_attribute":
        lanes[0].attributes = {}
    with pytest.raises(ScenarioError, match=f"{re.escape(SRC)}: .*{problem}"):
        build_hand(tracks, lanes)


# ----------------------------------------------------------------------------------------------
# batching
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_batching_increments_mode_agent_index(av1_root: Path) -> None:
    files = sorted((av1_root / "forecasting_sample" / "data").glob("*.csv"))[:2]
    graphs = [scene.build_av1_scene(f, av1_root / "map_files") for f in files]
    k = 6
    for g in graphs:
        n = g["agent"].num_nodes
        g["mode"].agent_index = torch.arange(n).repeat_interleave(k)
        g["mode"].mode_index = torch.arange(k).repeat(n)
    batch = next(iter(DataLoader(graphs, batch_size=2)))
    n0, n1 = (g["agent"].num_nodes for g in graphs)
    want = torch.cat([torch.arange(n0), torch.arange(n1) + n0]).repeat_interleave(k)
    assert torch.equal(batch["mode"].agent_index, want)
    assert torch.equal(batch["mode"].mode_index, torch.arange(k).repeat(n0 + n1))
    l0 = graphs[0]["lane"].num_nodes
    e1 = graphs[1]["lane", "suc_2", "lane"].edge_index
    assert torch.equal(batch["lane", "suc_2", "lane"].edge_index[:, -e1.shape[1]:], e1 + l0)
    assert batch.origin.shape == (2, 2) and batch.rotation.shape == (2, 2, 2)
    assert batch.scenario_id == [f.stem for f in files]
    assert batch["agent"].is_focal.sum() == 2


# ----------------------------------------------------------------------------------------------
# real scenes against the raw rows
# ----------------------------------------------------------------------------------------------
def to_world(data: scene.ScenarioGraph, xy: torch.Tensor) -> np.ndarray:
    rot = data.rotation[0].double().numpy()
    return xy.double().numpy() @ rot.T + data.origin[0].double().numpy()


def check_against_raw(data: scene.ScenarioGraph, raw: pd.DataFrame, num_hist: int, num_future: int,
                      test_split: bool) -> None:
    """raw columns: tid, step, x, y (world); checks agents, targets, displacements, frame."""
    ag = data["agent"]
    table = {(t, s): (x, y) for t, s, x, y in raw[["tid", "step", "x", "y"]].itertuples(index=False)}
    focal = ag.track_id[int(ag.is_focal.nonzero()[0, 0])]
    t_last = num_hist - 1
    pos_w = to_world(data, ag.pos)
    rot = data.rotation[0].double().numpy()
    origin = data.origin[0].double().numpy()
    # kept agents = observed at T and inside the +-100 m box (focal always)
    at_t = raw[raw.step == t_last]
    scene_xy = (at_t[["x", "y"]].to_numpy() - origin) @ np.linalg.inv(rot.T)
    inside = (np.abs(scene_xy) <= 100.0).all(axis=1) | (at_t.tid == focal).to_numpy()
    assert ag.track_id == sorted(at_t.tid[inside])
    np.testing.assert_allclose(table[(focal, t_last)], origin, atol=1e-3)
    d = np.subtract(table[(focal, t_last)], table[(focal, t_last - 1)])
    if np.hypot(*d) > 0.01:
        np.testing.assert_allclose(rot[:, 0], d / np.hypot(*d), atol=1e-6)
    y_w = to_world(data, ag.y.reshape(-1, 2)).reshape(len(ag.track_id), num_future, 2)
    disp = ag.x[..., :2].double().numpy() @ rot.T
    for i, tid in enumerate(ag.track_id):
        np.testing.assert_allclose(pos_w[i], table[(tid, t_last)], atol=1e-4, rtol=0)
        for s in range(num_hist):
            ok = (tid, s) in table
            assert bool(ag.x[i, s, 2]) == ok
            if ok and (tid, s - 1) in table:
                np.testing.assert_allclose(disp[i, s], np.subtract(table[(tid, s)], table[(tid, s - 1)]),
                                           atol=1e-4, rtol=0)
            else:
                assert not ag.x[i, s, :2].any()
        for k in range(num_future):
            ok = (tid, num_hist + k) in table
            assert bool(ag.y_valid[i, k]) == ok and not (test_split and ok)
            if ok:
                np.testing.assert_allclose(y_w[i, k], table[(tid, num_hist + k)], atol=1e-4, rtol=0)
            else:
                assert not ag.y[i, k].any()


@pytest.mark.slow
def test_real_av1_scenes(av1_root: Path) -> None:
    files = sorted((av1_root / "forecasting_sample" / "data").glob("*.csv")) + sorted(
        (av1_root / "train" / "data").glob("*.csv"))
    for path in files:
        data = scene.build_av1_scene(path, av1_root / "map_files")
        raw = pd.read_csv(path, dtype={"TIMESTAMP": "float64", "TRACK_ID": "str", "X": "float64",
                                       "Y": "float64", "OBJECT_TYPE": "str", "CITY_NAME": "str"})
        ts = np.sort(raw.TIMESTAMP.unique())
        raw = pd.DataFrame({"tid": raw.TRACK_ID, "step": np.searchsorted(ts, raw.TIMESTAMP),
                            "x": raw.X, "y": raw.Y})
        check_against_raw(data, raw, 20, 30, test_split=False)
        assert data.scenario_id == path.stem and data["agent"].x.shape[1:] == (20, 3)
        # lanes: exactly those with a point inside the box, found by brute force over the city
        city = av1.load_city_map(av1_root / "map_files", data.city)
        lm = city.lanes
        rot, origin = data.rotation[0].double().numpy(), data.origin[0].double().numpy()
        pts = (lm.points - origin) @ np.linalg.inv(rot.T)
        inside = (np.abs(pts) <= 100.0).all(axis=1)
        row_of_point = np.repeat(np.arange(lm.num_lanes), np.diff(lm.offsets))
        want = set(lm.lane_ids[np.unique(row_of_point[inside])].tolist())
        ln = data["lane"]
        assert set(ln.lane_id.tolist()) == want and len(want) > 0
        rows = city.rows_of(np.array(sorted(want)))
        assert ln.num_nodes == int(sum(np.diff(lm.offsets)[rows] - 1))
        # node midpoints rebuilt in the city frame are midpoints of real centerline segments
        first = city.rows_of(ln.lane_id[:1].numpy())[0]
        cl = lm.centerline(first)
        np.testing.assert_allclose(to_world(data, ln.pos[:1])[0], 0.5 * (cl[0] + cl[1]), atol=1e-4)
        assert ln.x.shape[1] == 8


@pytest.mark.slow
def test_real_av2_scenes(av2_root: Path) -> None:
    dirs = sorted(p for split in ("train", "val", "test") for p in (av2_root / split).iterdir())
    for folder in dirs:
        data = scene.build_av2_scene(folder)
        raw = pq.read_table(next(folder.glob("*.parquet"))).to_pandas()
        test_split = folder.parent.name == "test"
        frame = pd.DataFrame({"tid": raw.track_id, "step": raw.timestep, "x": raw.position_x,
                              "y": raw.position_y})
        check_against_raw(data, frame, 50, 60, test_split)
        ag = data["agent"]
        cat = raw.groupby("track_id").object_category.first()
        typ = raw.groupby("track_id").object_type.first()
        assert ag.is_scored.tolist() == [bool(cat[t] >= 2) for t in ag.track_id]
        assert [scene.AV2_AGENT_TYPES[i] for i in ag.type.tolist()] == [typ[t] for t in ag.track_id]
        assert data["lane"].num_nodes > 0 and data["lane"].x.shape[1] == 4 + 34
        assert data["lane", "pre_8", "lane"].edge_index.shape[0] == 2
        if test_split:
            assert not ag.y_valid.any() and not ag.y.any()
        else:
            assert ag.y_valid[ag.is_focal].all()


# ----------------------------------------------------------------------------------------------
# bad input through the file-level builders
# ----------------------------------------------------------------------------------------------
def _fixture_csv(tmp_path: Path, drop_agent_at_t: int | None = None, offset: int = 0) -> Path:
    lines = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for t in range(50):
        lines.append(f"{100 + 0.1 * t:.1f},av,AV,{t + offset}.0,0.0,PIT")
        if t != drop_agent_at_t:
            lines.append(f"{100 + 0.1 * t:.1f},ag,AGENT,{t + offset}.5,1.0,PIT")
    path = tmp_path / "77.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_av1_file_builder_good_and_bad(tmp_path: Path) -> None:
    maps = Path(__file__).parent / "fixtures" / "av1_map"
    data = scene.build_av1_scene(_fixture_csv(tmp_path), maps)
    assert sorted(set(data["lane"].lane_id.tolist())) == [2001, 2002, 2003]
    assert data["lane"].num_nodes == 6 and data["agent"].track_id == ["ag", "av"]
    path = _fixture_csv(tmp_path, drop_agent_at_t=19)
    with pytest.raises(ScenarioError, match=f"{re.escape(str(path))}: .*not observed"):
        scene.build_av1_scene(path, maps)
    path = _fixture_csv(tmp_path, offset=5000)
    with pytest.raises(ScenarioError, match=f"{re.escape(str(path))}: .*no lane within"):
        scene.build_av1_scene(path, maps)


def test_av2_folder_without_files(tmp_path: Path) -> None:
    (tmp_path / "scenario_x.parquet").write_bytes(b"")
    with pytest.raises(ScenarioError, match=f"{re.escape(str(tmp_path))}: .*log_map_archive"):
        scene.build_av2_scene(tmp_path)


def test_scenario_graph_batches_like_heterodata(av1_root: Path) -> None:
    """The fast ``__inc__`` gives the same batch as HeteroData's own, apart from mode.agent_index."""
    from torch_geometric.data import HeteroData

    from proin_pyg.data.transforms import AddModeNodes, InteractionGraph

    files = sorted((av1_root / "forecasting_sample" / "data").glob("*.csv"))[:3]
    with_modes = [AddModeNodes(lane_mode_edges=True), InteractionGraph()]
    graphs = [with_modes[0](with_modes[1](scene.build_av1_scene(f, av1_root / "map_files")))
              for f in files]
    plain = []
    for g in graphs:
        h = HeteroData()
        for key, value in g.to_dict().items():
            if isinstance(key, tuple) or key in g.node_types:
                for name, v in value.items():
                    h[key][name] = v
            else:
                h[key] = value
        plain.append(h)
    ours = next(iter(DataLoader(graphs, batch_size=3)))
    ref = next(iter(DataLoader(plain, batch_size=3)))
    assert set(ours.edge_types) == set(ref.edge_types) and len(ours.edge_types) > 5
    for edge_type in ref.edge_types:
        assert torch.equal(ours[edge_type].edge_index, ref[edge_type].edge_index), edge_type
    for node_type in ("agent", "lane"):
        for name, value in ref[node_type].items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(ours[node_type][name], value), (node_type, name)
    counts = [g["agent"].num_nodes for g in graphs]
    offsets = torch.tensor([0, counts[0], counts[0] + counts[1]]).repeat_interleave(
        torch.tensor(counts) * 6)
    assert torch.equal(ours["mode"].agent_index, ref["mode"].agent_index + offsets)
