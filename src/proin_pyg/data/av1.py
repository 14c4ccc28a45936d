"""Argoverse 1: readers of the forecasting CSVs and the vector-map XML (FORMATS.md §A1, §A2) and
the AV1 scene builder (:func:`build_av1_scene`: CSV + city map -> ScenarioGraph).

No dependency on the ``argoverse`` package. City maps are parsed once per process
(:func:`load_city_map`) and queried per scenario with :meth:`Av1CityMap.lanes_in_box`.
"""
from __future__ import annotations

import functools
import json
import os
import re
import xml.parsers.expat
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from .errors import MapError, ScenarioError, check_complete, check_float32_range
from .scene_builder import ScenarioGraph, build_scene
from .types import LaneMap, Tracks, index_tracks

AGENT_TYPES = ["AV", "AGENT", "OTHERS"]
LANE_FEATURES = ["turn_left", "turn_right", "is_intersection", "has_traffic_control"]
NUM_FUTURE = 30

_CSV_COLUMNS = ["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME"]
_CSV_READ = pacsv.ReadOptions(use_threads=False, block_size=1 << 22)
_DICT = pa.dictionary(pa.int32(), pa.string())
_CSV_CONVERT = pacsv.ConvertOptions(
    column_types={"TIMESTAMP": pa.float64(), "TRACK_ID": _DICT, "OBJECT_TYPE": _DICT,
                  "X": pa.float64(), "Y": pa.float64(), "CITY_NAME": _DICT},
    include_columns=_CSV_COLUMNS, strings_can_be_null=False, quoted_strings_can_be_null=False,
)


# ----------------------------------------------------------------------------------------------
# Forecasting CSV
# ----------------------------------------------------------------------------------------------
def _read_csv_table(path: str) -> pa.Table:
    try:
        table = pacsv.read_csv(path, read_options=_CSV_READ, convert_options=_CSV_CONVERT)
    except FileNotFoundError:
        raise ScenarioError(path, "file not found") from None
    except (pa.ArrowInvalid, pa.ArrowKeyError, KeyError, ValueError, OSError) as exc:
        raise ScenarioError(path, f"malformed CSV ({exc})") from None
    check_complete(path, table, _CSV_COLUMNS)
    return table


def _dictionary_codes(column: pa.ChunkedArray) -> tuple[list[str], np.ndarray]:
    """(dictionary values, int codes [n]) of a dictionary-typed CSV column."""
    array = column.combine_chunks() if column.num_chunks == 1 else (
        column.cast(pa.string()).combine_chunks().dictionary_encode())
    return array.dictionary.to_pylist(), array.indices.to_numpy()


#: Bounds of a 10 Hz file's intervals between distinct timestamps (s). The real files are not on
#: an exact grid: over the 3,317 CSVs of argoverse1-3k and the shared samples, the median interval
#: of a file lies in 0.098-0.291 s and the longest interval is 0.534 s (a file may hold an extra
#: frame 0.01 s after another, then a 0.19 s gap); the bounds leave room around those.
MEDIAN_STEP_S = (0.05, 0.5)
MAX_STEP_S = 1.5


def check_10hz(path: str, times: np.ndarray) -> None:
    """Raise :class:`ScenarioError` when the sorted distinct ``times`` [S] (s) are not a 10 Hz
    sequence: a median interval outside :data:`MEDIAN_STEP_S` (e.g. samples 1 s apart) or an
    interval above :data:`MAX_STEP_S` (e.g. two recordings joined); history and future would
    then be split at the wrong time."""
    if times.size < 2:
        return
    steps = np.diff(times)
    median, longest = float(np.median(steps)), float(steps.max())
    lo, hi = MEDIAN_STEP_S
    if not lo <= median <= hi:
        raise ScenarioError(path, f"TIMESTAMPs are not at 10 Hz: median interval {median:.3g} s "
                                  f"between the {times.size} distinct timestamps (expected about 0.1 s)")
    if longest > MAX_STEP_S:
        at = int(steps.argmax())
        raise ScenarioError(path, f"TIMESTAMPs are not at 10 Hz: {longest:.3g} s between steps "
                                  f"{at} and {at + 1} (at most {MAX_STEP_S} s expected)")


