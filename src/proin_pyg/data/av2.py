"""Argoverse 2: readers of the scenario parquet and the local map JSON (FORMATS.md §B2-§B4) and
the AV2 scene builder (:func:`build_av2_scene`: scenario folder -> ScenarioGraph).

No dependency on the ``av2`` package.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import MapError, ScenarioError, check_complete, check_float32_range
from .scene_builder import ScenarioGraph, build_scene
from .types import LaneMap, Tracks, gather_ranges, index_tracks

log = logging.getLogger(__name__)

OBJECT_TYPES = ["vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
                "construction", "riderless_bicycle", "unknown"]
LANE_TYPES = ["VEHICLE", "BIKE", "BUS"]
MARK_TYPES = ["DASH_SOLID_YELLOW", "DASH_SOLID_WHITE", "DASHED_WHITE", "DASHED_YELLOW",
              "DOUBLE_SOLID_YELLOW", "DOUBLE_SOLID_WHITE", "DOUBLE_DASH_YELLOW", "DOUBLE_DASH_WHITE",
              "SOLID_YELLOW", "SOLID_WHITE", "SOLID_DASH_WHITE", "SOLID_DASH_YELLOW", "SOLID_BLUE",
              "NONE", "UNKNOWN"]
LANE_FEATURES = (["is_intersection"] + [f"lane_type_{t}" for t in LANE_TYPES]
                 + [f"left_mark_{m}" for m in MARK_TYPES] + [f"right_mark_{m}" for m in MARK_TYPES])
NUM_HIST = 50
CENTERLINE_POINTS = 10

_COLUMNS = ["track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
            "heading", "scenario_id", "num_timestamps", "focal_track_id", "city"]


# ----------------------------------------------------------------------------------------------
# Scenario parquet
# ----------------------------------------------------------------------------------------------
def _read_table(path: str) -> pa.Table:
    try:
        # pre_buffer=False: one small file is read faster without the coalesced read-ahead
        parquet = pq.ParquetFile(path, pre_buffer=False)
        names = parquet.schema_arrow.names
        missing = [c for c in _COLUMNS if c not in names]
        if missing:
            raise ScenarioError(path, f"missing columns {missing}")
        table = parquet.read(columns=_COLUMNS, use_threads=False)
    except FileNotFoundError:
        raise ScenarioError(path, "file not found") from None
    except (pa.ArrowException, OSError) as exc:
        raise ScenarioError(path, f"malformed parquet ({exc})") from None
    check_complete(path, table, _COLUMNS)
    return table


def _codes(column: pa.ChunkedArray) -> tuple[list, np.ndarray]:
    """(unique values, int codes [n]) of a column."""
    enc = column.combine_chunks().dictionary_encode()
    return enc.dictionary.to_pylist(), enc.indices.to_numpy()


def _numbers(path: str, table: pa.Table, name: str, integer: bool = False) -> np.ndarray:
    """A numeric column as int64 (``integer``; whole-valued floats accepted) or float64 [n]."""
    column = table.column(name)
    kind = column.type
    if pa.types.is_integer(kind) or pa.types.is_floating(kind):
        values = column.to_numpy()
    else:
        raise ScenarioError(path, f"column {name} has type {kind}, expected "
                                  f"{'integers' if integer else 'numbers'}")
    if not integer:
        return values.astype(np.float64, copy=False)
    if pa.types.is_floating(kind):
        if not (np.isfinite(values).all() and (values == np.round(values)).all()):
            raise ScenarioError(path, f"column {name} holds non-integer values")
    return values.astype(np.int64, copy=False)


def _constant(path: str, table: pa.Table, name: str) -> object:
    values = table.column(name).unique().to_pylist()
    if len(values) != 1:
        raise ScenarioError(path, f"column {name} is not constant: {values[:3]}")
    return values[0]


def read_av2_scenario(parquet_path: str | os.PathLike[str], num_hist: int = NUM_HIST) -> Tracks:
    """Read ``scenario_<id>.parquet`` onto the step grid (tracks in sorted id order).

    The grid has ``num_timestamps`` steps, or ``num_hist`` when no row lies beyond the history
    (the test split). Focal = ``focal_track_id``; scored = object_category >= 2.

    Returns:
        Tracks with positions float64 [N, S, 2], headings float64 [N, S] (NaN where unobserved).
    """
    path = os.fspath(parquet_path)
    table = _read_table(path)
    step = _numbers(path, table, "timestep", integer=True)
    try:
        total = int(_constant(path, table, "num_timestamps"))
    except (TypeError, ValueError):
        raise ScenarioError(path, "num_timestamps is not an integer") from None
    num_steps = num_hist if int(step.max()) < num_hist else total
    if step.min() < 0 or step.max() >= num_steps:
        raise ScenarioError(path, f"timestep outside [0, {num_steps})")
    xy = np.stack([_numbers(path, table, "position_x"), _numbers(path, table, "position_y")], 1)
    heading = _numbers(path, table, "heading")  # non-finite headings stay NaN (frame falls back)
    if not np.isfinite(xy).all():
        raise ScenarioError(path, "NaN or infinite position values")
    check_float32_range(path, xy, "position values")

    names, codes = _codes(table.column("track_id"))
    track_ids, track = index_tracks(path, names, codes, step, num_steps, "track_id and timestep")
    num_tracks = len(track_ids)
    cell = track * num_steps + step

    type_names, type_codes = _codes(table.column("object_type"))
    category = _numbers(path, table, "object_category", integer=True)
    per_track = np.empty((2, num_tracks), dtype=np.int64)
    per_track[0, track], per_track[1, track] = type_codes, category
    if not ((per_track[0, track] == type_codes).all() and (per_track[1, track] == category).all()):
        raise ScenarioError(path, "a track changes object_type or object_category")
    focal_id = str(_constant(path, table, "focal_track_id"))
    if focal_id not in track_ids:
        raise ScenarioError(path, f"focal track {focal_id!r} has no rows")

    scenario_id = str(_constant(path, table, "scenario_id"))
    stem = os.path.basename(path).removesuffix(".parquet")
    if stem.startswith("scenario_") and stem != f"scenario_{scenario_id}":
        raise ScenarioError(path, f"scenario_id {scenario_id!r} does not match the file name")

    positions = np.full((num_tracks * num_steps, 2), np.nan)
    positions[cell] = xy
    headings = np.full(num_tracks * num_steps, np.nan)
    headings[cell] = np.where(np.isfinite(heading), heading, np.nan)
    valid = np.zeros(num_tracks * num_steps, dtype=bool)
    valid[cell] = True
    return Tracks(
        scenario_id=scenario_id,
        city=str(_constant(path, table, "city")), track_ids=track_ids,
        positions=positions.reshape(num_tracks, num_steps, 2),
        valid=valid.reshape(num_tracks, num_steps),
        types=[type_names[c] for c in per_track[0].tolist()],
        focal_index=track_ids.index(focal_id), scored=per_track[1] >= 2, num_hist=num_hist,
        headings=headings.reshape(num_tracks, num_steps), source=path,
    )


# ----------------------------------------------------------------------------------------------
# Centerlines from boundaries (§B4), vectorised over many polylines
# ----------------------------------------------------------------------------------------------
def drop_consecutive_duplicates(points: np.ndarray, offsets: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Remove points equal to their predecessor within each polyline.

    Args:
        points: float64 [Q, D] concatenated polylines; offsets: int64 [K + 1].
    Returns:
        (points [Q', D], offsets [K + 1]).
    """
    keep = np.ones(points.shape[0], dtype=bool)
    keep[1:] = np.any(points[1:] != points[:-1], axis=1)
    keep[offsets[:-1][offsets[:-1] < points.shape[0]]] = True
    kept = np.concatenate([[0], np.cumsum(keep)])
    return points[keep], kept[offsets]


