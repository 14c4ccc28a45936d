"""Argoverse 2 challenge submission parquet (FORMATS.md §B6, ``eval/submission.py``).

One row per (scenario, track, mode k), columns in this order and with these Arrow types (what the
official ``to_parquet`` produces through pandas >= 3):

    scenario_id: large_string, track_id: large_string, probability: double,
    predicted_trajectory_x: list<element: double> (60), predicted_trajectory_y: list<element: double> (60)

Probabilities are per scenario and shared by every track of it; each given vector is normalised to
sum to 1 (then checked with ``np.isclose`` like ``ChallengeSubmission``), and the tracks of one
scenario must carry the same normalised vector. Rows are written scenario by scenario (first
appearance), track by track (first appearance), k by k, like the official dict-order writer.

Multi-agent submissions (``worlds=True``; issue 24): world k of a scenario is row k of *every* one
of its tracks, but the official ``ChallengeSubmission.from_parquet`` sorts all rows by probability
with pandas' default (unstable) sort before grouping them by track, so worlds of equal probability
may come back in a different order for each track and the worlds fall apart. The writer therefore
(:func:`rank_worlds`) writes each scenario's worlds in descending probability order (a stable sort:
equal probabilities keep their index order, the order the project's metrics use), and where two
probabilities are exactly equal it separates them all: ``p'_r = (p_r + ε (K - 1 - r)) /
(1 + ε K (K - 1) / 2)`` for rank r, ε = :data:`WORLD_TIE_EPSILON` = 1e-9. ``p'`` sums to 1, is
strictly decreasing (the float64 gaps are >= ~1e-9, far above rounding), keeps every value >= 0
and moves each by < K ε. So the order av2 reads back is the ranking the metrics scored, the same
for every track, and the top-k worlds are the same worlds (the metrics' brier term moves by
< 2 K ε ≈ 1.2e-8 m). A vector without exact ties is written unchanged, only reordered.
"""
from __future__ import annotations

import os
from collections.abc import Iterable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from proin_pyg.files import atomic_path

AV2_FUTURE_STEPS = 60
SUBMISSION_COLUMNS = ("scenario_id", "track_id", "probability",
                      "predicted_trajectory_x", "predicted_trajectory_y")
_LIST = pa.list_(pa.field("element", pa.float64()))
SUBMISSION_SCHEMA = pa.schema([
    ("scenario_id", pa.large_string()),
    ("track_id", pa.large_string()),
    ("probability", pa.float64()),
    ("predicted_trajectory_x", _LIST),
    ("predicted_trajectory_y", _LIST),
])

WORLD_TIE_EPSILON = 1e-9
"""ε of :func:`rank_worlds`: how far apart exactly tied world probabilities are written."""

Row = tuple[str, str, np.ndarray, np.ndarray]
Scenarios = dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]


