"""AV1 / AV2 readers against the real sample files, the FORMATS.md fixture, and bad input."""
from __future__ import annotations

import json
import re
import pickle
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from proin_pyg.data import av1, av2
from proin_pyg.data.errors import ScenarioError

FIXTURES = Path(__file__).parent / "fixtures"
CSV_DTYPES = {"TIMESTAMP": "float64", "TRACK_ID": "str", "OBJECT_TYPE": "str", "X": "float64",
              "Y": "float64", "CITY_NAME": "str"}


def av1_csvs(av1_root: Path) -> list[Path]:
    return sorted((av1_root / "forecasting_sample" / "data").glob("*.csv")) + sorted(
        (av1_root / "train" / "data").glob("*.csv"))


def av2_dirs(av2_root: Path) -> list[Path]:
    return sorted(p for split in ("train", "val", "test") for p in (av2_root / split).iterdir())


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------
def test_scenario_error_names_file_and_survives_pickle() -> None:
    err = ScenarioError("/x/1.csv", "broken")
    assert str(err) == "/x/1.csv: broken" and isinstance(err, ValueError)
    again = pickle.loads(pickle.dumps(err))
    assert (again.path, again.problem, str(again)) == ("/x/1.csv", "broken", "/x/1.csv: broken")


# ----------------------------------------------------------------------------------------------
# AV1 CSV
# ----------------------------------------------------------------------------------------------
def test_av1_csv_matches_raw_rows(av1_root: Path) -> None:
    files = av1_csvs(av1_root)
    assert len(files) == 17
    for path in files:
        tracks = av1.read_av1_csv(path)
        raw = pd.read_csv(path, dtype=CSV_DTYPES)
        steps = np.sort(raw.TIMESTAMP.unique())
        ids = sorted(raw.TRACK_ID.unique())
        assert tracks.scenario_id == path.stem and tracks.city == raw.CITY_NAME[0]
        assert tracks.num_steps == 50 == len(steps) and tracks.track_ids == ids
        assert tracks.valid.sum() == len(raw)
        ti = np.array([ids.index(t) for t in raw.TRACK_ID])
        si = np.searchsorted(steps, raw.TIMESTAMP.to_numpy())
        np.testing.assert_array_equal(tracks.positions[ti, si], raw[["X", "Y"]].to_numpy())
        agent = raw.TRACK_ID[raw.OBJECT_TYPE == "AGENT"].unique()
        assert tracks.track_ids[tracks.focal_index] == agent[0] and len(agent) == 1
        assert tracks.valid[tracks.focal_index].all()
        assert tracks.scored.tolist() == [i == tracks.focal_index for i in range(len(ids))]
        assert tracks.types[ids.index(raw.TRACK_ID[raw.OBJECT_TYPE == "AV"].iloc[0])] == "AV"


def test_av1_test_split_has_20_steps(av1_root: Path, tmp_path: Path) -> None:
    raw = pd.read_csv(av1_root / "forecasting_sample/data/2645.csv", dtype=CSV_DTYPES)
    first20 = np.sort(raw.TIMESTAMP.unique())[:20]
    # shuffled rows: the reader must not depend on row order
    obs = raw[raw.TIMESTAMP.isin(first20)].sample(frac=1.0, random_state=0)
    path = tmp_path / "2645.csv"
    obs.to_csv(path, index=False, float_format="%.17g")
    tracks = av1.read_av1_csv(path)
    assert tracks.num_steps == 20
    full = av1.read_av1_csv(av1_root / "forecasting_sample/data/2645.csv")
    keep = full.valid[:, :20].any(axis=1)
    assert tracks.track_ids == [t for t, k in zip(full.track_ids, keep) if k]
    np.testing.assert_array_equal(np.nan_to_num(tracks.positions),
                                  np.nan_to_num(full.positions[keep, :20]))


