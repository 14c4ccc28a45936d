"""Synthetic scenario generator: official layouts and schemas, plausible motion, determinism.

Files are checked against FORMATS.md with plain pandas / pyarrow / xml.etree parsers here, and
(further down) through the project readers, i.e. the same code path as real data.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from scipy.spatial import cKDTree

from proin_pyg.data.synthetic import generate, split_counts
from proin_pyg.data.synthetic.cli import main_synth

DT = 0.1
UUID_TRACK = re.compile(r"^00000000-0000-0000-0000-\d{12}$")
UUID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}$")
MARKS = {"DASH_SOLID_YELLOW", "DASH_SOLID_WHITE", "DASHED_WHITE", "DASHED_YELLOW", "DOUBLE_SOLID_YELLOW",
         "DOUBLE_SOLID_WHITE", "DOUBLE_DASH_YELLOW", "DOUBLE_DASH_WHITE", "SOLID_YELLOW", "SOLID_WHITE",
         "SOLID_DASH_WHITE", "SOLID_DASH_YELLOW", "SOLID_BLUE", "NONE", "UNKNOWN"}
AV2_COLUMNS = [
    ("observed", "bool"), ("track_id", "string"), ("object_type", "string"), ("object_category", "int64"),
    ("timestep", "int64"), ("position_x", "double"), ("position_y", "double"), ("heading", "double"),
    ("velocity_x", "double"), ("velocity_y", "double"), ("scenario_id", "string"),
    ("start_timestamp", "double"), ("end_timestamp", "double"), ("num_timestamps", "int64"),
    ("focal_track_id", "string"), ("city", "string"),
]
SPLITS = {"train": 0.5, "val": 0.25, "test": 0.25}


@pytest.fixture(scope="module")
def av1_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("av1")
    generate("av1", out, 12, seed=3, splits=SPLITS, city_grid=8)
    return out


@pytest.fixture(scope="module")
def av2_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("av2")
    generate("av2", out, 12, seed=3, splits=SPLITS, city_grid=8)
    return out


# ------------------------------------------------------------------------------------------------
# plain parsers (FORMATS.md), independent of the project readers
# ------------------------------------------------------------------------------------------------
def parse_av1_xml(path: Path) -> dict[int, dict]:
    """Lanes of an AV1 vector map, parsed by the loader's rules (§A2.2); asserts the schema."""
    root = ET.parse(path).getroot()
    nodes: dict[int, tuple[float, float]] = {}
    lanes: dict[int, dict] = {}
    seen_way = False
    for el in root:
        assert el.tag in ("node", "way")
        if el.tag == "node":
            assert not seen_way, "nodes must come before ways"
            nodes[int(el.attrib["id"])] = (float(el.attrib["x"]), float(el.attrib["y"]))
            continue
        seen_way = True
        lane: dict = {"pred": [], "succ": [], "pts": []}
        for child in el:
            first = list(child.attrib)[0]
            if first == "k":
                assert list(child.attrib) == ["k", "v"]
                k, v = child.attrib["k"], child.attrib["v"]
                if k in ("predecessor", "successor"):
                    lane["pred" if k == "predecessor" else "succ"].append(int(v))
                else:
                    assert k not in lane, f"repeated unique key {k}"
                    lane[k] = v
            else:
                assert first == "ref"
                lane["pts"].append(nodes[int(child.attrib["ref"])])
        for key in ("has_traffic_control", "is_intersection"):
            assert lane[key] in ("True", "False")
        assert lane["turn_direction"] in ("NONE", "LEFT", "RIGHT")
        for key in ("l_neighbor_id", "r_neighbor_id"):
            assert lane[key] == "None" or lane[key].isdigit()
        lane["pts"] = np.array(lane["pts"])
        lanes[int(el.attrib["lane_id"])] = lane
    return lanes


def read_csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, dtype={"TIMESTAMP": "float64", "TRACK_ID": str, "OBJECT_TYPE": str,
                                    "X": "float64", "Y": "float64", "CITY_NAME": str})