def read_av1_csv(path: str | os.PathLike[str], num_hist: int = 20,
                 num_future: int = NUM_FUTURE) -> Tracks:
    """Read one AV1 forecasting CSV (§A1) onto the step grid.

    The step index is the rank of each row's TIMESTAMP among the file's sorted unique timestamps;
    tracks come in sorted id order; the focal track is the single ``AGENT`` (also the only scored
    one). A file has ``num_hist`` (test_obs) or ``num_hist + num_future`` distinct timestamps,
    about 0.1 s apart (:func:`check_10hz`).

    Returns:
        Tracks with positions float64 [N, S, 2] (NaN where unobserved), valid bool [N, S].
    """
    path = os.fspath(path)
    table = _read_csv_table(path)
    ts = table.column("TIMESTAMP").to_numpy()
    xy = np.stack([table.column("X").to_numpy(), table.column("Y").to_numpy()], axis=1)
    if not (np.isfinite(ts).all() and np.isfinite(xy).all()):
        raise ScenarioError(path, "NaN or infinite TIMESTAMP/X/Y values")
    check_float32_range(path, xy, "X/Y values")
    order = np.argsort(ts, kind="stable")
    new_step = np.ones(ts.shape[0], dtype=np.int64)
    new_step[0] = 0
    new_step[1:] = ts[order[1:]] != ts[order[:-1]]
    step = np.empty(ts.shape[0], dtype=np.int64)
    step[order] = np.cumsum(new_step)  # rank among the sorted unique timestamps
    num_steps = int(step.max()) + 1
    if num_steps not in (num_hist, num_hist + num_future):
        raise ScenarioError(path, f"{num_steps} distinct timestamps, expected {num_hist} (test) "
                                  f"or {num_hist + num_future}")
    check_10hz(path, np.unique(ts))

    id_names, id_codes = _dictionary_codes(table.column("TRACK_ID"))
    track_ids, track = index_tracks(path, id_names, id_codes, step, num_steps, "TRACK_ID and TIMESTAMP")
    num_tracks = len(track_ids)
    cell = track * num_steps + step

    type_names, codes = _dictionary_codes(table.column("OBJECT_TYPE"))
    track_code = np.empty(num_tracks, dtype=codes.dtype)
    track_code[track] = codes
    if not (track_code[track] == codes).all():
        raise ScenarioError(path, "a track changes OBJECT_TYPE")
    types = [type_names[c] for c in track_code.tolist()]
    if types.count("AGENT") != 1:
        raise ScenarioError(path, f"expected exactly one AGENT track, found {types.count('AGENT')}")
    focal = types.index("AGENT")

    cities, city_codes = _dictionary_codes(table.column("CITY_NAME"))
    if len(set(cities)) != 1 or not (city_codes == city_codes[0]).all():
        raise ScenarioError(path, f"CITY_NAME is not constant: {sorted(set(cities))}")
    city = cities[int(city_codes[0])]

    positions = np.full((num_tracks * num_steps, 2), np.nan)
    positions[cell] = xy
    valid = np.zeros(num_tracks * num_steps, dtype=bool)
    valid[cell] = True
    scored = np.zeros(num_tracks, dtype=bool)
    scored[focal] = True
    return Tracks(
        scenario_id=Path(path).stem, city=city, track_ids=track_ids,
        positions=positions.reshape(num_tracks, num_steps, 2),
        valid=valid.reshape(num_tracks, num_steps), types=types, focal_index=focal,
        scored=scored, num_hist=num_hist, headings=None, source=path,
    )


# ----------------------------------------------------------------------------------------------
# Vector map XML
# ----------------------------------------------------------------------------------------------
_BOOL = {"True": 1.0, "False": 0.0}
_TURNS = ("NONE", "LEFT", "RIGHT")
_UNIQUE_KEYS = ("has_traffic_control", "turn_direction", "is_intersection",
                "l_neighbor_id", "r_neighbor_id")