def _write(tmp_path: Path, text: str, name: str = "9.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _csv_lines(n_steps: int = 50, agent: bool = True) -> list[str]:
    lines = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for t in range(n_steps):
        lines.append(f"{100 + 0.1 * t:.1f},av,AV,{t}.0,0.0,PIT")
        lines.append(f"{100 + 0.1 * t:.1f},ag,{'AGENT' if agent else 'OTHERS'},{t}.5,1.0,PIT")
    return lines


def test_av1_minimal_csv_parses(tmp_path: Path) -> None:
    tracks = av1.read_av1_csv(_write(tmp_path, "\n".join(_csv_lines()) + "\n"))
    assert tracks.track_ids == ["ag", "av"] and tracks.focal_index == 0 and tracks.city == "PIT"
    np.testing.assert_array_equal(tracks.positions[1, :, 0], np.arange(50.0))


@pytest.mark.parametrize("case", ["missing_column", "duplicate", "no_agent", "two_agents", "nan",
                                  "truncated", "steps", "empty", "bad_number", "two_cities"])
def test_av1_bad_csv(tmp_path: Path, case: str) -> None:
    lines = _csv_lines()
    if case == "missing_column":
        lines = [",".join(line.split(",")[:5]) for line in lines]
    elif case == "duplicate":
        lines.append(lines[5])
    elif case == "no_agent":
        lines = _csv_lines(agent=False)
    elif case == "two_agents":
        lines = [line.replace(",AV,", ",AGENT,") for line in lines]
    elif case == "nan":
        lines[8] = lines[8].replace(",1.0,", ",nan,")
    elif case == "truncated":
        lines[-1] = lines[-1][:15]
    elif case == "steps":
        lines = _csv_lines(n_steps=35)
    elif case == "empty":
        lines = lines[:1]
    elif case == "bad_number":
        lines[10] = lines[10].replace(",4.5,", ",4.5x,")
    elif case == "two_cities":
        lines[3] = lines[3].replace("PIT", "MIA")
    path = _write(tmp_path, "\n".join(lines) + "\n")
    problem = {"missing_column": "CITY_NAME", "duplicate": "duplicate rows", "no_agent": "AGENT",
               "two_agents": "AGENT", "nan": "missing values", "truncated": "Expected 6 columns",
               "steps": "35 distinct timestamps", "empty": "no rows", "bad_number": "4.5x",
               "two_cities": "CITY_NAME is not constant"}[case]
    with pytest.raises(ScenarioError, match=f"{re.escape(str(path))}: .*{problem}"):
        av1.read_av1_csv(path)


# ----------------------------------------------------------------------------------------------
# AV1 vector map
# ----------------------------------------------------------------------------------------------
@pytest.fixture()
def fixture_map_dir(tmp_path: Path) -> Path:
    out = tmp_path / "map_files"
    shutil.copytree(FIXTURES / "av1_map", out)
    table = np.array([[-1.9, 1.9, 21.9, 5.7], [-1.9, -1.9, 21.9, 1.9], [18.1, -6.9, 26.9, 1.9]])
    np.save(out / "PIT_10314_halluc_bbox_table.npy", table)
    return out


def test_fixture_map_parses_to_formats_table(fixture_map_dir: Path) -> None:
    city = av1.Av1CityMap(fixture_map_dir, "PIT")
    assert city.city_id == 10314
    lanes = {lane.lane_id: lane for lane in city.lanes.to_lanes()}
    expected = {  # lane: tc, turn_left, turn_right, inter, l_nb, r_nb, pre, suc, centerline
        2001: (0, 0, 0, 0, None, 2002, [], [], [[0, 3.8], [10, 3.8], [20, 3.8]]),
        2002: (0, 0, 0, 0, 2001, None, [], [2003], [[0, 0], [10, 0], [20, 0]]),
        2003: (1, 0, 1, 1, None, None, [2002], [], [[20, 0], [23, -1], [25, -5]]),
    }
    assert sorted(lanes) == sorted(expected)
    for lane_id, (tc, tl, tr, inter, lnb, rnb, pre, suc, cl) in expected.items():
        lane = lanes[lane_id]
        assert lane.attributes == {"turn_left": tl, "turn_right": tr, "is_intersection": inter,
                                   "has_traffic_control": tc}
        assert (lane.left_neighbor, lane.right_neighbor) == (lnb, rnb)
        assert (lane.predecessors, lane.successors) == (pre, suc)
        np.testing.assert_array_equal(lane.centerline, np.array(cl, dtype=float))


@pytest.mark.parametrize("with_table", [True, False])
def test_fixture_bbox_queries(fixture_map_dir: Path, with_table: bool) -> None:
    if not with_table:
        (fixture_map_dir / "PIT_10314_halluc_bbox_table.npy").unlink()
    city = av1.Av1CityMap(fixture_map_dir, "PIT")
    for (x, y, r), want in [((5, 1.9, 5), [2001, 2002]), ((24, -4, 1), [2003]), ((100, 100, 5), [])]:
        rows = city.lanes_in_box(x - r, y - r, x + r, y + r)
        assert city.lanes.lane_ids[rows].tolist() == want


def test_load_city_map_is_cached(fixture_map_dir: Path) -> None:
    a = av1.load_city_map(fixture_map_dir, "PIT")
    b = av1.load_city_map(str(fixture_map_dir) + "/.", "PIT")
    assert a is b
    with pytest.raises(ScenarioError, match=f"{fixture_map_dir}.*MIA"):
        av1.load_city_map(fixture_map_dir, "MIA")


@pytest.mark.slow
@pytest.mark.parametrize("city,lanes,points,succ,left", [("MIA", 12574, 125007, 14238, 3397),
                                                         ("PIT", 4952, 49245, 5829, 1188)])
def test_real_city_maps(av1_root: Path, city: str, lanes: int, points: int, succ: int,
                        left: int) -> None:
    """Counts from map_files/README.md; bbox table rows = centerline box +- 1 m (README). (How fast
    a city parses is the bench's to say: bench/data.py.)"""
    city_map = av1.Av1CityMap(av1_root / "map_files", city)
    lm = city_map.lanes
    assert (lm.num_lanes, lm.points.shape[0], lm.suc.shape[1], int((lm.left >= 0).sum())) == (
        lanes, points, succ, left)
    assert lm.pre.shape[1] == succ  # predecessor is the inverse of successor
    box = lm.bbox
    np.testing.assert_allclose(city_map.bbox, box + np.array([-1, -1, 1, 1]), atol=1e-5)
    index = json.loads((av1_root / "map_files" / f"{city}_{city_map.city_id}_tableidx_to_laneid_map.json")
                       .read_text())
    assert lm.lane_ids[:5].tolist() == [index[str(i)] for i in range(5)]
    q = (box[100, 0] - 30, box[100, 1] - 30, box[100, 0] + 30, box[100, 1] + 30)
    b = city_map.bbox
    brute = [r for r in range(lm.num_lanes)
             if b[r, 0] <= q[2] and b[r, 2] >= q[0] and b[r, 1] <= q[3] and b[r, 3] >= q[1]]
    assert city_map.lanes_in_box(*q).tolist() == brute and 100 in brute


XML_HEAD = '<?xml version="1.0" encoding="utf-8"?>\n<ArgoverseVectorMap>\n'
NODES = '<node id="0" x="0.0" y="0.0" />\n<node id="1" x="10.0" y="0.0" />\n'


def _way(refs: str = '<nd ref="0" /><nd ref="1" />', extra: str = "", tc: str = "False") -> str:
    return (f'<way lane_id="7"><tag k="has_traffic_control" v="{tc}" />'
            '<tag k="turn_direction" v="NONE" /><tag k="is_intersection" v="False" />'
            '<tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" />'
            f'{refs}{extra}</way>\n')


@pytest.mark.parametrize("case,body,problem", [
    ("truncated", NODES + _way()[:40], "malformed XML"),
    ("unknown_successor", NODES + _way(extra='<tag k="successor" v="99" />'), "successor.*99"),
    ("one_point", NODES + _way(refs='<nd ref="0" />'), "fewer than 2 points"),
    ("node_after_way", '<node id="0" x="0.0" y="0.0" />\n' + _way() + '<node id="1" x="1" y="0" />\n',
     "defined after"),
    ("bad_bool", NODES + _way(tc="true"), "True or False"),
    ("unknown_node", NODES + _way(refs='<nd ref="0" /><nd ref="5" />'), "node reference"),
    ("unknown_item", NODES + "<relation />\n" + _way(), "unknown XML item"),
])
def test_bad_vector_map(tmp_path: Path, case: str, body: str, problem: str) -> None:
    path = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    path.write_text(XML_HEAD + body + ("" if case == "truncated" else "</ArgoverseVectorMap>\n"))
    with pytest.raises(ScenarioError, match=f"{re.escape(str(path))}: .*{problem}"):
        av1.parse_vector_map(path)
    good = tmp_path / "good.xml"
    good.write_text(XML_HEAD + NODES + _way() + "</ArgoverseVectorMap>\n")
    assert av1.parse_vector_map(good).num_lanes == 1


# ----------------------------------------------------------------------------------------------
# AV2 scenario parquet
# ----------------------------------------------------------------------------------------------
def test_av2_scenarios_match_raw_rows(av2_root: Path) -> None:
    dirs = av2_dirs(av2_root)
    assert len(dirs) == 23
    for folder in dirs:
        path = next(folder.glob("scenario_*.parquet"))
        tracks = av2.read_av2_scenario(path)
        raw = pq.read_table(path).to_pandas()
        ids = sorted(raw.track_id.unique())
        assert tracks.track_ids == ids and tracks.scenario_id == raw.scenario_id[0]
        assert tracks.num_steps == (50 if folder.parent.name == "test" else 110)
        ti = np.array([ids.index(t) for t in raw.track_id])
        np.testing.assert_array_equal(tracks.positions[ti, raw.timestep],
                                      raw[["position_x", "position_y"]].to_numpy())
        np.testing.assert_array_equal(tracks.headings[ti, raw.timestep], raw.heading.to_numpy())
        assert tracks.valid.sum() == len(raw)
        assert tracks.track_ids[tracks.focal_index] == raw.focal_track_id[0]
        cat = raw.groupby("track_id").object_category.first()
        assert tracks.scored.tolist() == [bool(cat[t] >= 2) for t in ids]
        typ = raw.groupby("track_id").object_type.first()
        assert tracks.types == [typ[t] for t in ids]


def test_av2_official_sample_facts(av2_root: Path) -> None:
    """FORMATS.md §B7 numbers for the av2-api test scenario."""
    sid = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    tracks = av2.read_av2_scenario(av2_root / "train" / sid / f"scenario_{sid}.parquet")
    assert (len(tracks.track_ids), tracks.city, tracks.num_steps) == (58, "austin", 110)
    assert tracks.track_ids[tracks.focal_index] == "138951"
    assert sorted(np.array(tracks.track_ids)[tracks.scored]) == ["138951", "139344"]
    np.testing.assert_allclose(tracks.positions[tracks.focal_index, 49], [-421.92, 1445.48], atol=0.01)
    assert int(tracks.valid[:, 49].sum()) == 25
    lanes, dropped = av2.read_av2_map(av2_root / "train" / sid / f"log_map_archive_{sid}.json")
    assert lanes.num_lanes == 71 and dropped == 17  # 8 successor + 9 predecessor refs outside
    assert lanes.suc.shape[1] == 87 - 8
    feats = lanes.feature_names
    assert int(lanes.attributes[:, feats.index("lane_type_BIKE")].sum()) == 37
    assert int(lanes.attributes[:, feats.index("is_intersection")].sum()) == 32
    assert int(lanes.attributes[:, feats.index("left_mark_DASHED_YELLOW")].sum()) == 20
    assert int(lanes.attributes[:, feats.index("right_mark_SOLID_WHITE")].sum()) == 11
    assert int((lanes.left >= 0).sum()) == 35 and int((lanes.right >= 0).sum()) == 7


def _reference_interp_arc(t: int, pts: np.ndarray) -> np.ndarray:
    """interp_arc written straight from FORMATS.md §B4 (np.digitize, one polyline)."""
    chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(chord)]) / chord.sum()
    s = np.linspace(0, 1, t)
    bins = np.digitize(s, cum).clip(1, len(pts) - 1)
    bins[0], bins[-1] = 1, len(pts) - 1
    a, b = cum[bins - 1], cum[bins]
    w = ((s - a) / (b - a))[:, None]
    return pts[bins - 1] + w * (pts[bins] - pts[bins - 1])


