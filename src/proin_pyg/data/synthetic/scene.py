"""Compose one scenario: focal vehicle, AV, traffic, parked cars and (AV2) vulnerable road users."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from .roads import RoadNetwork
from .traffic import DriverParams, Route, TrafficSim, make_route, walk_lanes

FOCAL_TURN_WEIGHTS = {"NONE": 0.25, "LEFT": 0.375, "RIGHT": 0.375}
SIM_STRIDE = 4  # IDM runs at dt * SIM_STRIDE; arc lengths are interpolated to the 10 Hz grid


@dataclass(frozen=True)
class SceneSpec:
    """What a scenario looks like.

    Attributes:
        num_hist / num_future: observed and predicted steps (AV1 20/30, AV2 50/60).
        agents: inclusive range of vehicles (moving + parked) to spawn.
        vulnerable: also spawn pedestrians, cyclists, buses and static objects (AV2).
        dt: step length in seconds.
        warmup: steps simulated before the first recorded step.
        spawn_radius: vehicles spawn on lanes within this distance of the focal agent.
        view_radius: if set, tracks are only observed within this distance of the focal agent's
            last observed position (AV2: the local map covers that disc).
    """

    num_hist: int
    num_future: int
    agents: tuple[int, int] = (10, 60)
    vulnerable: bool = False
    dt: float = 0.1
    warmup: int = 12
    spawn_radius: float = 90.0
    view_radius: float | None = None

    @property
    def num_steps(self) -> int:
        return self.num_hist + self.num_future


@dataclass
class AgentTrack:
    """One simulated track on the scenario's step grid (recorded steps only)."""

    kind: str
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray


@dataclass
class Scene:
    """Simulated tracks; ``focal`` and ``av`` index into ``tracks``."""

    tracks: list[AgentTrack]
    focal: int
    av: int


@dataclass
class _Vehicle:
    kind: str
    route: Route
    s: float
    v: float
    v0: float
    length: float


def approach_lanes(net: RoadNetwork, margin: float) -> np.ndarray:
    """Lanes ending at a junction with 3+ arms, at least ``margin`` m inside the network's bbox."""
    lo, hi = net.points.min(axis=0) + margin, net.points.max(axis=0) - margin
    out = []
    for lane in net.lanes:
        if lane.node < 0 or lane.is_intersection or lane.lane_type != "VEHICLE" or \
                len(net.junctions[lane.node].arms) < 3:
            continue
        end = lane.centerline[-1]
        if np.all(end > lo) and np.all(end < hi):
            out.append(lane.index)
    return np.array(out, dtype=int)


def _spawn_focal(net: RoadNetwork, rng: np.random.Generator, spec: SceneSpec,
                 approaches: np.ndarray) -> _Vehicle:
    """A vehicle on an approach lane that reaches the junction during the recorded window."""
    lane = int(rng.choice(approaches))
    v0 = float(rng.uniform(10.0, 17.0))
    v = v0 * float(rng.uniform(0.6, 1.0))
    horizon = spec.num_steps * spec.dt
    needed = float(rng.uniform(0.0, 0.5)) * v * horizon + v * spec.warmup * spec.dt
    chain = [lane]
    while net.lengths[chain].sum() < needed + 1.0 and net.lanes[chain[0]].predecessors:
        preds = net.lanes[chain[0]].predecessors
        chain.insert(0, preds[int(rng.integers(len(preds)))])
    lanes, _ = walk_lanes(net, chain, needed + 1.5 * v0 * horizon + 60.0, rng, FOCAL_TURN_WEIGHTS)
    route = make_route(net, lanes, None, rng)
    s = max(0.0, float(net.lengths[chain].sum()) - needed)
    return _Vehicle("vehicle", route, s, v, v0, float(rng.uniform(4.2, 5.0)))


class _Occupancy:
    """Spawn points taken so far (a growing array), for spacing checks."""

    def __init__(self, first: np.ndarray, capacity: int = 256) -> None:
        self.xy = np.empty((capacity, 2))
        self.xy[0], self.n = first, 1

    def add(self, xy: np.ndarray) -> None:
        if self.n == len(self.xy):
            self.xy = np.concatenate([self.xy, np.empty_like(self.xy)])
        self.xy[self.n] = xy
        self.n += 1

    def free(self, xy: np.ndarray, min_dist: float) -> bool:
        """Whether ``xy`` is at least ``min_dist`` m from every taken point."""
        d = self.xy[: self.n] - xy
        return bool((d[:, 0] ** 2 + d[:, 1] ** 2).min() >= min_dist * min_dist)


