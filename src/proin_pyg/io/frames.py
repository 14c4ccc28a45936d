"""Scene frame <-> world (city) frame conversion, the single place where it is defined.

Per ``docs/schema.md``: ``world = scene @ rotation.T + origin`` with ``origin`` the focal position
at the last observed step (city frame) and ``rotation`` the 2x2 scene-to-world rotation.
Works on numpy arrays and torch tensors alike (the result has the type of ``points``).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

Array = Any  # np.ndarray | torch.Tensor


def _like(value: Array, ref: Array) -> Array:
    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
    return np.asarray(value, dtype=np.result_type(ref, np.float32))


def to_world(points: Array, origin: Array, rotation: Array) -> Array:
    """Scene-frame points ``[..., 2]`` -> world points ``[..., 2]`` for one scene.

    Args:
        points: ``[..., 2]`` scene-frame positions.
        origin: ``[2]`` or ``[1, 2]`` (as stored on a single ``ScenarioGraph``).
        rotation: ``[2, 2]`` or ``[1, 2, 2]``.
    """
    origin = _like(origin, points).reshape(2)
    rotation = _like(rotation, points).reshape(2, 2)
    return points @ rotation.T + origin


def to_scene(points: Array, origin: Array, rotation: Array) -> Array:
    """Inverse of :func:`to_world`: world ``[..., 2]`` -> scene ``[..., 2]`` (rotation is orthonormal)."""
    origin = _like(origin, points).reshape(2)
    rotation = _like(rotation, points).reshape(2, 2)
    return (points - origin) @ rotation


def to_world_batched(points: Array, origin: Array, rotation: Array) -> Array:
    """Per-scene conversion for a batch: ``points [B, ..., 2]``, ``origin [B, 2]``, ``rotation [B, 2, 2]``.

    Every ``points[b]`` is converted with ``origin[b]`` and ``rotation[b]`` (e.g. the focal
    predictions ``[B, K, F, 2]`` of a batch with ``data.origin [B, 2]``, ``data.rotation [B, 2, 2]``).
    """
    origin = _like(origin, points)
    rotation = _like(rotation, points)
    b = points.shape[0]
    extra = points.ndim - 2
    origin = origin.reshape((b,) + (1,) * extra + (2,))
    rot_t = rotation.reshape(b, 2, 2).swapaxes(-1, -2) if isinstance(points, np.ndarray) \
        else rotation.reshape(b, 2, 2).transpose(-1, -2)
    flat = points.reshape(b, -1, 2)
    out = flat @ rot_t
    return out.reshape(points.shape) + origin