def _dedup(pts: np.ndarray) -> np.ndarray:
    keep = np.concatenate([[True], np.any(pts[1:] != pts[:-1], axis=1)])
    return pts[keep]


@pytest.mark.slow
def test_av2_centerlines_match_reference_and_stored(av2_root: Path) -> None:
    checked = 0
    for folder in av2_dirs(av2_root):
        path = next(folder.glob("log_map_archive_*.json"))
        lanes, _ = av2.read_av2_map(path)
        segs = list(json.loads(path.read_text())["lane_segments"].values())
        assert lanes.lane_ids.tolist() == [s["id"] for s in segs]
        for r, seg in enumerate(segs):
            left = _dedup(np.array([[p["x"], p["y"], p["z"]] for p in seg["left_lane_boundary"]]))
            right = _dedup(np.array([[p["x"], p["y"], p["z"]] for p in seg["right_lane_boundary"]]))
            if len(left) == 1 or len(right) == 1:
                pivot, other = (left, right) if len(left) == 1 else (right, left)
                want = 0.5 * (pivot[:, :2] + other[:, :2])
            else:
                want = 0.5 * (_reference_interp_arc(10, left) + _reference_interp_arc(10, right))[:, :2]
            np.testing.assert_allclose(lanes.centerline(r), want, atol=0.01, rtol=0)
            # the stored centerline = boundaries resampled in 2-D to its own point count (§B4)
            stored = np.array([[p["x"], p["y"]] for p in seg["centerline"]])
            mine = [av2.interp_arc(len(stored), b[:, :2], np.array([0, len(b)]))[0]
                    for b in (_dedup(left[:, :2]), _dedup(right[:, :2]))]
            np.testing.assert_allclose(0.5 * (mine[0] + mine[1]), stored, atol=0.015, rtol=0)
            checked += 1
    assert checked > 1000