def _spawn_mover(
    net: RoadNetwork, rng: np.random.Generator, lanes: np.ndarray, horizon: float, kind: str,
    taken: _Occupancy,
) -> _Vehicle | None:
    """A moving road user on a random lane of ``lanes``, or None if the spot is occupied."""
    lane = int(lanes[rng.integers(len(lanes))])
    u = float(rng.random())
    line = net.lanes[lane].centerline
    k = int(u * (len(line) - 1))
    if not taken.free(line[k], 8.0):
        return None
    s = u * float(net.lengths[lane])
    if kind == "cyclist":
        v0, length = float(rng.uniform(4.0, 7.0)), 1.8
    elif kind == "bus":
        v0, length = float(rng.uniform(7.0, 11.0)), 12.0
    else:
        v0, length = float(rng.uniform(12.0, 23.0)), float(rng.uniform(4.0, 5.2))
    lc = float(rng.uniform(5.0, 40.0)) if (kind == "vehicle" and rng.random() < 0.2) else None
    chain, lc_index = walk_lanes(net, [lane], s + 1.2 * v0 * horizon + 40.0, rng, lane_change_after=lc)
    route = make_route(net, chain, lc_index, rng)
    if kind == "cyclist":  # on a bike lane: near its centre; else near the kerb of the lane
        bike = net.lanes[lane].lane_type == "BIKE"
        route.lateral = float(rng.uniform(-0.2, 0.2) if bike else rng.uniform(0.8, 1.2))
    v = v0 * float(rng.uniform(0.3, 1.0)) if rng.random() < 0.85 else 0.0
    return _Vehicle(kind, route, s, v, v0, length)


def _vehicle_params(vehicles: list[_Vehicle], rng: np.random.Generator) -> DriverParams:
    """Random IDM parameters (max acceleration, time headway, jam distance) per vehicle."""
    n = len(vehicles)
    return DriverParams(
        v0=np.array([veh.v0 for veh in vehicles]),
        a_max=rng.uniform(1.2, 2.2, size=n),
        headway=rng.uniform(1.0, 1.8, size=n),
        s0=rng.uniform(2.0, 3.0, size=n),
        length=np.array([veh.length for veh in vehicles]),
    )


def _simulate(net: RoadNetwork, vehicles: list[_Vehicle], spec: SceneSpec,
              rng: np.random.Generator) -> np.ndarray:
    """Run IDM; returns arc lengths [steps, N] of the recorded steps."""
    params = _vehicle_params(vehicles, rng)
    sim = TrafficSim(net, [veh.route for veh in vehicles], params)
    s = np.array([veh.s for veh in vehicles])
    v = np.array([veh.v for veh in vehicles])
    gap, _ = sim.leader_gaps(s, v)
    v = np.minimum(v, np.maximum(gap - params.s0, 0.0) / params.headway)
    v[1:] = np.minimum(v[1:], np.sqrt(2 * 3.0 * sim.entry_distance(s)[1:]))  # able to yield at junctions
    t0 = float(rng.uniform(0.0, 120.0))
    total = spec.warmup + spec.num_steps
    coarse = (total + SIM_STRIDE - 1) // SIM_STRIDE + 1
    s_hist, _ = sim.run(s, v, t0, coarse, spec.dt * SIM_STRIDE)
    t_fine = np.arange(spec.warmup, total) / SIM_STRIDE
    t_coarse = np.arange(coarse)
    return np.stack([np.interp(t_fine, t_coarse, s_hist[:, i]) for i in range(len(vehicles))], axis=1)


def _add_noise(tracks: list[AgentTrack], rng: np.random.Generator) -> None:
    """Tracker-like position noise: AR(1) (rho 0.8), std 2.5 cm (3.5 cm for pedestrians)."""
    rho = 0.8
    sigma = np.array([0.035 if tr.kind == "pedestrian" else 0.025 for tr in tracks])
    steps = len(tracks[0].positions)
    e = rng.normal(0.0, 1.0, size=(steps, len(tracks), 2)) * sigma[None, :, None]
    e[1:] *= np.sqrt(1 - rho * rho)
    noise = lfilter([1.0], [1.0, -rho], e, axis=0)
    for i, tr in enumerate(tracks):
        tr.positions = tr.positions + noise[:, i]


