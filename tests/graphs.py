"""Random scenario graphs that follow docs/schema.md (for network tests and benchmarks).

Lanes are chains of 2.5 m segments laid in parallel pairs (left/right neighbours 3.5 m apart) with
random chain-to-chain successors; agents sit on lanes with realistic speeds; the interaction edges
are built exactly as the transforms describe (dynamic range, 100 m, 7 m, repeated per mode).
"""
from __future__ import annotations

import contextlib
from typing import Iterator, Sequence

import numpy as np
import scipy.sparse as sp
import pytest
import torch
from torch import Tensor
from torch_geometric.data import HeteroData

SEG_LEN = 2.5
CHAIN_LEN = 10
LANE_GAP = 3.5


def _lanes(rng: np.random.Generator, num_lanes: int) -> tuple[np.ndarray, np.ndarray, list, list]:
    """Lane segments: (start, end) [L, 2, 2], chain id [L], chains (node lists), parallel pairs."""
    extent = min(100.0, 3.0 * np.sqrt(num_lanes) + 10.0)
    segs, chain_id, chains, pairs = [], [], [], []
    c = 0
    while len(segs) < num_lanes:
        if c == 0:
            start, heading = np.array([-4 * SEG_LEN, 0.0]), 0.0
        else:
            start, heading = rng.uniform(-extent, extent, 2), rng.uniform(-np.pi, np.pi)
        curv = rng.normal(0.0, 0.03)
        for offset in (0.0, LANE_GAP):  # a lane and its left neighbour
            if len(segs) >= num_lanes:
                break
            normal = np.array([-np.sin(heading), np.cos(heading)])
            p, h, nodes = start + offset * normal, heading, []
            for _ in range(min(CHAIN_LEN, num_lanes - len(segs))):
                q = p + SEG_LEN * np.array([np.cos(h), np.sin(h)])
                nodes.append(len(segs))
                segs.append((p, q))
                chain_id.append(len(chains))
                p, h = q, h + curv
            chains.append(nodes)
        if len(chains) % 2 == 0 and len(chains[-1]) and len(chains[-2]):
            pairs.append((chains[-2], chains[-1]))
        c += 1
    return np.asarray(segs, dtype=np.float64), np.asarray(chain_id), chains, pairs


def _dilated(adj: sp.csr_matrix, d: int) -> np.ndarray:
    """[2, E] (source, target) pairs with source exactly reachable in d predecessor hops."""
    m = adj.copy()
    for _ in range(d - 1):
        m = (m @ adj).astype(bool).astype(np.int64)
    m = m.tocoo()
    keep = m.row != m.col
    return np.stack([m.row[keep], m.col[keep]])


def _radius_edges(src: np.ndarray, dst: np.ndarray, radius: np.ndarray | float,
                  centre: np.ndarray | None = None, self_loops: bool = True) -> np.ndarray:
    """[2, E] pairs (j, i) with ‖src_j − centre_i‖ <= radius_i (centre defaults to dst)."""
    centre = dst if centre is None else centre
    dist = np.linalg.norm(src[:, None] - centre[None], axis=-1)  # [Ns, Nd]
    mask = dist <= np.broadcast_to(np.asarray(radius), (len(dst),))[None]
    if not self_loops:
        np.fill_diagonal(mask, False)
    j, i = np.nonzero(mask)
    return np.stack([j, i])


def _t(a: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)


