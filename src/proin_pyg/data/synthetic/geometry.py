"""Small polyline helpers shared by the road and traffic generators."""
from __future__ import annotations

import numpy as np


def left_normal(direction: np.ndarray) -> np.ndarray:
    """Unit vector 90° counter-clockwise of ``direction`` (x east, y north)."""
    d = np.asarray(direction, dtype=np.float64)
    return np.array([-d[1], d[0]]) / np.linalg.norm(d)


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length [P] of a polyline [P, 2], starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline to ``num`` points equally spaced in arc length."""
    s = arc_length(points)
    targets = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], axis=1)


def bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, num: int) -> np.ndarray:
    """Cubic Bézier from ``p0`` (leaving along unit ``d0``) to ``p3`` (arriving along unit ``d3``).

    The result is resampled to ``num`` points equally spaced in arc length.
    """
    k = 0.45 * float(np.linalg.norm(p3 - p0))
    p1, p2 = p0 + k * d0, p3 - k * d3
    t = np.linspace(0.0, 1.0, 4 * num)[:, None]
    curve = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
    return resample(curve, num)


def heading_change(points: np.ndarray) -> float:
    """Sum of wrapped heading changes along a polyline, radians (counter-clockwise positive)."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return float(np.sum(wrap_angle(np.diff(h))))


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