def csv_tracks(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """positions [N, S, 2] (NaN unobserved), valid [N, S], object types, on the rank-of-timestamp grid."""
    steps = np.searchsorted(np.unique(df.TIMESTAMP.to_numpy()), df.TIMESTAMP.to_numpy())
    ids = sorted(df.TRACK_ID.unique())
    row = np.searchsorted(ids, df.TRACK_ID.to_numpy())
    pos = np.full((len(ids), steps.max() + 1, 2), np.nan)
    pos[row, steps] = df[["X", "Y"]].to_numpy()
    types = df.groupby("TRACK_ID").OBJECT_TYPE.first().loc[ids].tolist()
    return pos, ~np.isnan(pos[..., 0]), types


def av2_tracks(df: pd.DataFrame, steps: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    ids = sorted(df.track_id.unique())
    row = np.searchsorted(ids, df.track_id.to_numpy())
    pos = np.full((len(ids), steps, 2), np.nan)
    pos[row, df.timestep.to_numpy()] = df[["position_x", "position_y"]].to_numpy()
    types = df.groupby("track_id").object_type.first().loc[ids].tolist()
    return pos, ~np.isnan(pos[..., 0]), types


def dense_tree(lines: list[np.ndarray], step: float = 0.25) -> cKDTree:
    """KD-tree over centerlines densified to ``step`` m (distance to the polyline, not its vertices)."""
    out = []
    for line in lines:
        for a, b in zip(line[:-1], line[1:]):
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
            out.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    return cKDTree(np.concatenate(out))


def check_motion(pos: np.ndarray, valid: np.ndarray, types: list[str], tree: cKDTree,
                 vehicle_types: set[str]) -> None:
    """No teleporting, bounded acceleration, moving vehicles close to a centerline."""
    for p, v, kind in zip(pos, valid, types):
        pair = v[1:] & v[:-1]
        vel = np.diff(p, axis=0) / DT
        speed = np.linalg.norm(vel, axis=1)[pair]
        assert speed.size == 0 or speed.max() <= 40.0
        # consecutive steps: loose, since a few cm of noise alone gives ~2-3 m/s² per 0.1 s step
        pair2 = pair[1:] & pair[:-1]
        raw = np.linalg.norm(vel[1:] - vel[:-1], axis=1)[pair2] / DT
        assert raw.size == 0 or raw.max() <= 40.0, f"{kind}: step acceleration {raw.max():.1f} m/s²"
        # 1 s windows: raw 0.1 s second differences are dominated by the few-cm position noise
        win = pair[10:] & pair[:-10]
        acc = np.linalg.norm(vel[10:] - vel[:-10], axis=1)[win] / 1.0
        assert acc.size == 0 or acc.max() <= 10.0, f"{kind}: acceleration {acc.max():.1f} m/s²"
        q = p[v]
        if kind in vehicle_types and len(q) > 1 and np.linalg.norm(q - q[0], axis=1).max() >= 1.0:
            dist, _ = tree.query(q)
            assert dist.max() < 3.0, f"moving {kind} {dist.max():.2f} m from the nearest centerline"


# ------------------------------------------------------------------------------------------------
# AV1
# ------------------------------------------------------------------------------------------------
def test_av1_layout(av1_dir: Path) -> None:
    assert sorted(p.name for p in av1_dir.iterdir()) == ["GENERATED.json", "map_files", "test_obs", "train", "val"]
    assert sorted(p.name for p in (av1_dir / "map_files").iterdir()) == [
        "SYN_10000_halluc_bbox_table.npy", "SYN_10000_tableidx_to_laneid_map.json",
        "pruned_argoverse_SYN_10000_vector_map.xml"]
    counts = {s: len(list((av1_dir / s / "data").glob("*.csv"))) for s in ("train", "val", "test_obs")}
    assert counts == {"train": 6, "val": 3, "test_obs": 3}
    stems = [int(p.stem) for p in av1_dir.glob("*/data/*.csv")]
    assert sorted(stems) == list(range(1, 13))
    assert not list(av1_dir.rglob("*.tmp"))


def test_av1_map_schema_and_topology(av1_dir: Path) -> None:
    mdir = av1_dir / "map_files"
    lanes = parse_av1_xml(mdir / "pruned_argoverse_SYN_10000_vector_map.xml")
    table = np.load(mdir / "SYN_10000_halluc_bbox_table.npy")
    index = json.loads((mdir / "SYN_10000_tableidx_to_laneid_map.json").read_text())
    assert table.dtype == np.float64 and table.shape == (len(lanes), 4)
    assert [index[str(i)] for i in range(len(lanes))] == list(lanes)
    for row, (lane_id, lane) in zip(table, lanes.items()):
        pts = lane["pts"]
        assert pts.shape == (10, 2)
        assert np.allclose(row, [*(pts.min(0) - 1.9), *(pts.max(0) + 1.9)])
        for s in lane["succ"]:
            assert lane_id in lanes[s]["pred"]
            assert np.linalg.norm(lanes[s]["pts"][0] - pts[-1]) < 1e-5
        for key in ("l_neighbor_id", "r_neighbor_id"):
            if lane[key] != "None":
                assert int(lane[key]) in lanes
    values = lambda k: {lane[k] for lane in lanes.values()}  # noqa: E731
    assert values("turn_direction") == {"NONE", "LEFT", "RIGHT"}
    assert values("is_intersection") == values("has_traffic_control") == {"True", "False"}
    assert sum(lane["l_neighbor_id"] != "None" for lane in lanes.values()) > len(lanes) // 10
    assert max(len(lane["succ"]) for lane in lanes.values()) >= 3  # left / straight / right
    lengths = [np.linalg.norm(np.diff(lane["pts"], axis=0), axis=1).sum() for lane in lanes.values()]
    assert 5.0 < np.median(lengths) < 40.0


def test_av1_csvs(av1_dir: Path) -> None:
    lanes = parse_av1_xml(av1_dir / "map_files" / "pruned_argoverse_SYN_10000_vector_map.xml")
    tree = dense_tree([lane["pts"] for lane in lanes.values()])
    for path in sorted(av1_dir.glob("*/data/*.csv")):
        text = path.read_text()
        assert text.startswith("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n")
        df = read_csv(path)
        stamps = np.unique(df.TIMESTAMP)
        assert len(stamps) == (20 if path.parts[-3] == "test_obs" else 50)
        assert stamps[0] > 3e8 and np.allclose(np.diff(stamps), 0.1, atol=1e-5)
        assert (df.CITY_NAME == "SYN").all()
        assert df.TRACK_ID.map(UUID_TRACK.match).all()
        pos, valid, types = csv_tracks(df)
        assert types.count("AGENT") == 1 and types.count("AV") == 1
        assert set(types) <= {"AGENT", "AV", "OTHERS"}
        assert 5 <= len(types) <= 100
        ids = sorted(df.TRACK_ID.unique())
        assert ids[types.index("AV")] == "00000000-0000-0000-0000-000000000000"
        focal = types.index("AGENT")
        assert valid[focal].all() and valid[types.index("AV")].all()
        assert np.linalg.norm(pos[focal, -1] - pos[focal, 0]) > 3.0
        assert (~valid.all(axis=1)).any(), "some tracks should start late or end early"
        check_motion(pos, valid, types, tree, {"AGENT", "AV", "OTHERS"})


def min_pair_distance(pos: np.ndarray) -> float:
    """Smallest distance between two tracks observed at the same step."""
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    d[np.arange(len(pos)), np.arange(len(pos))] = np.inf
    return float(np.nanmin(np.where(np.isnan(d), np.inf, d)))


def test_av1_no_collisions(av1_dir: Path) -> None:
    for path in sorted(av1_dir.glob("*/data/*.csv")):
        pos, _, _ = csv_tracks(read_csv(path))
        assert min_pair_distance(pos) > 1.5, path.name


@pytest.mark.slow
def test_av1_focal_agents_often_turn(tmp_path: Path) -> None:
    generate("av1", tmp_path, 40, seed=11, splits={"train": 1.0}, city_grid=8)
    turns = 0
    for path in (tmp_path / "train" / "data").glob("*.csv"):
        df = read_csv(path)
        f = df[df.OBJECT_TYPE == "AGENT"][["X", "Y"]].to_numpy()
        h0, h1 = f[5] - f[0], f[-1] - f[-6]
        change = np.angle(np.exp(1j * (np.arctan2(h1[1], h1[0]) - np.arctan2(h0[1], h0[0]))))
        turns += abs(change) > np.radians(30)
    assert 0.1 <= turns / 40 <= 0.8


# ------------------------------------------------------------------------------------------------
# AV2
# ------------------------------------------------------------------------------------------------
def _scenario_dirs(root: Path, split: str) -> list[Path]:
    return sorted(p for p in (root / split).iterdir() if p.is_dir())


def test_av2_layout(av2_dir: Path) -> None:
    assert sorted(p.name for p in av2_dir.iterdir()) == ["GENERATED.json", "test", "train", "val"]
    assert {s: len(_scenario_dirs(av2_dir, s)) for s in ("train", "val", "test")} == {
        "train": 6, "val": 3, "test": 3}
    for split in ("train", "val", "test"):
        for d in _scenario_dirs(av2_dir, split):
            assert UUID.match(d.name)
            assert sorted(p.name for p in d.iterdir()) == [
                f"log_map_archive_{d.name}.json", f"scenario_{d.name}.parquet"]


def test_av2_parquet_schema_and_tracks(av2_dir: Path) -> None:
    kinds: set[str] = set()
    for split in ("train", "val", "test"):
        for d in _scenario_dirs(av2_dir, split):
            table = pq.read_table(d / f"scenario_{d.name}.parquet")
            assert [(f.name, str(f.type)) for f in table.schema] == AV2_COLUMNS
            df = table.to_pandas()
            assert (df.scenario_id == d.name).all() and (df.num_timestamps == 110).all()
            assert np.isclose(df.end_timestamp[0] - df.start_timestamp[0], 109e8)
            assert (df.observed == (df.timestep < 50)).all()
            assert df.timestep.max() == (49 if split == "test" else 109)
            assert df.object_category.isin([0, 1, 2, 3]).all()
            cat = df.groupby("track_id").object_category.first()
            focal = df.focal_track_id[0]
            assert (cat == 3).sum() == 1 and cat[focal] == 3 and "AV" in cat.index
            fdf = df[df.track_id == focal]
            assert len(fdf) == df.timestep.max() + 1 and (fdf.object_type == "vehicle").all()
            order = list(dict.fromkeys(df.track_id))
            assert order == sorted(order)
            for _, g in df.groupby("track_id"):
                assert (np.diff(g.timestep.to_numpy()) == 1).all()  # contiguous, increasing
            kinds |= set(df.object_type)
    assert {"vehicle", "pedestrian"} <= kinds
    assert kinds <= {"vehicle", "pedestrian", "cyclist", "bus", "static"}


def test_av2_maps_and_motion(av2_dir: Path) -> None:
    lane_types: set[str] = set()
    for d in _scenario_dirs(av2_dir, "train") + _scenario_dirs(av2_dir, "val"):
        doc = json.loads((d / f"log_map_archive_{d.name}.json").read_text())
        assert list(doc) == ["drivable_areas", "lane_segments", "pedestrian_crossings"]
        lanes = doc["lane_segments"]
        assert 30 <= len(lanes) <= 400
        lines = []
        for key, lane in lanes.items():
            assert sorted(lane) == ["centerline", "id", "is_intersection", "lane_type", "left_lane_boundary",
                                    "left_lane_mark_type", "left_neighbor_id", "predecessors",
                                    "right_lane_boundary", "right_lane_mark_type", "right_neighbor_id",
                                    "successors"]
            assert int(key) == lane["id"] and lane["lane_type"] in ("VEHICLE", "BIKE")
            assert {lane["left_lane_mark_type"], lane["right_lane_mark_type"]} <= MARKS
            for nb in (lane["left_neighbor_id"], lane["right_neighbor_id"]):
                assert nb is None or str(nb) in lanes
            assert len(lane["left_lane_boundary"]) >= 2 and len(lane["right_lane_boundary"]) >= 2
            lines.append(np.array([[p["x"], p["y"]] for p in lane["centerline"]]))
        assert any(lane["is_intersection"] for lane in lanes.values())
        for area in doc["drivable_areas"].values():
            assert len(area["area_boundary"]) >= 3
        for walk in doc["pedestrian_crossings"].values():
            assert len(walk["edge1"]) == len(walk["edge2"]) == 2
        df = pq.read_table(d / f"scenario_{d.name}.parquet").to_pandas()
        pos, valid, types = av2_tracks(df, 110)
        check_motion(pos, valid, types, dense_tree(lines), {"vehicle", "bus", "cyclist"})
        vehicles = [i for i, k in enumerate(types) if k in ("vehicle", "bus", "cyclist")]
        assert min_pair_distance(pos[vehicles]) > 1.5
        lane_types |= {lane["lane_type"] for lane in lanes.values()}
    assert lane_types == {"VEHICLE", "BIKE"}


# ------------------------------------------------------------------------------------------------
# determinism, splits, CLI
# ------------------------------------------------------------------------------------------------
def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["av1", "av2"])
def test_same_seed_same_bytes(tmp_path: Path, fmt: str) -> None:
    generate(fmt, tmp_path / "a", 6, seed=5, city_grid=6)
    generate(fmt, tmp_path / "b", 6, seed=5, city_grid=6)
    generate(fmt, tmp_path / "c", 6, seed=6, city_grid=6)
    a, b, c = (_digest(tmp_path / k) for k in "abc")
    assert a == b
    scenes = [k for k in a if k.endswith((".csv", ".parquet"))]
    assert len(scenes) == 6
    if fmt == "av1":  # same file names, different contents
        assert all(a[k] != c[k] for k in scenes)
    else:  # scenario ids come from the seed
        assert not set(scenes) & set(c)


def test_parallel_matches_serial(tmp_path: Path) -> None:
    generate("av2", tmp_path / "serial", 8, seed=2, city_grid=6)
    generate("av2", tmp_path / "parallel", 8, seed=2, city_grid=6, workers=2)
    assert _digest(tmp_path / "serial") == _digest(tmp_path / "parallel")


def test_split_counts() -> None:
    assert split_counts(10, {"train": 0.8, "val": 0.1, "test": 0.1}) == {"train": 8, "val": 1, "test": 1}
    assert sum(split_counts(7, {"train": 1, "val": 1, "test": 1}).values()) == 7
    with pytest.raises(ValueError):
        generate("av1", "/nonexistent", 1, 0, splits={"holdout": 1.0})


def test_cli(tmp_path: Path) -> None:
    rc = main_synth(["--format", "av1", "--out", str(tmp_path), "--scenes", "3", "--seed", "1",
                     "--splits", "train=2,val=1", "--city-grid", "5"])
    assert rc == 0
    assert len(list((tmp_path / "train" / "data").glob("*.csv"))) == 2
    assert len(list((tmp_path / "val" / "data").glob("*.csv"))) == 1
    with pytest.raises(SystemExit):
        main_synth(["--format", "av3", "--out", str(tmp_path), "--scenes", "1"])


# ------------------------------------------------------------------------------------------------
# never over files of others, never stale leftovers
# ------------------------------------------------------------------------------------------------
def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                  if p.is_file() and p.name != "GENERATED.json")