class _XmlCollector:
    """Collects raw strings from one expat pass over a vector map (§A2.2 rules).

    After :meth:`parse`: ``node_ids/node_x/node_y`` (document order), ``refs`` (all ways' nd refs
    concatenated), per way ``lane_ids``, ``ref_start``, ``nodes_seen`` (nodes met before the way),
    ``tags`` (unique key -> value), ``pre``/``suc`` (int lists).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.node_ids: list[str] = []
        self.node_x: list[str] = []
        self.node_y: list[str] = []
        self.refs: list[str] = []
        self.lane_ids: list[int] = []
        self.ref_start: list[int] = []
        self.nodes_seen: list[int] = []
        self.tags: list[dict[str, str]] = []
        self.pre: list[list[int]] = []
        self.suc: list[list[int]] = []
        self._depth = 0

    def _fail(self, problem: str) -> None:
        raise ScenarioError(self.path, problem)

    def _start(self, name: str, attrs: list[str]) -> None:
        depth = self._depth
        self._depth = depth + 1
        if depth == 2:  # a way child: told apart by its first attribute's name
            if attrs and attrs[0] == "k":
                if len(attrs) < 4 or attrs[2] != "v":
                    self._fail(f"way {self.lane_ids[-1]}: tag without v")
                key, value = attrs[1], attrs[3]
                if key == "successor":
                    self.suc[-1].append(int(value))
                elif key == "predecessor":
                    self.pre[-1].append(int(value))
                else:
                    self.tags[-1][key] = value
            elif attrs and attrs[0] == "ref":
                self.refs.append(attrs[1])
            else:
                self._fail(f"way {self.lane_ids[-1]}: child <{name}> is neither a tag nor an nd ref")
        elif depth == 1:
            if name == "node":
                a = dict(zip(attrs[::2], attrs[1::2])) if attrs[:6:2] != ["id", "x", "y"] else None
                if a is None:
                    self.node_ids.append(attrs[1])
                    self.node_x.append(attrs[3])
                    self.node_y.append(attrs[5])
                elif {"id", "x", "y"} <= a.keys():
                    self.node_ids.append(a["id"])
                    self.node_x.append(a["x"])
                    self.node_y.append(a["y"])
                else:
                    self._fail("node without id/x/y")
            elif name == "way":
                if attrs[:1] != ["lane_id"]:
                    self._fail("way without lane_id")
                self.lane_ids.append(int(attrs[1]))
                self.ref_start.append(len(self.refs))
                self.nodes_seen.append(len(self.node_ids))
                self.tags.append({})
                self.pre.append([])
                self.suc.append([])
            else:
                self._fail(f"unknown XML item <{name}>")
        elif depth > 2:
            self._fail(f"unexpected nesting at <{name}>")

    def _end(self, name: str) -> None:
        self._depth -= 1

    def parse(self) -> "_XmlCollector":
        parser = xml.parsers.expat.ParserCreate()
        parser.ordered_attributes = True
        parser.StartElementHandler = self._start
        parser.EndElementHandler = self._end
        try:
            with open(self.path, "rb") as fh:
                parser.ParseFile(fh)
        except xml.parsers.expat.ExpatError as exc:
            raise ScenarioError(self.path, f"malformed XML ({exc})") from None
        except ValueError as exc:  # int() of a bad id
            if isinstance(exc, ScenarioError):
                raise
            raise ScenarioError(self.path, f"bad integer in XML ({exc})") from None
        self.ref_start.append(len(self.refs))
        return self


def _way_tags(path: str, lane_id: int, tags: dict[str, str]) -> tuple[list[float], str, str]:
    """Validate the unique tags of one way: ([turn_left, turn_right, inter, tc], l_nb, r_nb)."""
    for key in _UNIQUE_KEYS:
        if key not in tags:
            raise ScenarioError(path, f"lane {lane_id}: missing tag {key}")
    tc, inter, turn = tags["has_traffic_control"], tags["is_intersection"], tags["turn_direction"]
    if tc not in _BOOL or inter not in _BOOL:
        raise ScenarioError(path, f"lane {lane_id}: has_traffic_control/is_intersection must be "
                                  f"True or False, got {tc!r}/{inter!r}")
    if turn not in _TURNS:
        raise ScenarioError(path, f"lane {lane_id}: unknown turn_direction {turn!r}")
    attrs = [float(turn == "LEFT"), float(turn == "RIGHT"), _BOOL[inter], _BOOL[tc]]
    return attrs, tags["l_neighbor_id"], tags["r_neighbor_id"]


def _rows_of(path: str, sorted_ids: np.ndarray, order: np.ndarray, ids: np.ndarray,
             what: str) -> np.ndarray:
    """Rows of ``ids`` given the argsort ``order`` of the table ids; unknown ids raise."""
    if ids.size == 0:
        return np.zeros(0, dtype=np.int64)
    if sorted_ids.size == 0:
        raise ScenarioError(path, f"unknown {what} reference(s): {ids[:5].tolist()}")
    pos = np.searchsorted(sorted_ids, ids).clip(0, sorted_ids.size - 1)
    bad = sorted_ids[pos] != ids
    if bad.any():
        raise ScenarioError(path, f"unknown {what} reference(s): {ids[bad][:5].tolist()}")
    return order[pos]


def _neighbour_rows(path: str, values: list[str], sorted_ids: np.ndarray, order: np.ndarray,
                    side: str) -> np.ndarray:
    """int64 [M] rows of the l/r neighbour tag values (``None`` -> -1)."""
    rows = np.full(len(values), -1, dtype=np.int64)
    has = np.array([v != "None" for v in values], dtype=bool)
    try:
        ids = np.array([int(v) for v in values if v != "None"], dtype=np.int64)
    except ValueError:
        raise ScenarioError(path, f"{side}_neighbor_id must be None or an integer") from None
    rows[has] = _rows_of(path, sorted_ids, order, ids, f"{side} neighbour lane")
    return rows


def parse_vector_map(path: str | os.PathLike[str]) -> LaneMap:
    """Parse ``pruned_argoverse_{C}_{ID}_vector_map.xml`` exactly per §A2.2.

    Missing predecessor/successor lists become empty; every referenced lane and node must exist;
    every lane needs >= 2 centerline points. Heights, if present, are dropped (2-D centerlines).

    Returns:
        LaneMap with rows in way order and attributes ``LANE_FEATURES`` (float32 [M, 4]).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ScenarioError(path, "vector map file not found")
    raw = _XmlCollector(path).parse()
    try:
        node_ids = np.array(raw.node_ids, dtype=np.int64)
        node_xy = np.stack([np.array(raw.node_x, dtype=np.float64),
                            np.array(raw.node_y, dtype=np.float64)], axis=1)
        refs = np.array(raw.refs, dtype=np.int64)
    except ValueError as exc:
        raise ScenarioError(path, f"bad node id/coordinate or nd ref ({exc})") from None
    if not np.isfinite(node_xy).all():
        raise ScenarioError(path, "NaN or infinite node coordinates")
    check_float32_range(path, node_xy, "node coordinates")
    node_order = np.argsort(node_ids, kind="stable")
    sorted_nodes = node_ids[node_order]
    if np.any(sorted_nodes[1:] == sorted_nodes[:-1]):
        raise ScenarioError(path, "duplicate node ids")
    ref_rows = _rows_of(path, sorted_nodes, node_order, refs, "node")

    lane_ids = np.array(raw.lane_ids, dtype=np.int64)
    offsets = np.array(raw.ref_start, dtype=np.int64)
    counts = np.diff(offsets)
    if np.any(counts < 2):
        raise ScenarioError(path, f"lane(s) with fewer than 2 points: "
                                  f"{lane_ids[counts < 2][:5].tolist()}")
    if np.any(ref_rows >= np.repeat(np.array(raw.nodes_seen, dtype=np.int64), counts)):
        raise ScenarioError(path, "a way references a node defined after it")
    lane_order = np.argsort(lane_ids, kind="stable")
    sorted_lanes = lane_ids[lane_order]
    if np.any(sorted_lanes[1:] == sorted_lanes[:-1]):
        raise ScenarioError(path, "duplicate lane ids")

    attrs, lefts, rights = [], [], []
    for lane_id, tags in zip(raw.lane_ids, raw.tags):
        a, left, right = _way_tags(path, lane_id, tags)
        attrs.append(a)
        lefts.append(left)
        rights.append(right)

    def relation(lists: list[list[int]], what: str) -> np.ndarray:
        src = np.repeat(np.arange(len(lists), dtype=np.int64), [len(x) for x in lists])
        dst_ids = np.array([i for x in lists for i in x], dtype=np.int64)
        return np.stack([src, _rows_of(path, sorted_lanes, lane_order, dst_ids, what)])

    return LaneMap(
        lane_ids=lane_ids, points=node_xy[ref_rows], offsets=offsets,
        attributes=np.array(attrs, dtype=np.float32).reshape(-1, len(LANE_FEATURES)),
        feature_names=list(LANE_FEATURES),
        suc=relation(raw.suc, "successor lane"), pre=relation(raw.pre, "predecessor lane"),
        left=_neighbour_rows(path, lefts, sorted_lanes, lane_order, "l"),
        right=_neighbour_rows(path, rights, sorted_lanes, lane_order, "r"),
        source=path,
    )