def interp_arc(num: int, points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Resample each polyline to ``num`` points equally spaced in arc length (all D dims).

    Args:
        points: float64 [Q, D] concatenated polylines, each >= 2 points and no zero-length chords.
        offsets: int64 [K + 1].
    Returns:
        float64 [K, num, D].
    """
    k = offsets.shape[0] - 1
    start, end = offsets[:-1], offsets[1:]
    chord = np.zeros(points.shape[0])
    chord[1:] = np.linalg.norm(points[1:] - points[:-1], axis=1)
    chord[start] = 0.0
    cum = np.cumsum(chord)
    cum -= np.repeat(cum[start], end - start)
    length = cum[end - 1]
    poly = np.repeat(np.arange(k), end - start)
    arc = cum / np.repeat(length, end - start)
    arc[end - 1] = 1.0
    key = 2.0 * poly + arc
    target = np.linspace(0.0, 1.0, num)
    tkey = (2.0 * np.arange(k)[:, None] + target[None, :]).ravel()
    seg = np.searchsorted(key, tkey, side="right") - 1
    seg = np.clip(seg, np.repeat(start, num), np.repeat(end - 2, num))
    a0, a1 = arc[seg], arc[seg + 1]
    t = ((np.tile(target, k) - a0) / (a1 - a0))[:, None]
    out = points[seg] + t * (points[seg + 1] - points[seg])
    return out.reshape(k, num, points.shape[1])


def compute_centerlines(left: np.ndarray, left_off: np.ndarray, right: np.ndarray,
                        right_off: np.ndarray, num: int = CENTERLINE_POINTS
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The API centerline of each lane from its xyz boundaries (``compute_midpoint_line``).

    Consecutive duplicate points are dropped first. If a boundary has one point the centerline is
    the midpoint of that point and each point of the other boundary; otherwise both boundaries are
    resampled to ``num`` points (3-D chord lengths) and averaged.

    Args:
        left / right: float64 [Q, 3] concatenated boundaries; left_off / right_off: int64 [K + 1].
    Returns:
        (points float64 [P, 2], offsets int64 [K + 1]); a lane may end up with one point (both
        boundaries degenerate), which callers must reject.
    """
    left, left_off = drop_consecutive_duplicates(left, left_off)
    right, right_off = drop_consecutive_duplicates(right, right_off)
    nl, nr = np.diff(left_off), np.diff(right_off)
    normal = (nl > 1) & (nr > 1)
    counts = np.where(normal, num, np.where(nl == 1, nr, nl))
    offsets = np.zeros(counts.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    out = np.empty((int(offsets[-1]), 2))
    idx = np.flatnonzero(normal)
    if idx.size:
        li = gather_ranges(left_off[idx], left_off[idx + 1])
        ri = gather_ranges(right_off[idx], right_off[idx + 1])
        lo = np.concatenate([[0], np.cumsum(nl[idx])])
        ro = np.concatenate([[0], np.cumsum(nr[idx])])
        mid = 0.5 * (interp_arc(num, left[li], lo) + interp_arc(num, right[ri], ro))
        out[gather_ranges(offsets[idx], offsets[idx + 1])] = mid[:, :, :2].reshape(-1, 2)
    for r in np.flatnonzero(~normal).tolist():  # rare degenerate lanes
        lp, rp = left[left_off[r]:left_off[r + 1], :2], right[right_off[r]:right_off[r + 1], :2]
        pivot, other = (lp, rp) if lp.shape[0] == 1 else (rp, lp)
        out[offsets[r]:offsets[r + 1]] = 0.5 * (pivot + other)
    return out, offsets


# ----------------------------------------------------------------------------------------------
# Map JSON
# ----------------------------------------------------------------------------------------------
def _polyline(path: str, lane_id: object, points: object, what: str) -> list[tuple[float, ...]]:
    try:
        out = [(p["x"], p["y"], p["z"]) for p in points]  # type: ignore[union-attr]
    except (TypeError, KeyError) as exc:
        raise ScenarioError(path, f"lane {lane_id}: bad {what} ({exc!r})") from None
    if not out:
        raise ScenarioError(path, f"lane {lane_id}: empty {what}")
    return out


def _one_hot_index(path: str, lane_id: object, value: object, vocab: list[str], what: str) -> int:
    try:
        return vocab.index(value)  # type: ignore[arg-type]
    except ValueError:
        raise ScenarioError(path, f"lane {lane_id}: unknown {what} {value!r}") from None


def read_av2_map(json_path: str | os.PathLike[str]) -> tuple[LaneMap, int]:
    """Read the lane segments of ``log_map_archive_<id>.json``.

    Centerlines are recomputed from the boundaries (:func:`compute_centerlines`); the stored
    ``centerline`` is ignored. Predecessor/successor/neighbour references to lanes not in the file
    are dropped and counted.

    Returns:
        (LaneMap with ``LANE_FEATURES`` attributes float32 [M, 34], number of dropped references).
    Raises:
        MapError: the file is missing or malformed (the message names it).
    """
    try:
        return _read_av2_map(os.fspath(json_path))
    except MapError:
        raise
    except ScenarioError as exc:
        raise MapError(exc.path, exc.problem) from None


def _read_av2_map(path: str) -> tuple[LaneMap, int]:
    try:
        with open(path, "rb") as fh:
            data = json.load(fh)
        segments = data["lane_segments"]
        records = list(segments.values())
    except FileNotFoundError:
        raise ScenarioError(path, "file not found") from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ScenarioError(path, f"malformed map JSON ({exc!r})") from None
    m = len(records)
    attrs = np.zeros((m, len(LANE_FEATURES)), dtype=np.float32)
    left_pts: list[tuple[float, ...]] = []
    right_pts: list[tuple[float, ...]] = []
    nl, nr, ids, refs = [], [], [], []
    base_l, base_r = 1 + len(LANE_TYPES), 1 + len(LANE_TYPES) + len(MARK_TYPES)
    for r, seg in enumerate(records):
        try:
            lane_id = int(seg["id"])
            lp = _polyline(path, lane_id, seg["left_lane_boundary"], "left_lane_boundary")
            rp = _polyline(path, lane_id, seg["right_lane_boundary"], "right_lane_boundary")
            attrs[r, 0] = bool(seg["is_intersection"])
            attrs[r, 1 + _one_hot_index(path, lane_id, seg["lane_type"], LANE_TYPES, "lane_type")] = 1
            attrs[r, base_l + _one_hot_index(path, lane_id, seg["left_lane_mark_type"], MARK_TYPES,
                                             "left_lane_mark_type")] = 1
            attrs[r, base_r + _one_hot_index(path, lane_id, seg["right_lane_mark_type"], MARK_TYPES,
                                             "right_lane_mark_type")] = 1
            refs.append((seg["predecessors"], seg["successors"], seg["left_neighbor_id"],
                         seg["right_neighbor_id"]))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ScenarioError):
                raise
            raise ScenarioError(path, f"lane segment {r}: missing or bad field ({exc!r})") from None
        ids.append(lane_id)
        left_pts += lp
        right_pts += rp
        nl.append(len(lp))
        nr.append(len(rp))
    try:
        left = np.array(left_pts, dtype=np.float64).reshape(-1, 3)
        right = np.array(right_pts, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(path, f"lane boundary coordinates that are not numbers ({exc})") from None
    if not (np.isfinite(left).all() and np.isfinite(right).all()):
        raise ScenarioError(path, "NaN or infinite boundary coordinates")
    check_float32_range(path, left, "left boundary coordinates")
    check_float32_range(path, right, "right boundary coordinates")
    points, offsets = compute_centerlines(left, np.concatenate([[0], np.cumsum(nl)]).astype(np.int64),
                                          right, np.concatenate([[0], np.cumsum(nr)]).astype(np.int64))
    short = np.flatnonzero(np.diff(offsets) < 2)
    if short.size:
        raise ScenarioError(path, f"lane(s) with a one-point centerline: "
                                  f"{[ids[i] for i in short[:5]]}")
    lane_map, dropped = _relations(path, ids, refs)
    lane_map.points, lane_map.offsets, lane_map.attributes = points, offsets, attrs
    return lane_map, dropped


def _relations(path: str, ids: list[int], refs: list[tuple]) -> tuple[LaneMap, int]:
    """LaneMap skeleton (ids + relations as rows) and the count of references leaving the file."""
    row = {lane_id: r for r, lane_id in enumerate(ids)}
    if len(row) != len(ids):
        raise ScenarioError(path, "duplicate lane ids")
    dropped = 0
    pre, suc = [], []
    left = np.full(len(ids), -1, dtype=np.int64)
    right = np.full(len(ids), -1, dtype=np.int64)
    try:
        for r, (preds, succs, lnb, rnb) in enumerate(refs):
            for lst, out in ((preds, pre), (succs, suc)):
                for ref in lst:
                    j = row.get(int(ref))
                    if j is None:
                        dropped += 1
                    else:
                        out.append((r, j))
            for nb, arr in ((lnb, left), (rnb, right)):
                if nb is not None:
                    j = row.get(int(nb))
                    dropped += j is None
                    arr[r] = -1 if j is None else j
    except (TypeError, ValueError) as exc:
        raise ScenarioError(path, f"bad lane reference ({exc!r})") from None
    lane_map = LaneMap(
        lane_ids=np.array(ids, dtype=np.int64), points=np.zeros((0, 2)),
        offsets=np.zeros(1, dtype=np.int64), attributes=np.zeros((0, len(LANE_FEATURES)), np.float32),
        feature_names=list(LANE_FEATURES), suc=np.array(suc, dtype=np.int64).reshape(-1, 2).T,
        pre=np.array(pre, dtype=np.int64).reshape(-1, 2).T, left=left, right=right, source=path,
    )
    return lane_map, dropped


# ----------------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------------
def av2_scenario_files(scenario_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """(parquet, map json) of an AV2 scenario folder; each must exist exactly once."""
    folder = Path(scenario_dir)
    found = []
    for pattern in ("scenario_*.parquet", "log_map_archive_*.json"):
        matches = sorted(folder.glob(pattern))
        if len(matches) != 1:
            raise ScenarioError(folder, f"expected one {pattern}, found {len(matches)}")
        found.append(matches[0])
    return found[0], found[1]


def build_av2_scene(scenario_dir: str | os.PathLike[str], *, num_hist: int = NUM_HIST,
                    num_future: int = 60, dilations: Sequence[int] = (1, 2, 4, 8),
                    **kwargs) -> ScenarioGraph:
    """Read an AV2 scenario folder (parquet + map JSON) and build the scene
    (:func:`~proin_pyg.data.scene_builder.build_scene`; ``kwargs`` go to it). ``agent.x``
    [N, num_hist, 3], ``y`` [N, num_future, 2], ``lane.x`` [L, 38].

    Dilations default to the paper's AV2 setting LaneConv(1, 2, 4, 8).
    """
    parquet, map_json = av2_scenario_files(scenario_dir)
    tracks = read_av2_scenario(parquet, num_hist=num_hist)
    lanes, dropped = read_av2_map(map_json)
    if dropped:
        log.debug("%s: dropped %d lane references to lanes outside the map", map_json, dropped)
    kwargs.setdefault("lane_feature_names", list(LANE_FEATURES))
    kwargs.setdefault("agent_types", list(OBJECT_TYPES))
    return build_scene(tracks, lanes, num_hist=num_hist, num_future=num_future,
                       dilations=dilations, **kwargs)