@pytest.mark.parametrize("tool", ["synth", "datamodule"])
def test_generation_refuses_a_folder_holding_real_data(tmp_path: Path, tool: str) -> None:
    from proin_pyg.data.generated import GeneratedDataModule

    real = tmp_path / "train" / "data" / "1.csv"
    real.parent.mkdir(parents=True)
    real.write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n")  # a user's real CSV
    with pytest.raises(FileExistsError, match=re.escape(str(real))):
        if tool == "synth":
            main_synth(["--format", "av1", "--out", str(tmp_path), "--scenes", "3", "--city-grid", "5"])
        else:
            GeneratedDataModule(format="av1", root=str(tmp_path), num_scenes=3).ensure_generated()
    assert real.read_text().startswith("TIMESTAMP") and _files(tmp_path) == ["train/data/1.csv"]
    assert not (tmp_path / "GENERATED.json").exists()


@pytest.mark.parametrize("fmt", ["av1", "av2"])
def test_rerun_with_fewer_scenes_leaves_exactly_the_new_scenes(tmp_path: Path, fmt: str) -> None:
    root = tmp_path / "root"
    generate(fmt, root, 8, seed=1, city_grid=5)
    _dataset(fmt)(root, "train", log=False)  # a dataset cache of these files (root/processed)
    assert list((root / "processed").glob("train-*/*.scene"))
    generate(fmt, root, 3, seed=2, city_grid=5)
    marker = json.loads((root / "GENERATED.json").read_text())
    assert marker["files"] == _files(root) and marker["complete"] and marker["num_scenes"] == 3
    assert len([f for f in marker["files"] if f.endswith((".csv", ".parquet"))]) == 3
    generate(fmt, tmp_path / "fresh", 3, seed=2, city_grid=5)
    assert _digest(tmp_path / "fresh") == _digest(root)
    assert not (root / "processed").exists()  # graphs of replaced files are not reused
    # a file added by the user makes the folder foreign again
    (root / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        generate(fmt, root, 3, seed=2, city_grid=5)


# ------------------------------------------------------------------------------------------------
# the project readers and datasets (the code path real data takes)
# ------------------------------------------------------------------------------------------------
def test_av1_through_project_readers(av1_dir: Path) -> None:
    from proin_pyg.data.av1 import load_city_map, read_av1_csv
    from proin_pyg.data.datasets import Argoverse1Dataset

    city = load_city_map(av1_dir / "map_files", "SYN")
    assert city.city_id == 10000 and city.lanes.num_lanes == city.bbox.shape[0]
    assert city.lanes.suc.shape[1] > 0 and (city.lanes.left >= 0).any()
    for path in sorted(av1_dir.glob("*/data/*.csv")):
        tracks = read_av1_csv(path)
        assert tracks.city == "SYN" and tracks.num_steps == (20 if path.parts[-3] == "test_obs" else 50)
        assert tracks.valid[tracks.focal_index].all()
        x, y = tracks.positions[tracks.focal_index, 19]
        assert 30 <= len(city.lanes_in_box(x - 100, y - 100, x + 100, y + 100)) <= 600
    for split, count in (("train", 6), ("val", 3), ("test_obs", 3)):
        ds = Argoverse1Dataset(av1_dir, split, strict=True, log=False)
        assert len(ds) == count and not ds.skipped
        assert bool(ds[0]["agent"].y_valid.any()) == (split != "test_obs")


def test_av2_through_project_readers(av2_dir: Path) -> None:
    from proin_pyg.data.av2 import read_av2_map, read_av2_scenario
    from proin_pyg.data.datasets import Argoverse2Dataset

    for split in ("train", "val", "test"):
        for d in _scenario_dirs(av2_dir, split):
            tracks = read_av2_scenario(d / f"scenario_{d.name}.parquet")
            assert tracks.scenario_id == d.name and tracks.city == "synthetic"
            assert tracks.num_steps == (50 if split == "test" else 110)
            assert tracks.valid[tracks.focal_index].all() and tracks.types[tracks.focal_index] == "vehicle"
            lanes, _ = read_av2_map(d / f"log_map_archive_{d.name}.json")
            assert lanes.num_lanes >= 30 and lanes.attributes[:, 0].any()  # some intersection lanes
        ds = Argoverse2Dataset(av2_dir, split, strict=True, log=False)
        assert len(ds) == len(_scenario_dirs(av2_dir, split)) and not ds.skipped
        assert bool(ds[0]["agent"].y_valid.any()) == (split != "test")


def test_a_marker_without_a_file_list_is_not_trusted(tmp_path: Path) -> None:
    """Older versions marked a folder as generated even over real data: their marker is refused."""
    (tmp_path / "GENERATED.json").write_text(json.dumps({"format": "av1", "num_scenes": 3, "seed": 0}))
    with pytest.raises(ValueError, match="without a file list"):
        generate("av1", tmp_path, 3, city_grid=5)


# ------------------------------------------------------------------------------------------------
# issue 23 item 3: never through a link; item 4: never deletes what it did not write
# ------------------------------------------------------------------------------------------------
REAL_CSV = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n315969629.0,00000000-0000-0000-0000-000000000000,AV,1.0,2.0,MIA\n"


def _real_tree(base: Path) -> dict[str, bytes]:
    """A folder of "real" data outside the generation root: an AV1 split and a map folder."""
    (base / "train" / "data").mkdir(parents=True)
    (base / "train" / "data" / "1.csv").write_text(REAL_CSV)
    (base / "maps").mkdir()
    (base / "maps" / "pruned_argoverse_SYN_10000_vector_map.xml").write_text("<real/>")
    (base / "one.csv").write_text(REAL_CSV)
    return {p.relative_to(base).as_posix(): p.read_bytes() for p in base.rglob("*") if p.is_file()}


def _tree_bytes(base: Path) -> dict[str, bytes]:
    return {p.relative_to(base).as_posix(): p.read_bytes() for p in base.rglob("*") if p.is_file()}


# link inside the root -> target inside the real folder
LINKS = {"split folder": ("train", "train"), "map folder": ("map_files", "maps"),
         "scene file": ("train/data/1.csv", "one.csv"), "processed cache": ("processed", "maps")}


@pytest.mark.parametrize("tool", ["synth", "datamodule"])
@pytest.mark.parametrize("kind", list(LINKS))
def test_generation_refuses_a_root_holding_a_link(tmp_path: Path, kind: str, tool: str) -> None:
    from proin_pyg.data.generated import GeneratedDataModule

    real = tmp_path / "real"
    before = _real_tree(real)
    root = tmp_path / "root"
    link, target = LINKS[kind]
    (root / link).parent.mkdir(parents=True, exist_ok=True)
    (root / link).symlink_to(real / target)
    with pytest.raises(OSError, match=re.escape(str(root / link))):
        if tool == "synth":
            main_synth(["--format", "av1", "--out", str(root), "--scenes", "3", "--city-grid", "5"])
        else:
            GeneratedDataModule(format="av1", root=str(root), num_scenes=3).ensure_generated()
    assert _tree_bytes(real) == before  # the real files are byte-identical
    assert not (root / "GENERATED.json").exists()


def test_a_link_made_in_a_generated_root_is_refused_on_rerun(tmp_path: Path) -> None:
    real = tmp_path / "real"
    before = _real_tree(real)
    root = tmp_path / "root"
    generate("av1", root, 4, seed=1, splits={"train": 0.5, "val": 0.5}, city_grid=5)
    marker = (root / "GENERATED.json").read_bytes()
    shutil.rmtree(root / "val")
    (root / "val").symlink_to(real / "train")  # a generated split replaced by a link to real data
    with pytest.raises(OSError, match=re.escape(str(root / "val"))):
        generate("av1", root, 4, seed=2, splits={"train": 0.5, "val": 0.5}, city_grid=5)
    assert _tree_bytes(real) == before and (root / "GENERATED.json").read_bytes() == marker


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def _age(path: Path, seconds: float = 7200.0) -> None:
    old = time.time() - seconds
    os.utime(path, (old, old), follow_symlinks=False)


def test_only_temporaries_this_program_wrote_are_removed(tmp_path: Path) -> None:
    """A ``.tmp-*`` name is removed only when it is ``.tmp-<name>.<host>.<pid>.<hex8>`` of a dead
    writer (another host's: unchanged for an hour) and a regular file, or a folder of a name part
    the caller made as a folder."""
    from proin_pyg.files import remove_stale_temporaries, temporary_name

    dead = _dead_pid()
    own = temporary_name(tmp_path / "x.csv").name.split(".")
    host = own[-3]
    gone = [f".tmp-x.csv.{host}.{dead}.deadbeef", ".tmp-x.csv.otherhost.1.deadbeef"]
    kept_files = [".tmp-notes", ".tmp-x.csv", f".tmp-x.csv.{host}.{os.getpid()}.deadbeef",
                  ".tmp-y.csv.otherhost.1.deadbeef"]  # fresh: its writer may still run
    for name in gone + kept_files:
        (tmp_path / name).write_text("data")
    kept_dirs = [".tmp-mine", f".tmp-x.csv.{host}.{dead}.0badf00d"]  # folders: never files we write
    for name in kept_dirs:
        (tmp_path / name).mkdir()
        (tmp_path / name / "keep.txt").write_text("mine")
    staged = tmp_path / f".tmp-generating.{host}.{dead}.00c0ffee"
    staged.mkdir()
    (tmp_path / f".tmp-z.csv.{host}.{dead}.feedf00d").symlink_to(tmp_path / ".tmp-notes")  # not a file
    for p in tmp_path.iterdir():
        if p.name != ".tmp-y.csv.otherhost.1.deadbeef":
            _age(p)
    assert remove_stale_temporaries(tmp_path) == 2
    assert remove_stale_temporaries(tmp_path, folders=("generating",)) == 1
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(kept_files + kept_dirs + [f".tmp-z.csv.{host}.{dead}.feedf00d"])
    assert all((tmp_path / d / "keep.txt").read_text() == "mine" for d in kept_dirs)


def test_generation_keeps_a_users_temporary_looking_files(tmp_path: Path) -> None:
    generate("av1", tmp_path, 3, seed=1, city_grid=5)
    (tmp_path / ".tmp-mine").mkdir()
    (tmp_path / ".tmp-mine" / "thesis.tex").write_text("mine")
    _age(tmp_path / ".tmp-mine")
    with pytest.raises(FileExistsError, match=re.escape(str(tmp_path / ".tmp-mine"))):
        generate("av1", tmp_path, 3, seed=2, city_grid=5)
    assert (tmp_path / ".tmp-mine" / "thesis.tex").read_text() == "mine"


def _dataset(fmt: str):
    from proin_pyg.data.datasets import Argoverse1Dataset, Argoverse2Dataset

    return Argoverse1Dataset if fmt == "av1" else Argoverse2Dataset


@pytest.mark.parametrize("fmt", ["av1", "av2"])
def test_rerun_with_other_arguments_keeps_the_users_files_in_processed(tmp_path: Path, fmt: str) -> None:
    generate(fmt, tmp_path, 3, seed=1, splits={"train": 1.0}, city_grid=5)
    ds = _dataset(fmt)(tmp_path, "train", log=False)
    cache = Path(ds.processed_dir)
    assert len(list(cache.glob("*.scene"))) == 3
    mine = {cache / "notes.txt": b"mine", cache / "fake.scene": b"not a processed scene",
            tmp_path / "processed" / "README": b"my cache notes",
            tmp_path / "processed" / "mine" / "a.bin": b"\x00\x01"}
    for path, data in mine.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    generate(fmt, tmp_path, 2, seed=2, splits={"train": 1.0}, city_grid=5)
    assert all(path.read_bytes() == data for path, data in mine.items())
    left = sorted(p.relative_to(tmp_path / "processed").as_posix()
                  for p in (tmp_path / "processed").rglob("*") if p.is_file())
    assert left == sorted(p.relative_to(tmp_path / "processed").as_posix() for p in mine)
    assert len(_dataset(fmt)(tmp_path, "train", log=False)) == 2  # rebuilt from the new files


# ------------------------------------------------------------------------------------------------
# issue 23 item 11: bad arguments are one-line errors before any work
# ------------------------------------------------------------------------------------------------
BAD_SYNTH_ARGS = {
    "no scenes": (["--scenes", "0"], "--scenes"),
    "negative scenes": (["--scenes", "-5"], "--scenes"),
    "negative split": (["--splits", "train=-1,val=1"], "--splits"),
    "all splits zero": (["--splits", "train=0,val=0"], "--splits"),
    "split not a number": (["--splits", "train=abc"], "--splits"),
    "unknown split": (["--splits", "holdout=1"], "--splits"),
    "no city": (["--city-grid", "0"], "--city-grid"),
    "city without a junction to start from": (["--city-grid", "4"], "--city-grid"),
}


@pytest.mark.parametrize("case", list(BAD_SYNTH_ARGS))
def test_synth_refuses_bad_arguments_in_one_line_before_any_work(
        tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]) -> None:
    extra, option = BAD_SYNTH_ARGS[case]
    out = tmp_path / "out"
    argv = ["--format", "av1", "--out", str(out), "--scenes", "3", "--seed", "0", *extra]
    with pytest.raises(SystemExit) as exit_:
        main_synth(argv)
    assert exit_.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("proin synth: error: ") and option in last, last
    assert not out.exists()