def _route_track(veh: _Vehicle, s: np.ndarray, dt: float, rng: np.random.Generator) -> AgentTrack:
    """Recorded track of a routed vehicle: positions, heading, velocity (noise added later)."""
    clean = veh.route.position(s)
    vel = np.gradient(clean, dt, axis=0)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    slow = speed <= 0.5
    if slow.any():  # standing still: the lane direction, not the noise-free zero velocity
        tangent = veh.route.tangent(s[slow])
        heading[slow] = np.arctan2(tangent[:, 1], tangent[:, 0])
    heading = heading + rng.normal(0, 0.01, len(s))
    return AgentTrack(veh.kind, clean, heading, vel + rng.normal(0, 0.03, vel.shape), np.ones(len(s), bool))


def _static_track(kind: str, xy: np.ndarray, heading: float, steps: int,
                  rng: np.random.Generator) -> AgentTrack:
    """A parked vehicle or static object at ``xy``."""
    return AgentTrack(kind, np.tile(xy, (steps, 1)), np.full(steps, heading) + rng.normal(0, 0.01, steps),
                      rng.normal(0.0, 0.02, (steps, 2)), np.ones(steps, bool))


def _kerb_point(net: RoadNetwork, lane: int, rng: np.random.Generator,
                offset: float) -> tuple[np.ndarray, float]:
    """A point ``offset`` m right of a lane centerline, and the lane heading there."""
    line = net.lanes[lane].centerline
    k = int(rng.integers(len(line) - 1))
    u = float(rng.random())
    d = line[k + 1] - line[k]
    d = d / np.hypot(d[0], d[1])
    offset += net.lanes[lane].kerb_extra
    xy = line[k] + u * (line[k + 1] - line[k]) + offset * np.array([d[1], -d[0]])
    return xy, float(np.arctan2(d[1], d[0]))


def _pedestrians(net: RoadNetwork, lanes: np.ndarray, steps: int, dt: float,
                 rng: np.random.Generator) -> list[AgentTrack]:
    """Pedestrians walking along (a quarter standing on) the sidewalk beside each of ``lanes``."""
    n = len(lanes)
    lines = np.stack([net.lanes[l].centerline for l in lanes])  # [n, P, 2]
    k = rng.integers(lines.shape[1] - 1, size=n)
    a, c = lines[np.arange(n), k], lines[np.arange(n), k + 1]
    d = (c - a) / np.linalg.norm(c - a, axis=1, keepdims=True)
    offset = rng.uniform(4.0, 5.5, size=n) + np.array([net.lanes[l].kerb_extra for l in lanes])
    xy = a + rng.random(n)[:, None] * (c - a) + offset[:, None] * np.stack([d[:, 1], -d[:, 0]], axis=1)
    direction = np.where((rng.random(n) < 0.5)[:, None], -d, d)
    speed = np.where(rng.random(n) < 0.25, 0.0, rng.uniform(0.8, 1.6, size=n))
    t = np.arange(steps) * dt
    pos = xy[:, None] + (speed[:, None] * t)[:, :, None] * direction[:, None]
    vel = (speed[:, None] * direction)[:, None] + rng.normal(0, 0.05, (n, steps, 2))
    heading = np.arctan2(direction[:, 1], direction[:, 0])
    return [AgentTrack("pedestrian", pos[i], np.full(steps, heading[i]), vel[i], np.ones(steps, bool))
            for i in range(n)]


