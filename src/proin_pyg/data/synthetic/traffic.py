"""Vehicle behaviour: lane routes with branch choices, lane changes, IDM car following and signals.

Every vehicle drives along a *route*, a chain of lanes picked by walking successors (the branch
taken at a junction is where the multi-modality of the data comes from). Motion is one-dimensional
along the route: the Intelligent Driver Model (IDM) follows the nearest vehicle ahead on any lane of
the route, slows down before turns, stops at red signals and at the end of the route.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .conflicts import conflict_matrix
from .roads import RoadNetwork

TURN_WEIGHTS = {"NONE": 0.5, "LEFT": 0.25, "RIGHT": 0.25}
LATERAL_ACCEL = 3.0  # m/s², comfortable cornering, sets the turn speed limit
COMFORT_DECEL = 2.5  # m/s², used to approach speed limits ahead
MAX_DECEL = 7.0


@dataclass
class Route:
    """A vehicle's lane chain and its continuous polyline.

    Attributes:
        lanes: lane indices in driving order.
        starts: float64 [K] arc length at which each lane starts.
        points / cum: continuous polyline [P, 2] and its cumulative arc length [P]. For a lane change
            the lanes after the change are shifted back by ``lc_delta`` so the polyline is
            continuous; :meth:`position` adds the sideways blend again.
        lc_window: (s0, s1) arc-length window of the lane change, or None.
        lc_index: index in ``lanes`` of the first lane after the lane change, or None.
        lc_delta: [2] offset from the old lane to the new one.
        lateral: constant offset to the right of the centerline (cyclists), metres.
    """

    lanes: list[int]
    starts: np.ndarray
    points: np.ndarray
    cum: np.ndarray
    lc_window: tuple[float, float] | None = None
    lc_delta: np.ndarray | None = None
    lc_index: int | None = None
    lateral: float = 0.0

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    def position(self, s: np.ndarray) -> np.ndarray:
        """City-frame positions [len(s), 2] at arc lengths ``s``."""
        px, py = self.points[:, 0], self.points[:, 1]
        xy = np.stack([np.interp(s, self.cum, px), np.interp(s, self.cum, py)], 1)
        if self.lc_window is not None:
            s0, s1 = self.lc_window
            u = np.clip((s - s0) / (s1 - s0), 0.0, 1.0)
            xy += (u * u * (3 - 2 * u))[:, None] * self.lc_delta
        if self.lateral:
            xy += self.lateral * self.smooth_normal_right(s)
        return xy

    def smooth_normal_right(self, s: np.ndarray) -> np.ndarray:
        """Unit right normal [len(s), 2], interpolated between vertex normals (no jumps at vertices)."""
        t = np.gradient(self.points, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        n = np.stack([np.interp(s, self.cum, t[:, 1]), np.interp(s, self.cum, -t[:, 0])], axis=1)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """Unit direction [len(s), 2] of the polyline segment at ``s``."""
        idx = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.cum) - 2)
        d = self.points[idx + 1] - self.points[idx]
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _pick_successor(net: RoadNetwork, lane: int, rng: np.random.Generator, weights: dict[str, float]) -> int:
    """Choose the next lane at a branch, weighted by turn direction."""
    succ = net.lanes[lane].successors
    if len(succ) == 1:
        return succ[0]
    w = [weights[net.lanes[s].turn_direction] + 1e-6 for s in succ]
    u = rng.random() * sum(w)
    for lane_idx, wk in zip(succ, w):
        u -= wk
        if u <= 0:
            return lane_idx
    return succ[-1]


def _lane_change_target(net: RoadNetwork, lane: int, rng: np.random.Generator) -> int | None:
    """Successor of a neighbour of ``lane`` if a lane change after ``lane`` stays on straight road."""
    cur = net.lanes[lane]
    if cur.is_intersection or len(cur.successors) != 1 or net.lanes[cur.successors[0]].is_intersection:
        return None
    sides = [n for n in (cur.left, cur.right) if n is not None]
    if not sides:
        return None
    nb = net.lanes[sides[int(rng.integers(len(sides)))]]
    if len(nb.successors) != 1 or net.lanes[nb.successors[0]].is_intersection:
        return None
    return nb.successors[0]


def walk_lanes(
    net: RoadNetwork,
    prefix: list[int],
    length: float,
    rng: np.random.Generator,
    weights: dict[str, float] = TURN_WEIGHTS,
    lane_change_after: float | None = None,
) -> tuple[list[int], int | None]:
    """Extend ``prefix`` along successors until the chain is ``length`` m long.

    Returns the lane list and the index of the first lane after a lane change (or None). A lane
    change is tried once, at the first lane ending beyond ``lane_change_after`` m.
    """
    lanes = list(prefix)
    total = float(net.lengths[lanes].sum())
    lc_index = None
    while total < length and net.lanes[lanes[-1]].successors:
        nxt = None
        if lane_change_after is not None and lc_index is None and total > lane_change_after:
            nxt = _lane_change_target(net, lanes[-1], rng)
            lane_change_after = None
            lc_index = len(lanes) if nxt is not None else None
        if nxt is None:
            nxt = _pick_successor(net, lanes[-1], rng, weights)
        lanes.append(nxt)
        total += float(net.lengths[nxt])
    return lanes, lc_index


def make_route(net: RoadNetwork, lanes: list[int], lc_index: int | None, rng: np.random.Generator) -> Route:
    """Build the continuous polyline of a lane chain (with a smooth lane change at ``lc_index``)."""
    pieces = [net.lanes[lanes[0]].centerline]
    shift = np.zeros(2)
    delta = None
    for k in range(1, len(lanes)):
        line = net.lanes[lanes[k]].centerline
        if k == lc_index:
            delta = line[0] - pieces[-1][-1] - shift
            shift = -delta
        pieces.append(line[1:] + shift)
    points = np.concatenate(pieces)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    counts = np.array([len(net.lanes[l].centerline) - 1 for l in lanes])
    starts = cum[np.concatenate([[0], np.cumsum(counts)[:-1]])]
    route = Route(lanes=lanes, starts=starts, points=points, cum=cum)
    if lc_index is not None and delta is not None:
        s_j = starts[lc_index]
        lo = starts[lc_index - 1]
        hi = starts[lc_index + 1] if lc_index + 1 < len(lanes) else cum[-1]
        half = min(float(rng.uniform(12.0, 20.0)), s_j - lo, hi - s_j)
        route.lc_window, route.lc_delta, route.lc_index = (s_j - half, s_j + half), delta, lc_index
    return route


@dataclass
class DriverParams:
    """Per-vehicle IDM parameters, arrays [N]."""

    v0: np.ndarray
    a_max: np.ndarray
    headway: np.ndarray
    s0: np.ndarray
    length: np.ndarray


def _padded(rows: list[np.ndarray], fill: float) -> np.ndarray:
    """Stack ragged 1-D arrays into a [len(rows), max_len] array padded with ``fill``."""
    width = max(1, max(len(r) for r in rows))
    out = np.full((len(rows), width), fill)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


class TrafficSim:
    """Vectorised IDM simulation of vehicles on their routes."""

    def __init__(self, net: RoadNetwork, routes: list[Route], params: DriverParams) -> None:
        self.net, self.routes, self.p = net, routes, params
        n = len(routes)
        compact: dict[int, int] = {}
        for r in routes:
            for lane in r.lanes:
                compact.setdefault(lane, len(compact))
        shadows = [self._shadow_lanes(r) for r in routes]
        for sh in shadows:
            for lane in sh[:2]:
                compact.setdefault(lane, len(compact))
        self.member = np.full((n, len(compact)), np.nan)
        for i, r in enumerate(routes):
            for lane, start in zip(r.lanes[::-1], r.starts[::-1]):
                self.member[i, compact[lane]] = start  # first occurrence wins
        self._build_shadows(shadows, compact)
        self.starts = _padded([r.starts for r in routes], np.inf)
        self.lane_c = _padded([np.array([compact[l] for l in r.lanes]) for r in routes], 0).astype(int)
        self.ends = np.array([r.length for r in routes])
        self._rows = np.arange(n)
        self._sqrt_ab = 2 * np.sqrt(params.a_max * 2.0)  # IDM 2*sqrt(a*b), comfortable b = 2 m/s²
        self._any_lc = bool(np.isfinite(self.sh_w0).any())
        self._build_constraints()

    def _build_constraints(self) -> None:
        """Per-route stop lines (signalised connectors) and turn speed limits, padded arrays."""
        stops, nodes, groups, t0, t1, tv = [], [], [], [], [], []
        for r in self.routes:
            lanes = [self.net.lanes[l] for l in r.lanes]
            ctrl = [k for k, l in enumerate(lanes) if l.is_intersection and l.has_traffic_control]
            stops.append(r.starts[ctrl])
            nodes.append(np.array([lanes[k].node for k in ctrl]))
            groups.append(np.array([lanes[k].group for k in ctrl]))
            turns = [k for k, l in enumerate(lanes) if l.turn_direction != "NONE"]
            t0.append(r.starts[turns])
            t1.append(np.array([r.starts[k] + self.net.lengths[r.lanes[k]] for k in turns]))
            tv.append(np.array([self._turn_speed(r.lanes[k]) for k in turns]))
        self._build_junction_entries()
        self.stop_s, self.stop_node = _padded(stops, np.inf), _padded(nodes, 0).astype(int)
        self.stop_group = _padded(groups, 0).astype(int)
        self.turn_s0, self.turn_s1 = _padded(t0, np.inf), _padded(t1, np.inf)
        self.turn_v = _padded(tv, np.inf)

    def _build_junction_entries(self) -> None:
        """Per route: the connector lanes it drives through (compact ids, start and end arc length)."""
        conn_ids: dict[int, int] = {}
        cid, c0, c1 = [], [], []
        for r in self.routes:
            ks = [k for k, l in enumerate(r.lanes) if self.net.lanes[l].is_intersection]
            cid.append(np.array([conn_ids.setdefault(r.lanes[k], len(conn_ids)) for k in ks]))
            c0.append(r.starts[ks])
            c1.append(np.array([r.starts[k] + self.net.lengths[r.lanes[k]] for k in ks]))
        self.conn_id = _padded(cid, -1).astype(int)
        self.conn_s0, self.conn_s1 = _padded(c0, np.inf), _padded(c1, np.inf)
        conf = conflict_matrix(self.net, list(conn_ids))
        self.conflict = np.zeros((len(conn_ids) + 1, len(conn_ids) + 1), dtype=bool)  # row -1: none
        self.conflict[:-1, :-1] = conf

    def yield_gap(self, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Gap to the junction entry if a conflicting vehicle is inside or arrives first.

        First come, first served: a vehicle waits at the entry of its next connector while a vehicle
        on a conflicting connector is inside the junction, or is closer to entering (in time), within
        35 m of its entry. Vehicles that can no longer stop (MAX_DECEL) go.
        """
        rows = self._rows
        front, rear = s + 0.5 * self.p.length, s - 0.5 * self.p.length
        k = np.argmax(self.conn_s1 > rear[:, None], axis=1)
        start = self.conn_s0[rows, k]
        conn = np.where(self.conn_s1[rows, k] > rear, self.conn_id[rows, k], -1)
        inside = (start <= front) & (conn >= 0)
        dist = np.maximum(start - front, 0.0)
        tte = np.where(inside, -1.0, dist / np.maximum(v, 1.0))
        earlier = tte[None, :] < tte[:, None]
        first = earlier | ((tte[None, :] == tte[:, None]) & (rows[None, :] < rows[:, None]))
        rival = self.conflict[conn][:, conn] & (inside[None, :] | (first & (dist[None, :] < 35.0)))
        can_stop = v * v <= 2 * MAX_DECEL * np.maximum(dist, 1e-3)
        wait = rival.any(axis=1) & ~inside & (conn >= 0) & (dist < 50.0) & can_stop
        return np.where(wait, dist, np.inf)

    def entry_distance(self, s: np.ndarray) -> np.ndarray:
        """Distance from each front bumper to the entry of the next connector lane (inf if none)."""
        front = s + 0.5 * self.p.length
        ahead = np.where(self.conn_s0 > front[:, None], self.conn_s0, np.inf).min(axis=1)
        return ahead - front

    def _turn_speed(self, lane: int) -> float:
        """Comfortable speed on a lane from its mean curvature radius (LATERAL_ACCEL)."""
        line = self.net.lanes[lane].centerline
        d = np.diff(line, axis=0)
        h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        radius = self.net.lengths[lane] / max(abs(h[-1] - h[0]), 1e-3)
        return float(np.sqrt(LATERAL_ACCEL * radius))

    def _shadow_lanes(self, r: Route) -> tuple[int, int, float, float, float, float]:
        """For a lane change from A_k to B_k+1: (B_k, A_k+1, their start arc lengths, window).

        While changing lanes a vehicle occupies both lanes: before the switch it also shows up on
        B_k (beside A_k), after it on A_k+1 (beside B_k+1). Returns (-1, -1, ...) without one.
        """
        if r.lc_index is None or r.lc_window is None:
            return (-1, -1, 0.0, 0.0, np.inf, -np.inf)
        a_k, b_next = r.lanes[r.lc_index - 1], r.lanes[r.lc_index]
        lane = self.net.lanes[a_k]
        side = [nb for nb in (lane.left, lane.right)
                if nb is not None and b_next in self.net.lanes[nb].successors]
        if not side or len(lane.successors) != 1:
            return (-1, -1, 0.0, 0.0, np.inf, -np.inf)
        start_k, start_next = float(r.starts[r.lc_index - 1]), float(r.starts[r.lc_index])
        return (side[0], lane.successors[0], start_k, start_next, *r.lc_window)

    def _build_shadows(self, shadows: list[tuple], compact: dict[int, int]) -> None:
        """Arrays for the second-lane presence of lane-changing vehicles (see ``_shadow_lanes``)."""
        for i, (b_k, a_next, start_k, _, _, _) in enumerate(shadows):
            if b_k >= 0 and np.isnan(self.member[i, compact[b_k]]):
                self.member[i, compact[b_k]] = start_k  # see vehicles on the target lane beside us
        self.sh_pre = np.array([compact[sh[0]] if sh[0] >= 0 else 0 for sh in shadows], dtype=int)
        self.sh_post = np.array([compact[sh[1]] if sh[1] >= 0 else 0 for sh in shadows], dtype=int)
        self.sh_s_pre = np.array([sh[2] for sh in shadows])
        self.sh_s_post = np.array([sh[3] for sh in shadows])
        self.sh_w0 = np.array([sh[4] for sh in shadows])
        self.sh_w1 = np.array([sh[5] for sh in shadows])

    def _shadow_along(self, s: np.ndarray) -> np.ndarray:
        """[N, N] position of lane-changing vehicle j along route i via its second lane (NaN if none)."""
        before = s < self.sh_s_post
        lane = np.where(before, self.sh_pre, self.sh_post)
        off = s - np.where(before, self.sh_s_pre, self.sh_s_post)
        along = self.member[:, lane] + off[None, :]
        active = (s >= self.sh_w0) & (s <= self.sh_w1)
        along[:, ~active] = np.nan
        return along

    def leader_gaps(self, s: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bumper gap to and speed of the nearest vehicle ahead on each route (inf if none)."""
        rows = self._rows
        k = np.maximum((self.starts <= s[:, None]).sum(axis=1) - 1, 0)
        lane = self.lane_c[rows, k]
        along = self.member[:, lane] + (s - self.starts[rows, k])[None, :]
        ahead = along - s[:, None]
        ahead[rows, rows] = np.nan
        ahead[~(ahead > 0)] = np.inf
        if self._any_lc:
            extra = self._shadow_along(s) - s[:, None]
            extra[rows, rows] = np.nan
            extra[~(extra > 0)] = np.inf
            ahead = np.minimum(ahead, extra)
        j = np.argmin(ahead, axis=1)
        dist = ahead[rows, j]
        gap = dist - 0.5 * (self.p.length + self.p.length[j])
        return gap, np.where(np.isfinite(dist), v[j], 0.0)

    def desired_speed(self, s: np.ndarray) -> np.ndarray:
        """Free-road speed, lowered smoothly ahead of and inside turn lanes."""
        dist = np.maximum(self.turn_s0 - s[:, None], 0.0)
        limit = np.sqrt(self.turn_v**2 + 2 * COMFORT_DECEL * dist)
        limit = np.where(self.turn_s1 > s[:, None], limit, np.inf)
        return np.minimum(self.p.v0, limit.min(axis=1))

    def stop_gap(self, s: np.ndarray, v: np.ndarray, red_now: np.ndarray) -> np.ndarray:
        """Gap to the next stop line if its signal is red and the vehicle can still stop.

        ``red_now`` is the [N, K] red state of every stop line of every route at this step.
        """
        rows = self._rows
        front = s + 0.5 * self.p.length
        k = np.argmax(self.stop_s > front[:, None], axis=1)
        stop = self.stop_s[rows, k]
        red = red_now[rows, k]
        gap = stop - front
        can_stop = v * v <= 2 * 5.0 * np.maximum(gap, 1e-3)
        return np.where(np.isfinite(stop) & red & can_stop & (gap > 0), gap, np.inf)

    def step(self, s: np.ndarray, v: np.ndarray, red_now: np.ndarray,
             dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance all vehicles by ``dt`` seconds; returns the new arc lengths and speeds."""
        p = self.p
        lead_gap, lead_v = self.leader_gaps(s, v)
        v_des = np.maximum(self.desired_speed(s), 0.1)
        brake = v / self._sqrt_ab
        inter = 0.0
        for gap, dv in (
            (lead_gap, v - lead_v),
            (np.minimum(self.stop_gap(s, v, red_now), self.yield_gap(s, v)), v),
            (self.ends - s - 0.5 * p.length, v),
        ):
            star = p.s0 + np.maximum(v * p.headway + brake * dv, 0.0)
            inter = np.maximum(inter, (star / np.maximum(gap, 0.05)) ** 2)
        acc = p.a_max * (1.0 - (v / v_des) ** 4 - inter)
        acc = np.clip(acc, -MAX_DECEL, p.a_max)
        v_new = np.maximum(v + acc * dt, 0.0)
        s_new = s + 0.5 * (v + v_new) * dt
        return np.minimum(s_new, self.ends), v_new

    def run(self, s: np.ndarray, v: np.ndarray, t0: float, steps: int,
            dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Simulate ``steps`` steps from time ``t0``; returns arc lengths and speeds [steps, N]."""
        s_hist, v_hist = np.empty((steps, len(s))), np.empty((steps, len(s)))
        times = t0 + dt * np.arange(steps)
        red = self.net.is_red(self.stop_node[None], self.stop_group[None], times[:, None, None])
        for k in range(steps):
            s_hist[k], v_hist[k] = s, v
            s, v = self.step(s, v, red[k], dt)
        return s_hist, v_hist