def _check_row(scenario_id: object, track_id: object, traj: object, prob: object
               ) -> tuple[np.ndarray, np.ndarray]:
    where = f"scenario {scenario_id!r} track {track_id!r}"
    if not isinstance(scenario_id, str) or not isinstance(track_id, str):
        raise TypeError(f"{where}: scenario_id and track_id must be str")
    t = np.asarray(traj, dtype=np.float64)
    if t.ndim != 3 or t.shape[0] < 1 or t.shape[1:] != (AV2_FUTURE_STEPS, 2):
        raise ValueError(f"{where}: trajectories must have shape (K, {AV2_FUTURE_STEPS}, 2), "
                         f"got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{where}: trajectories contain NaN or inf")
    p = np.asarray(prob, dtype=np.float64)
    if p.shape != (t.shape[0],):
        raise ValueError(f"{where}: probabilities must have shape ({t.shape[0]},), got {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < 0):
        raise ValueError(f"{where}: probabilities must be finite and >= 0, got {p.tolist()}")
    total = p.sum()
    if total <= 0:
        raise ValueError(f"{where}: probabilities sum to {total}, cannot normalise")
    p = p / total
    if not np.isclose(p.sum(), 1.0):
        raise ValueError(f"{where}: probabilities do not sum to 1 after normalisation")
    return t, p


def collect_scenarios(rows: Iterable[Row]) -> Scenarios:
    """Validate rows and group them as the official ``ChallengeSubmission.predictions``:
    ``{scenario_id: (probabilities (K,), {track_id: trajectories (K, 60, 2)})}``."""
    scenarios: Scenarios = {}
    for scenario_id, track_id, traj, prob in rows:
        t, p = _check_row(scenario_id, track_id, traj, prob)
        if scenario_id not in scenarios:
            scenarios[scenario_id] = (p, {})
        shared, tracks = scenarios[scenario_id]
        if track_id in tracks:
            raise ValueError(f"scenario {scenario_id!r}: track {track_id!r} given twice")
        if shared.shape != p.shape or not np.allclose(shared, p):
            raise ValueError(f"scenario {scenario_id!r}: track {track_id!r} has probabilities "
                             f"{p.tolist()}, but AV2 shares one vector per scenario: {shared.tolist()}")
        tracks[track_id] = t
    if not scenarios:
        raise ValueError("no predictions to write")
    return scenarios


def rank_worlds(prob: np.ndarray, epsilon: float = WORLD_TIE_EPSILON) -> tuple[np.ndarray, np.ndarray]:
    """The order to write a scenario's worlds in, and their probabilities then (module docstring).

    Args:
        prob: [K] probabilities, >= 0, summing to 1.
    Returns:
        order long [K] (a stable descending sort of ``prob``), probabilities float64 [K] in that
        order: ``prob[order]``, or where two are exactly equal the strictly decreasing
        ``(prob[order] + ε (K - 1 - r)) / (1 + ε K (K - 1) / 2)``.
    """
    p = np.asarray(prob, dtype=np.float64)
    order = np.argsort(-p, kind="stable")
    ranked = p[order]
    if np.all(np.diff(ranked) < 0):
        return order, ranked
    k = len(ranked)
    ranked = (ranked + epsilon * np.arange(k - 1, -1, -1)) / (1.0 + epsilon * k * (k - 1) / 2)
    if not np.all(np.diff(ranked) < 0):  # cannot happen for probabilities in [0, 1]
        raise ValueError(f"could not separate the tied world probabilities {p.tolist()}")
    return order, ranked


def ranked_scenarios(scenarios: Scenarios) -> Scenarios:
    """Every scenario's worlds in :func:`rank_worlds` order, the same permutation for every track."""
    out: Scenarios = {}
    for scenario_id, (p, tracks) in scenarios.items():
        order, ranked = rank_worlds(p)
        out[scenario_id] = (ranked, {tid: t[order] for tid, t in tracks.items()})
    return out


def _list_array(values: np.ndarray) -> pa.Array:
    """``[R, 60]`` float64 -> Arrow list array of R lists of 60."""
    offsets = pa.array(np.arange(values.shape[0] + 1, dtype=np.int32) * values.shape[1])
    return pa.ListArray.from_arrays(offsets, pa.array(values.reshape(-1)), type=_LIST)


def scenarios_to_table(scenarios: Scenarios) -> pa.Table:
    """Build the §B6 table (scenario -> track -> k order) from :func:`collect_scenarios` output."""
    sid: list[str] = []
    tid: list[str] = []
    probs, trajs = [], []
    for scenario_id, (p, tracks) in scenarios.items():
        for track_id, t in tracks.items():
            sid += [scenario_id] * len(p)
            tid += [track_id] * len(p)
            probs.append(p)
            trajs.append(t)
    traj = np.concatenate(trajs, axis=0)
    columns = [pa.array(sid, pa.large_string()), pa.array(tid, pa.large_string()),
               pa.array(np.concatenate(probs), pa.float64()),
               _list_array(traj[..., 0]), _list_array(traj[..., 1])]
    return pa.Table.from_arrays(columns, schema=SUBMISSION_SCHEMA)


def write_av2_parquet(path: str | os.PathLike, rows: Iterable[Row], worlds: bool = False) -> None:
    """Write an AV2 challenge parquet atomically (temporary file + ``os.replace``).

    Args:
        path: destination ``.parquet`` file.
        rows: ``(scenario_id, track_id, trajectories (K, 60, 2) world coords, probabilities (K,))``;
            for the multi-agent task one row per scored track, index k of every track of a
            scenario being its world k.
        worlds: the multi-agent layout: worlds ranked and ties separated (:func:`rank_worlds`), so
            that av2's reader keeps them aligned across tracks. Off: rows are written k by k.

    Raises:
        TypeError/ValueError naming the scenario and track on a bad shape, NaN, bad probabilities,
        a duplicated track or tracks of one scenario disagreeing on the probabilities.
    """
    scenarios = collect_scenarios(rows)
    table = scenarios_to_table(ranked_scenarios(scenarios) if worlds else scenarios)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_av2_parquet(path: str | os.PathLike) -> Scenarios:
    """Read a submission back like the official ``ChallengeSubmission.from_parquet``.

    Rows are sorted by probability, highest first (here with a *stable* sort, so ties keep the file
    order; the official pandas sort is not stable), grouped by ``scenario_id`` then ``track_id``
    (sorted keys), x/y stacked to ``(K, 60, 2)``, and the scenario probability vector is taken from
    the last track group. Returns ``{scenario_id: (probabilities (K,), {track_id: (K, 60, 2)})}``.
    """
    table = pq.read_table(path, columns=list(SUBMISSION_COLUMNS))
    sid = np.asarray(table.column("scenario_id").to_pylist(), dtype=object)
    tid = np.asarray(table.column("track_id").to_pylist(), dtype=object)
    prob = table.column("probability").to_numpy()
    xy = []
    for name in SUBMISSION_COLUMNS[3:]:
        col = table.column(name).combine_chunks()
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if len(col) and not np.all(lengths == AV2_FUTURE_STEPS):
            raise ValueError(f"{path}: {name} lists must have length {AV2_FUTURE_STEPS}")
        xy.append(np.asarray(col.flatten().to_numpy(), dtype=np.float64).reshape(-1, AV2_FUTURE_STEPS))
    traj = np.stack(xy, axis=-1)
    # np.lexsort is stable; last key is primary: scenario, then track, then probability descending.
    order = np.lexsort((-prob, tid.astype(str), sid.astype(str)))
    out: Scenarios = {}
    keys = list(zip(sid[order], tid[order]))
    start = 0
    while start < len(order):
        stop = start
        while stop < len(order) and keys[stop] == keys[start]:
            stop += 1
        s, t = keys[start]
        idx = order[start:stop]
        tracks = out.setdefault(s, (prob[idx], {}))[1]
        out[s] = (prob[idx], tracks)  # last track group's probabilities win
        tracks[t] = traj[idx]
        start = stop
    return out