@pytest.mark.parametrize("kwargs, word", [
    ({"num_scenes": 0}, "num_scenes"), ({"num_scenes": -5}, "num_scenes"),
    ({"splits": {"train": -1.0, "val": 1.0}}, "splits"), ({"splits": {"train": 0.0}}, "splits"),
    ({"splits": {"train": float("nan")}}, "splits"), ({"city_grid": 0}, "city_grid"),
    ({"city_grid": 4}, "city_grid")])
def test_generate_refuses_bad_arguments_before_any_work(tmp_path: Path, kwargs: dict, word: str) -> None:
    from proin_pyg.data.generated import GeneratedDataModule

    args = {"num_scenes": 3, "city_grid": 5, **kwargs}
    with pytest.raises(ValueError, match=word):
        generate("av1", tmp_path / "out", args.pop("num_scenes"), seed=0, **args)
    assert not (tmp_path / "out").exists()
    if "num_scenes" in kwargs:
        with pytest.raises(ValueError, match=word):
            GeneratedDataModule(format="av1", root=str(tmp_path / "dm"), num_scenes=kwargs["num_scenes"])
        assert not (tmp_path / "dm").exists()


# ------------------------------------------------------------------------------------------------
# issue 23 item 12: the generated data module tests on the split generation wrote
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt, folder", [("av1", "test_obs"), ("av2", "test")])
def test_generated_module_default_test_split_is_the_generated_one(tmp_path: Path, fmt: str, folder: str) -> None:
    from proin_pyg.data.generated import GeneratedDataModule

    dm = GeneratedDataModule(format=fmt, root=str(tmp_path), num_scenes=10, num_modes=0)
    assert dm.hparams.test_split == folder
    dm.setup("test")
    scenes = [p for p in (tmp_path / folder).rglob("*") if p.suffix in (".csv", ".parquet")]
    assert len(dm.dataset("test")) == len(scenes) >= 1
    assert not bool(dm.dataset("test")[0]["agent"].y_valid.any())  # observed steps only