def random_scene(num_agents: int, num_lanes: int, hist: int = 20, fut: int = 30, num_modes: int = 6,
                 lane_attr_dim: int = 4, dilations: Sequence[int] = (1, 2, 4),
                 num_agent_types: int = 0, seed: int = 0) -> HeteroData:
    """Build one random scenario graph following docs/schema.md (agent 0 is focal, at the origin).

    Args:
        num_agents: N >= 1.
        num_lanes: L >= 1 lane nodes.
        hist, fut: T and F.
        num_modes: K mode nodes per agent.
        lane_attr_dim: A binary attribute columns.
        dilations: pre_d / suc_d relations to build.
        num_agent_types: types drawn from ``range(num_agent_types)`` (all 0 when 0).
        seed: RNG seed.
    """
    rng = np.random.default_rng(seed)
    segs, chain_id, chains, pairs = _lanes(rng, num_lanes)
    lane_pos = segs.mean(1)
    data = HeteroData()
    data.scenario_id = f"random-{seed}"
    data.city = "RND"
    data.origin = torch.zeros(1, 2)
    data.rotation = torch.eye(2)[None]

    attrs = (rng.random((num_lanes, lane_attr_dim)) < 0.3).astype(np.float64)
    data["lane"].x = _t(np.concatenate([segs[:, 1] - segs[:, 0], lane_pos, attrs], 1))
    data["lane"].pos = _t(lane_pos)
    data["lane"].lane_id = _t(chain_id, torch.long)

    # predecessor adjacency: adj[src, dst] = 1 if src directly precedes dst
    src, dst = [], []
    for nodes in chains:
        src += nodes[:-1]
        dst += nodes[1:]
    for nodes in chains:
        if rng.random() < 0.5 and len(chains) > 1:
            other = chains[rng.integers(len(chains))]
            if other is not nodes:
                src.append(nodes[-1])
                dst.append(other[0])
    adj = sp.csr_matrix((np.ones(len(src), dtype=np.int64), (src, dst)),
                        shape=(num_lanes, num_lanes))
    for d in dilations:
        pre = _dilated(adj, d)
        data["lane", f"pre_{d}", "lane"].edge_index = _t(pre, torch.long)
        data["lane", f"suc_{d}", "lane"].edge_index = _t(pre[::-1], torch.long)
    left, right = [], []
    for a_nodes, b_nodes in pairs:  # b is the left neighbour of a
        for u, v in zip(a_nodes, b_nodes):
            left.append((v, u))
            right.append((u, v))
    for name, pairs_ in (("left", left), ("right", right)):
        ei = np.asarray(pairs_, dtype=np.int64).reshape(-1, 2).T
        data["lane", name, "lane"].edge_index = _t(ei, torch.long)

    # agents: on random lane nodes, moving along the lane
    n, t_steps = num_agents, hist
    pos = np.zeros((n, 2))
    disp = np.zeros((n, 2))
    disp[0] = (1.0, 0.0)  # focal: 10 m/s along x
    if n > 1:
        on = rng.integers(num_lanes, size=n - 1)
        d_lane = segs[on, 1] - segs[on, 0]
        heading = d_lane / np.linalg.norm(d_lane, axis=1, keepdims=True)
        speed = np.where(rng.random(n - 1) < 0.3, 0.0, rng.uniform(0.2, 1.5, n - 1))
        pos[1:] = lane_pos[on] + rng.normal(0, 0.5, (n - 1, 2))
        disp[1:] = heading * speed[:, None]
    steps = np.arange(t_steps) - (t_steps - 1)  # ..., -1, 0
    hist_pos = pos[:, None] + steps[None, :, None] * disp[:, None] + rng.normal(0, 0.02, (n, t_steps, 2))
    hist_pos[:, -1] = pos
    valid = np.ones((n, t_steps), dtype=bool)
    for i in range(1, n):
        if rng.random() < 0.3:
            valid[i, : rng.integers(1, t_steps - 1)] = False
    x = np.zeros((n, t_steps, 3))
    both = valid[:, 1:] & valid[:, :-1]
    x[:, 1:, :2] = np.where(both[..., None], hist_pos[:, 1:] - hist_pos[:, :-1], 0.0)
    x[:, :, 2] = valid
    fut_steps = np.arange(1, fut + 1)
    y = pos[:, None] + fut_steps[None, :, None] * disp[:, None] + rng.normal(0, 0.1, (n, fut, 2))
    y_valid = np.ones((n, fut), dtype=bool)
    for i in range(1, n):
        if rng.random() < 0.2:
            y_valid[i, rng.integers(1, fut):] = False
    agent = data["agent"]
    agent.x = _t(x)
    agent.pos = _t(pos)
    agent.y = _t(y)
    agent.y_valid = _t(y_valid, torch.bool)
    agent.is_focal = _t(np.arange(n) == 0, torch.bool)
    agent.is_scored = agent.is_focal.clone()
    agent.type = (torch.from_numpy(rng.integers(num_agent_types, size=n)) if num_agent_types > 0
                  else torch.zeros(n, dtype=torch.long))
    agent.track_id = [f"track-{i}" for i in range(n)]

    pos32, lane32 = pos.astype(np.float32), lane_pos.astype(np.float32)
    dyn = 25.0 * x[:, -1, :2]
    l2a = _radius_edges(lane32, pos32, np.linalg.norm(dyn, axis=1) + 6.0, centre=pos32 + dyn)
    a2a = _radius_edges(pos32, pos32, 100.0, self_loops=False)
    a2l = _radius_edges(pos32, lane32, 7.0)
    for key, ei, sp_, dp in ((("lane", "to", "agent"), l2a, lane32, pos32),
                             (("agent", "to", "agent"), a2a, pos32, pos32),
                             (("agent", "to", "lane"), a2l, pos32, lane32)):
        data[key].edge_index = _t(ei, torch.long)
        data[key].edge_attr = _t(sp_[ei[0]] - dp[ei[1]])

    k = num_modes
    data["mode"].num_nodes = n * k
    data["mode"].agent_index = torch.arange(n).repeat_interleave(k)
    data["mode"].mode_index = torch.arange(k).repeat(n)
    l2a_t = data["lane", "to", "agent"].edge_index
    l2m = torch.stack([l2a_t[0].repeat_interleave(k),
                       (l2a_t[1] * k).repeat_interleave(k) + torch.arange(k).repeat(l2a_t.size(1))])
    data["lane", "to", "mode"].edge_index = l2m
    data["lane", "to", "mode"].edge_attr = data["lane", "to", "agent"].edge_attr.repeat_interleave(k, 0)
    return data


def assert_graph_equal(a, b) -> None:
    """Same stores, attribute names (in order), dtypes and values."""
    assert type(a) is type(b)
    assert a.node_types == b.node_types and a.edge_types == b.edge_types
    for sa, sb in zip(a.stores, b.stores):
        assert list(sa.keys()) == list(sb.keys()), (sa._key, sa.keys(), sb.keys())
        for key in sa.keys():
            va, vb = sa[key], sb[key]
            if isinstance(va, Tensor):
                assert va.dtype == vb.dtype and va.shape == vb.shape, (sa._key, key)
                assert torch.equal(va, vb), (sa._key, key)
            else:
                assert type(va) is type(vb) and va == vb, (sa._key, key)


def _cpu_runs_bf16_lstm() -> bool:
    """Whether oneDNN can build a bfloat16 LSTM on this CPU (CPUs without AVX-512 cannot:
    'could not create a primitive descriptor for the LSTM')."""
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            torch.nn.LSTM(4, 4, batch_first=True)(torch.randn(1, 2, 4))
        return True
    except RuntimeError:
        return False


needs_cpu_bf16_lstm = pytest.mark.skipif(not _cpu_runs_bf16_lstm(),
                                         reason="this CPU's oneDNN has no bfloat16 LSTM (no AVX-512)")


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run the block on one intra-op thread (sums in one order: bit-exact fingerprints and recorded
    trainings), restoring the thread count after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
