"""Which connector lanes of a junction conflict (cross, merge, or diverge and then overlap)."""
from __future__ import annotations

import numpy as np

from .roads import RoadNetwork

CLEARANCE = 2.5  # metres between connector centerlines below which two vehicles would touch


def _connectors(net: RoadNetwork, node: int) -> list[int]:
    """Connector lanes of junction ``node`` (cached)."""
    key = ("connectors", node)
    if key not in net.memo:
        net.memo[key] = [l.index for l in net.lanes if l.is_intersection and l.node == node]
    return net.memo[key]


def junction_conflicts(net: RoadNetwork, node: int) -> tuple[dict[int, int], np.ndarray]:
    """(connector lane -> row, boolean conflict matrix) of junction ``node`` (cached on the network).

    Two connectors conflict if their centerlines come closer than CLEARANCE; for connectors that
    leave from the same point the shared start (first 3 points) is ignored, since vehicles there
    are still queued in one lane and follow each other.
    """
    key = ("conflicts", node)
    if key in net.memo:
        return net.memo[key]
    lanes = _connectors(net, node)
    lines = np.stack([net.lanes[l].centerline for l in lanes])  # [C, P, 2]
    d = np.linalg.norm(lines[:, None, :, None] - lines[None, :, None, :], axis=-1)  # [C, C, P, P]
    same_start = np.linalg.norm(lines[:, None, 0] - lines[None, :, 0], axis=-1) < 1e-6
    close = d.min(axis=(2, 3)) < CLEARANCE
    close_late = d[:, :, 3:, 3:].min(axis=(2, 3)) < CLEARANCE
    conflict = np.where(same_start, close_late, close)
    np.fill_diagonal(conflict, False)
    out = ({l: i for i, l in enumerate(lanes)}, conflict)
    net.memo[key] = out
    return out


def conflict_matrix(net: RoadNetwork, connectors: list[int]) -> np.ndarray:
    """Boolean [C, C] conflicts among the given connector lanes (any junctions)."""
    m = np.zeros((len(connectors), len(connectors)), dtype=bool)
    for a, la in enumerate(connectors):
        rows, conf = junction_conflicts(net, net.lanes[la].node)
        for b, lb in enumerate(connectors):
            if net.lanes[lb].node == net.lanes[la].node:
                m[a, b] = conf[rows[la], rows[lb]]
    return m