@pytest.mark.parametrize("fmt, key, name", [("av1", "test_split", "testing"), ("av2", "test_split", "test_obs"),
                                            ("av1", "predict_split", "test_set")])
def test_generated_module_names_the_splits_it_writes(tmp_path: Path, fmt: str, key: str, name: str) -> None:
    from proin_pyg.data.generated import GeneratedDataModule

    written = "train, val, test_obs" if fmt == "av1" else "train, val, test"
    with pytest.raises(ValueError, match=re.escape(f"{key}={name!r}") + ".*" + re.escape(written)) as err:
        GeneratedDataModule(format=fmt, root=str(tmp_path / "r"), num_scenes=10, **{key: name})
    assert "download" not in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------------------------------------
# issue 23 item 11: a full disk during generation names the folder and the bytes needed
# ------------------------------------------------------------------------------------------------
class _SmallDisk:
    """``open`` of :mod:`proin_pyg.files` on a disk with ``free`` bytes: a write beyond fails
    with ENOSPC, as the kernel's would."""

    def __init__(self, free: int) -> None:
        self.free = free

    def __call__(self, path, mode="r", *args, **kwargs):
        f = open(path, mode, *args, **kwargs)
        if "w" in mode:
            disk, real_write = self, f.write

            def write(data):
                if len(data) > disk.free:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                disk.free -= len(data)
                return real_write(data)

            f.write = write
        return f


