"""Argoverse 1 leaderboard file (FORMATS.md §A4, ``competition_util.generate_forecasting_h5``).

Layout written (exactly as the official helper): one dataset ``argoverse_forecasting``, gzip level 9,
dtype float64, one row per predicted waypoint ``[seq_id, x, y]`` or ``[seq_id, x, y, prob]``, x and y
cast to float32 before being stored as float64, rows sequence by sequence (dict order), trajectory by
trajectory, 30 points each; column 3 repeats the trajectory's probability on its 30 rows.

Difference from the official helper (documented choice): probabilities are normalised to sum to 1
per sequence before writing (the official code has that assertion commented out and writes them as
given). They must be finite, non-negative and not all zero.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Optional

import h5py
import numpy as np

from proin_pyg.files import atomic_path

DATASET_NAME = "argoverse_forecasting"
AV1_FUTURE_STEPS = 30
#: The ids are stored in a float64 column, which holds integers exactly only up to 2^53:
#: 2^53 + 1 would become 2^53 (two sequences merged), 99999999999999999999 would be 1e+20.
MAX_EXACT_SEQ_ID = 2**53


def seq_id_problem(seq_id: int) -> str | None:
    """Why the official h5 cannot hold ``seq_id`` exactly (None when it can)."""
    if abs(seq_id) <= MAX_EXACT_SEQ_ID:
        return None
    text = str(seq_id)
    digits = len(text.lstrip("-"))
    shown = text if digits <= 30 else f"{text[:20]}... ({digits} digits)"
    written = f"{float(seq_id):g}" if digits < 300 else "inf"
    return (f"sequence id {shown} is beyond 2^53 = {MAX_EXACT_SEQ_ID}: the AV1 leaderboard h5 "
            f"stores ids as float64, which holds integers exactly only up to 2^53 "
            f"(this one would be written as {written})")


def _check_seq_id(seq_id: object) -> int:
    if isinstance(seq_id, (bool, np.bool_)) or not isinstance(seq_id, (int, np.integer)):
        raise TypeError(f"AV1 sequence ids must be ints (the CSV file stem), got {seq_id!r}")
    problem = seq_id_problem(int(seq_id))
    if problem is not None:
        raise ValueError(problem)
    return int(seq_id)


def _check_traj(seq_id: int, value: object) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 3 or arr.shape[0] < 1 or arr.shape[1:] != (AV1_FUTURE_STEPS, 2):
        raise ValueError(
            f"sequence {seq_id}: predictions must have shape (K, {AV1_FUTURE_STEPS}, 2) with K >= 1, "
            f"got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"sequence {seq_id}: predictions contain NaN or inf")
    return arr


def _check_prob(seq_id: int, value: object, k: int) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (k,):
        raise ValueError(f"sequence {seq_id}: probabilities must have shape ({k},) to match "
                         f"the {k} trajectories, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"sequence {seq_id}: probabilities contain NaN or inf")
    if np.any(p < 0):
        raise ValueError(f"sequence {seq_id}: negative probabilities {p.tolist()}")
    total = p.sum()
    if total <= 0:
        raise ValueError(f"sequence {seq_id}: probabilities sum to {total}, cannot normalise")
    return p / total


def build_av1_rows(predictions: Mapping[int, np.ndarray],
                   probabilities: Optional[Mapping[int, np.ndarray]] = None) -> np.ndarray:
    """Validate and build the float64 ``[R, 3 or 4]`` array of §A4, ``R = sum_i K_i * 30``."""
    if len(predictions) == 0:
        raise ValueError("no predictions to write")
    blocks = []
    for key, value in predictions.items():
        seq_id = _check_seq_id(key)
        traj = _check_traj(seq_id, value)
        k = traj.shape[0]
        xy = traj.reshape(k * AV1_FUTURE_STEPS, 2).astype(np.float32).astype(np.float64)
        cols = [np.full((k * AV1_FUTURE_STEPS, 1), float(seq_id)), xy]
        if probabilities is not None:
            if key not in probabilities:
                raise KeyError(f"sequence {seq_id}: missing probabilities")
            p = _check_prob(seq_id, probabilities[key], k)
            cols.append(np.repeat(p, AV1_FUTURE_STEPS)[:, None])
        blocks.append(np.concatenate(cols, axis=1))
    return np.concatenate(blocks, axis=0)


def write_av1_h5(path: str | os.PathLike, predictions: Mapping[int, np.ndarray],
                 probabilities: Optional[Mapping[int, np.ndarray]] = None) -> None:
    """Write an AV1 leaderboard ``.h5`` atomically (temporary file + ``os.replace``).

    Args:
        path: destination file (the official helper's ``output_path/filename.h5``).
        predictions: ``{seq_id: (K, 30, 2)}`` world (city) coordinates, K >= 1 (the server uses 6).
        probabilities: optional ``{seq_id: (K,)}``; normalised to sum 1 per sequence.

    Raises:
        TypeError/ValueError/KeyError naming the sequence on a bad id, shape, NaN or a missing entry.
    """
    rows = build_av1_rows(predictions, probabilities)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset(DATASET_NAME, data=rows, compression="gzip", compression_opts=9)


def read_av1_h5(path: str | os.PathLike
                ) -> tuple[dict[int, np.ndarray], Optional[dict[int, np.ndarray]]]:
    """Read a §A4 file back: ``({seq_id: (K, 30, 2) float64}, {seq_id: (K,) float64} or None)``.

    Rows are grouped by column 0 in order of first appearance; the trajectory index is the row order
    within the group // 30; a trajectory's probability is read from its first row.
    """
    with h5py.File(path, "r") as f:
        rows = np.asarray(f[DATASET_NAME][()])
    if rows.ndim != 2 or rows.shape[1] not in (3, 4):
        raise ValueError(f"{path}: expected a [R, 3|4] dataset, got shape {rows.shape}")
    ids = rows[:, 0]
    order = np.argsort(ids, kind="stable")  # row order kept within each sequence
    uniq, first, counts = np.unique(ids, return_index=True, return_counts=True)
    groups = np.split(rows[order], np.cumsum(counts)[:-1])
    predictions: dict[int, np.ndarray] = {}
    probabilities: Optional[dict[int, np.ndarray]] = {} if rows.shape[1] == 4 else None
    for g in np.argsort(first, kind="stable"):  # sequences in file order
        group, seq = groups[g], uniq[g]
        if len(group) % AV1_FUTURE_STEPS:
            raise ValueError(f"{path}: sequence {seq:g} has {len(group)} rows, not a multiple of 30")
        k = len(group) // AV1_FUTURE_STEPS
        key = int(seq)
        predictions[key] = group[:, 1:3].reshape(k, AV1_FUTURE_STEPS, 2)
        if probabilities is not None:
            probabilities[key] = group[::AV1_FUTURE_STEPS, 3].copy()
    return predictions, probabilities