def test_av2_degenerate_boundary() -> None:
    left = np.array([[0.0, 2.0, 0.0]])
    right = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 0.0, 0.0], [8.0, 0.0, 0.0]])
    pts, off = av2.compute_centerlines(left, np.array([0, 1]), right, np.array([0, 4]))
    np.testing.assert_allclose(pts, [[0, 1], [2, 1], [4, 1]])  # duplicate dropped first
    assert off.tolist() == [0, 3]


def _copy_av2(av2_root: Path, tmp_path: Path) -> tuple[Path, Path]:
    sid = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    folder = tmp_path / sid
    shutil.copytree(av2_root / "train" / sid, folder)
    return folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


@pytest.mark.parametrize("case", ["missing_column", "duplicate", "nan", "truncated", "focal"])
def test_av2_bad_parquet(av2_root: Path, tmp_path: Path, case: str) -> None:
    path, _ = _copy_av2(av2_root, tmp_path)
    table = pq.read_table(path)
    if case == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        if case == "missing_column":
            table = table.drop_columns(["heading"])
        elif case == "duplicate":
            table = pa.concat_tables([table, table.slice(0, 1)])
        elif case == "nan":
            x = table.column("position_x").to_numpy().copy()
            x[3] = np.nan
            table = table.set_column(table.schema.get_field_index("position_x"), "position_x",
                                     pa.array(x))
        elif case == "focal":
            table = table.filter(pa.compute.not_equal(table.column("track_id"), "138951"))
        pq.write_table(table, path)
    problem = {"missing_column": "heading", "duplicate": "duplicate rows", "nan": "NaN",
               "truncated": "malformed parquet", "focal": "focal track"}[case]
    with pytest.raises(ScenarioError, match=f"{re.escape(str(path))}: .*{problem}"):
        av2.read_av2_scenario(path)