@pytest.mark.parametrize("fmt", ["av1", "av2"])
@pytest.mark.parametrize("rerun", [False, True])
def test_disk_full_during_generation_names_the_folder_and_the_bytes_needed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fmt: str, rerun: bool) -> None:
    from proin_pyg import files

    generate(fmt, tmp_path / "ref", 6, seed=4, city_grid=5)
    total = sum(len(b) for b in _tree_bytes(tmp_path / "ref").values())
    root = tmp_path / "root"
    if rerun:
        generate(fmt, root, 2, seed=1, city_grid=5)
    before = _tree_bytes(root) if rerun else {}
    monkeypatch.setattr(files, "open", _SmallDisk(total // 2), raising=False)
    with pytest.raises(OSError) as err:
        generate(fmt, root, 6, seed=4, city_grid=5)
    message = str(err.value)
    assert err.value.errno == errno.ENOSPC and str(root) in message and "\n" not in message
    assert ".tmp-" not in message  # the file by its final name, not an internal temporary
    need = int(re.search(r"need about ([\d,]+) bytes", message)[1].replace(",", ""))
    assert 0.6 * total <= need <= 1.6 * total, (need, total, message)
    assert _tree_bytes(root) == before  # nothing half written: the old tree (or nothing) as it was
    assert not [p for p in root.iterdir() if p.name.startswith(".tmp-")]