_MAP_NAME = re.compile(r"pruned_argoverse_(.+)_(\d+)_vector_map\.xml")


def map_file_city(name: str) -> str | None:
    """The city of a ``pruned_argoverse_<city>_<id>_vector_map.xml`` file name (None otherwise)."""
    m = _MAP_NAME.fullmatch(name)
    return m[1] if m else None


class Av1CityMap:
    """One AV1 city's lanes with a vectorised bbox index.

    Attributes:
        city: ``MIA`` or ``PIT``; city_id: e.g. 10316.
        lanes: LaneMap of the whole city (rows in XML way order).
        bbox: float64 [M, 4] search boxes (halluc bbox table when present, else centerline boxes).
    """

    def __init__(self, map_dir: str | os.PathLike[str], city: str) -> None:
        map_dir = os.fspath(map_dir)
        # exact match of the city part (a CITY_NAME like "P*" or "[MP]IT" selects nothing)
        matches = sorted(p for p in Path(map_dir).glob("pruned_argoverse_*_vector_map.xml")
                         if (m := _MAP_NAME.fullmatch(p.name)) and m[1] == city)
        if len(matches) != 1:
            raise ScenarioError(map_dir, f"expected one vector map for city {city!r}, "
                                         f"found {len(matches)}")
        self.city = city
        self.city_id = int(_MAP_NAME.fullmatch(matches[0].name)[2])
        self.path = str(matches[0])
        self.lanes = parse_vector_map(self.path)
        self._row_order = np.argsort(self.lanes.lane_ids, kind="stable")
        self.bbox = self._load_bbox(Path(map_dir))

    def _load_bbox(self, map_dir: Path) -> np.ndarray:
        prefix = f"{self.city}_{self.city_id}_"
        table_path = map_dir / f"{prefix}halluc_bbox_table.npy"
        index_path = map_dir / f"{prefix}tableidx_to_laneid_map.json"
        if not (table_path.is_file() and index_path.is_file()):
            return self.lanes.bbox
        try:
            table = np.load(table_path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise ScenarioError(table_path, f"unreadable .npy bbox table ({exc})") from None
        try:
            with open(index_path, "rb") as fh:
                index = json.load(fh)
        except (OSError, ValueError) as exc:
            raise ScenarioError(index_path, f"malformed JSON ({exc})") from None
        m = self.lanes.num_lanes
        if not isinstance(index, dict) or len(index) != m:
            raise ScenarioError(index_path, f"expected an object of {m} table index -> lane id "
                                            f"entries, got {type(index).__name__} of {len(index)}")
        if table.shape != (m, 4) or not np.issubdtype(table.dtype, np.number):
            raise ScenarioError(table_path, f"bbox table {table.dtype} {table.shape} does not match "
                                            f"{m} lanes x 4")
        table = table.astype(np.float64)
        if not np.isfinite(table).all():
            raise ScenarioError(table_path, "NaN or infinite bbox values")
        try:
            ids = np.array([index[str(i)] for i in range(m)], dtype=np.int64)
        except KeyError as exc:
            raise ScenarioError(index_path, f"missing table index {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ScenarioError(index_path, f"lane ids must be integers ({exc})") from None
        rows = self.rows_of(ids, index_path)
        if np.unique(rows).shape[0] != m:
            raise ScenarioError(index_path, "table index repeats lane ids")
        bbox = np.empty((m, 4), dtype=np.float64)
        bbox[rows] = table
        return bbox

    def rows_of(self, lane_ids: np.ndarray, source: str | os.PathLike[str] = "") -> np.ndarray:
        """int64 rows of the given lane ids (unknown ids raise ScenarioError)."""
        ids = np.asarray(lane_ids, dtype=np.int64)
        order = self._row_order
        return _rows_of(os.fspath(source) or self.path, self.lanes.lane_ids[order], order, ids, "lane")

    def lanes_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
        """int64 [m] ascending rows whose search box overlaps the closed query box."""
        b = self.bbox
        hit = (b[:, 0] <= xmax) & (b[:, 2] >= xmin) & (b[:, 1] <= ymax) & (b[:, 3] >= ymin)
        return np.flatnonzero(hit)

    def subset(self, rows: np.ndarray) -> LaneMap:
        """LaneMap of the lanes ``rows`` (relations to other lanes dropped)."""
        return self.lanes.subset(rows)


def city_map_stamp(map_dir: str | os.PathLike[str], city: str) -> tuple[tuple[str, int, int], ...]:
    """(name, size, mtime_ns) of the map files of ``city`` in ``map_dir``: changes when one does."""
    prefixes = (f"pruned_argoverse_{city}_", f"{city}_")
    try:
        with os.scandir(map_dir) as entries:
            found = [(e.name, e.stat()) for e in entries if e.name.startswith(prefixes)]
    except OSError:
        return ()
    return tuple(sorted((name, st.st_size, st.st_mtime_ns) for name, st in found))


@functools.lru_cache(maxsize=8)
def _cached_city_map(map_dir: str, city: str, stamp: tuple) -> Av1CityMap | MapError:
    """The parsed map, or the error its files gave (kept, so a broken map is parsed only once)."""
    try:
        return Av1CityMap(map_dir, city)
    except ScenarioError as exc:
        return exc if isinstance(exc, MapError) else MapError(exc.path, exc.problem)


def load_city_map(map_dir: str | os.PathLike[str], city: str) -> Av1CityMap:
    """The city map of ``map_dir``, parsed once per process (cached on resolved path, city and
    :func:`city_map_stamp`, so a map file replaced while the process runs is parsed again).

    Raises:
        MapError: a missing or malformed map file (named in the message); the error is cached too,
            so every scenario of that city gets it without parsing the map again.
    """
    folder = str(Path(map_dir).resolve())
    found = _cached_city_map(folder, city, city_map_stamp(folder, city))
    if isinstance(found, MapError):
        raise MapError(found.path, found.problem)
    return found


# ----------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------
def build_av1_scene(csv_path: str | os.PathLike[str], map_dir: str | os.PathLike[str], *,
                    num_hist: int = 20, num_future: int = NUM_FUTURE, **kwargs) -> ScenarioGraph:
    """Read an AV1 CSV, look up its city map (cached per process) and build the scene
    (:func:`~proin_pyg.data.scene_builder.build_scene`; ``kwargs`` go to it: crop, dilations,
    limits, ...). ``agent.x`` [N, num_hist, 3], ``y`` [N, num_future, 2], ``lane.x`` [L, 8]."""
    tracks = read_av1_csv(csv_path, num_hist=num_hist, num_future=num_future)
    city_map = load_city_map(map_dir, tracks.city)
    kwargs.setdefault("lane_feature_names", list(LANE_FEATURES))
    kwargs.setdefault("agent_types", list(AGENT_TYPES))
    return build_scene(tracks, city_map, num_hist=num_hist, num_future=num_future, **kwargs)
