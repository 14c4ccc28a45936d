"""Plain containers passed from the format readers to the scene builder.

Readers (AV1 CSV/XML, AV2 parquet/JSON, and the generated scenarios, which use the same readers)
return these; nothing here depends on torch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Tracks:
    """All tracks of one scenario on a common step grid.

    Attributes:
        scenario_id: AV2 scenario id or AV1 CSV stem.
        city: city name as in the file.
        track_ids: [N] raw track ids.
        positions: float64 [N, S, 2] city-frame positions (NaN where not observed).
        valid: bool [N, S] observed at that step.
        types: [N] object-type strings (AV1 ``OBJECT_TYPE``, AV2 ``object_type``).
        focal_index: index of the focal track.
        scored: bool [N] scored tracks (AV1: focal only; AV2: categories 2 and 3).
        num_hist: number of observed steps T (AV1 20, AV2 50).
        headings: optional float64 [N, S] yaw (AV2 only), NaN where not observed.
        source: the file the tracks came from (for error messages).
    """

    scenario_id: str
    city: str
    track_ids: list[str]
    positions: np.ndarray
    valid: np.ndarray
    types: list[str]
    focal_index: int
    scored: np.ndarray
    num_hist: int
    headings: np.ndarray | None = None
    source: str = ""

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[1])


@dataclass
class Lane:
    """One lane segment of a map.

    Attributes:
        lane_id: integer id.
        centerline: float64 [P, 2] city frame, P >= 2.
        predecessors / successors: lane ids (references outside the map already removed).
        left_neighbor / right_neighbor: lane id or None.
        attributes: binary attributes, keyed by the dataset's lane feature names.
    """

    lane_id: int
    centerline: np.ndarray
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    attributes: dict[str, float] = field(default_factory=dict)


def gather_ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenate ``arange(s, e)`` for every pair, vectorised.

    Args:
        starts, ends: int64 [M] half-open ranges (ends >= starts).
    Returns:
        int64 [sum(ends - starts)] indices, range after range.
    """
    sizes = ends - starts
    total = int(sizes.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    shift = np.repeat(starts - np.cumsum(sizes) + sizes, sizes)
    return np.arange(total, dtype=np.int64) + shift


@dataclass
class LaneMap:
    """The lanes of a map in compact, row-indexed form (one concatenated point array).

    Lane ``r`` (a *row*) has centerline ``points[offsets[r]:offsets[r + 1]]``. Relations are stored as
    row-index pairs, so subsetting a city map to a scene is a handful of array operations.

    Attributes:
        lane_ids: int64 [M] map lane ids.
        points: float64 [P, 2] all centerlines concatenated, city frame.
        offsets: int64 [M + 1] start of each lane's points (offsets[-1] == P); every lane has >= 2.
        attributes: float32 [M, A] binary lane attributes.
        feature_names: [A] attribute column names.
        suc: int64 [2, Es] (lane row, successor row) pairs.
        pre: int64 [2, Ep] (lane row, predecessor row) pairs.
        left / right: int64 [M] row of the left / right neighbour, -1 if none.
        source: the file the lanes came from (for error messages).
    """

    lane_ids: np.ndarray
    points: np.ndarray
    offsets: np.ndarray
    attributes: np.ndarray
    feature_names: list[str]
    suc: np.ndarray
    pre: np.ndarray
    left: np.ndarray
    right: np.ndarray
    source: str = ""
    _bbox: np.ndarray | None = field(default=None, repr=False)

    @property
    def num_lanes(self) -> int:
        return int(self.lane_ids.shape[0])

    def centerline(self, row: int) -> np.ndarray:
        """float64 [P_r, 2] centerline of lane ``row``."""
        return self.points[self.offsets[row]:self.offsets[row + 1]]

    @property
    def bbox(self) -> np.ndarray:
        """float64 [M, 4] (xmin, ymin, xmax, ymax) of each centerline (computed once)."""
        if self._bbox is None:
            starts = self.offsets[:-1]
            lo = np.minimum.reduceat(self.points, starts, axis=0) if self.num_lanes else np.zeros((0, 2))
            hi = np.maximum.reduceat(self.points, starts, axis=0) if self.num_lanes else np.zeros((0, 2))
            self._bbox = np.concatenate([lo, hi], axis=1)
        return self._bbox

    def lanes_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
        """int64 [m] ascending rows whose box overlaps the closed query box (touching counts)."""
        b = self.bbox
        hit = (b[:, 0] <= xmax) & (b[:, 2] >= xmin) & (b[:, 1] <= ymax) & (b[:, 3] >= ymin)
        return np.flatnonzero(hit)

    def subset(self, rows: np.ndarray) -> "LaneMap":
        """The lanes ``rows`` (ascending int64 [m]) with relations to other lanes dropped."""
        rows = np.asarray(rows, dtype=np.int64)
        new = np.full(self.num_lanes, -1, dtype=np.int64)
        new[rows] = np.arange(rows.shape[0], dtype=np.int64)
        starts, ends = self.offsets[rows], self.offsets[rows + 1]
        offsets = np.zeros(rows.shape[0] + 1, dtype=np.int64)
        np.cumsum(ends - starts, out=offsets[1:])

        def remap(pairs: np.ndarray) -> np.ndarray:
            mapped = new[pairs]
            return mapped[:, (mapped >= 0).all(axis=0)]

        left, right = self.left[rows], self.right[rows]
        return LaneMap(
            lane_ids=self.lane_ids[rows], points=self.points[gather_ranges(starts, ends)],
            offsets=offsets, attributes=self.attributes[rows], feature_names=self.feature_names,
            suc=remap(self.suc), pre=remap(self.pre),
            left=np.where(left >= 0, new[left], -1), right=np.where(right >= 0, new[right], -1),
            source=self.source,
        )

    def to_lanes(self) -> list[Lane]:
        """Expand into one :class:`Lane` per row (for inspection and tests; slow on city maps)."""
        ids = self.lane_ids.tolist()
        lanes = []
        for r in range(self.num_lanes):
            lanes.append(Lane(
                lane_id=ids[r], centerline=self.centerline(r).copy(),
                predecessors=[ids[j] for j in self.pre[1, self.pre[0] == r]],
                successors=[ids[j] for j in self.suc[1, self.suc[0] == r]],
                left_neighbor=ids[self.left[r]] if self.left[r] >= 0 else None,
                right_neighbor=ids[self.right[r]] if self.right[r] >= 0 else None,
                attributes=dict(zip(self.feature_names, self.attributes[r].tolist())),
            ))
        return lanes


def index_tracks(path: object, names: list[str], codes: np.ndarray, step: np.ndarray, num_steps: int,
                 key: str) -> tuple[list[str], np.ndarray]:
    """Sort track ids and index every row by (track, step); shared by the AV1 and AV2 readers.

    Args:
        path: the file (for the error message).
        names: distinct track ids; codes: [R] index into ``names`` per row; step: [R] step per row.
        key: how the file calls the pair, for the message (e.g. ``"TRACK_ID and TIMESTAMP"``).
    Returns:
        track ids in sorted order and [R] the row's index into them.
    Raises:
        ScenarioError: two rows for the same track and step.
    """
    from .errors import ScenarioError

    order = sorted(range(len(names)), key=names.__getitem__)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    track = rank[codes]
    cell = track * num_steps + step
    if np.bincount(cell, minlength=len(order) * num_steps).max() > 1:
        raise ScenarioError(path, f"duplicate rows (same {key})")
    return [names[i] for i in order], track