@pytest.mark.parametrize("case", ["truncated", "lane_type", "mark", "one_point", "no_lanes_key"])
def test_av2_bad_map(av2_root: Path, tmp_path: Path, case: str) -> None:
    _, path = _copy_av2(av2_root, tmp_path)
    text = path.read_text()
    data = json.loads(text)
    first = next(iter(data["lane_segments"].values()))
    if case == "truncated":
        path.write_text(text[: len(text) // 2])
    else:
        if case == "lane_type":
            first["lane_type"] = "TRAIN"
        elif case == "mark":
            first["left_lane_mark_type"] = "PURPLE"
        elif case == "one_point":
            first["left_lane_boundary"] = first["left_lane_boundary"][:1]
            first["right_lane_boundary"] = first["right_lane_boundary"][:1]
        elif case == "no_lanes_key":
            del data["lane_segments"]
        path.write_text(json.dumps(data))
    problem = {"truncated": "malformed map JSON", "lane_type": "TRAIN", "mark": "PURPLE",
               "one_point": "one-point centerline", "no_lanes_key": "lane_segments"}[case]
    with pytest.raises(ScenarioError, match=f"{re.escape(str(path))}: .*{problem}"):
        av2.read_av2_map(path)


def test_missing_city_map_names_folder_and_city(fixture_map_dir: Path) -> None:
    # the fixture folder holds PIT only
    with pytest.raises(ScenarioError, match=f"{re.escape(str(fixture_map_dir))}: .*'MIA'"):
        av1.load_city_map(fixture_map_dir, "MIA")