def _outer_road_lanes(net: RoadNetwork, lanes: np.ndarray) -> np.ndarray:
    """The kerb-side road lanes (no right neighbour, not in a junction) of ``lanes``."""
    keep = [l for l in lanes if net.lanes[l].right is None and not net.lanes[l].is_intersection
            and net.lanes[l].lane_type == "VEHICLE"]
    return np.array(keep, int)


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """[lo, hi) of the longest run of True in a non-empty-True boolean mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    best = int(np.argmax(ends - starts))
    return int(starts[best]), int(ends[best])


def _limit_visibility(tracks: list[AgentTrack], av: int, keep: set[int], rng: np.random.Generator,
                      view: tuple[np.ndarray, float] | None) -> None:
    """Sensor range around the AV (and the ``view`` disc), then random late starts / early ends.

    Each track keeps one contiguous run of observed steps; tracks in ``keep`` stay fully observed.
    """
    n, steps = len(tracks), len(tracks[av].valid)
    pos = np.stack([tr.positions for tr in tracks])  # [N, S, 2]
    near = np.sum((pos - pos[av]) ** 2, axis=2) <= rng.uniform(70.0, 130.0, size=n)[:, None] ** 2
    if view is not None:
        near &= np.sum((pos - view[0]) ** 2, axis=2) <= view[1] ** 2
    cut = rng.random((n, 2)) < 0.2
    amount = rng.integers(1, steps // 2, size=(n, 2))
    for i, tr in enumerate(tracks):
        if i in keep:
            continue
        tr.valid[:] = False
        if not near[i].any():
            continue
        lo, hi = _longest_run(near[i])
        if cut[i, 0]:
            lo = min(hi - 1, lo + int(amount[i, 0]))
        if cut[i, 1]:
            hi = max(lo + 1, hi - int(amount[i, 1]))
        tr.valid[lo:hi] = True


def _road_lanes(net: RoadNetwork, lanes: np.ndarray, lane_type: str) -> np.ndarray:
    """The lanes of ``lanes`` outside junctions with the given lane type."""
    keep = [l for l in lanes if not net.lanes[l].is_intersection and net.lanes[l].lane_type == lane_type]
    return np.array(keep, dtype=int)


def _try_scene(net: RoadNetwork, rng: np.random.Generator, spec: SceneSpec,
               approaches: np.ndarray) -> Scene | None:
    """One attempt at a scene; None if the focal vehicle could not be placed or barely moves."""
    steps, horizon = spec.num_steps, spec.num_steps * spec.dt
    focal = _spawn_focal(net, rng, spec, approaches)
    centre = focal.route.position(np.array([focal.s]))[0]
    near = net.lanes_near(centre, spec.spawn_radius)
    road = _road_lanes(net, near, "VEHICLE")
    bike = _road_lanes(net, near, "BIKE")
    near_av = np.array([l for l in net.lanes_near(centre, 35.0)
                        if not net.lanes[l].is_intersection and net.lanes[l].lane_type == "VEHICLE"], int)
    vehicles, taken = [focal], _Occupancy(centre)
    n_total = int(rng.integers(spec.agents[0], spec.agents[1] + 1))
    n_parked = int(round(n_total * rng.uniform(0.35, 0.65)))
    kinds = ["vehicle"] * (n_total - n_parked)
    if spec.vulnerable:
        kinds = ["bus" if rng.random() < 0.05 else k for k in kinds] + ["cyclist"] * int(rng.integers(0, 4))
    for attempt, kind in enumerate(["vehicle"] + kinds):
        pool = near_av if (attempt == 0 and len(near_av)) else road
        if kind == "cyclist" and len(bike):
            pool = bike
        for _ in range(6):
            veh = _spawn_mover(net, rng, pool, horizon, kind, taken)
            if veh is None:
                continue
            xy = veh.route.position(np.array([veh.s]))[0]
            if taken.free(xy, 8.0):
                vehicles.append(veh)
                taken.add(xy)
                break
        if attempt == 0 and len(vehicles) == 1:
            return None
    s_hist = _simulate(net, vehicles, spec, rng)
    tracks = [_route_track(veh, s_hist[:, i], spec.dt, rng) for i, veh in enumerate(vehicles)]
    disp = np.linalg.norm(tracks[0].positions[-1] - tracks[0].positions[0])
    if disp < 5.0:
        return None
    outer = _outer_road_lanes(net, road)
    extras = [("vehicle", n_parked, 2.8)]
    if spec.vulnerable:
        extras += [("static", int(rng.integers(2, 16)), 5.0), ("pedestrian", int(rng.integers(5, 45)), 0.0)]
    for kind, count, offset in extras:
        if kind == "pedestrian" and len(outer):
            tracks += _pedestrians(net, outer[rng.integers(len(outer), size=count)], steps, spec.dt, rng)
            continue
        for _ in range(count if len(outer) else 0):
            lane = int(rng.choice(outer))
            xy, heading = _kerb_point(net, lane, rng, offset + float(rng.uniform(-0.2, 0.2)))
            if taken.free(xy, 6.0):
                taken.add(xy)
                tracks.append(_static_track(kind, xy, heading, steps, rng))
    _add_noise(tracks, rng)
    view = None if spec.view_radius is None else (tracks[0].positions[spec.num_hist - 1], spec.view_radius)
    _limit_visibility(tracks, 1, {0, 1}, rng, view)
    return Scene(tracks=tracks, focal=0, av=1)


def simulate_scene(net: RoadNetwork, rng: np.random.Generator, spec: SceneSpec,
                   approaches: np.ndarray) -> Scene:
    """Simulate one scenario on ``net``; retries until the focal vehicle moves at least 5 m."""
    for _ in range(20):
        scene = _try_scene(net, rng, spec, approaches)
        if scene is not None:
            return scene
    raise RuntimeError("could not place a moving focal vehicle")
