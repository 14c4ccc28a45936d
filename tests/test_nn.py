"""Tests of the ProIn network (src/proin_pyg/nn) on random scenario graphs."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch_geometric.data import HeteroData
from torch_geometric.loader import DataLoader
from torch_geometric.utils import scatter, softmax

from graphs import random_scene
from proin_pyg.nn import InteractionConv, LaneConv, ProIn, ProInOutput
from proin_pyg.nn.laneconv import lane_relations, stack_relations
from proin_pyg.nn.sparse import EdgeSet, LaneAdjacency, SparseOp, spmm

HID = 32


def small_model(**kw) -> ProIn:
    torch.manual_seed(0)
    args = dict(hist_steps=20, future_steps=30, num_modes=6, hidden=HID, lane_attr_dim=4)
    args.update(kw)
    return ProIn(**args).eval()


def scene(seed: int = 0, n: int = 6, lanes: int = 60, **kw) -> HeteroData:
    return random_scene(n, lanes, seed=seed, **kw)


def permute_scene(data: HeteroData, agent_perm: torch.Tensor, lane_perm: torch.Tensor,
                  k: int) -> HeteroData:
    """Reorder agents and lanes: new node n is old node perm[n]; edges remapped and shuffled."""
    out = HeteroData()
    n, num_lanes = agent_perm.numel(), lane_perm.numel()
    mode_perm = (agent_perm[:, None] * k + torch.arange(k)).reshape(-1)
    perms = {"agent": agent_perm, "lane": lane_perm, "mode": mode_perm}
    inv = {t: torch.argsort(p) for t, p in perms.items()}
    for t in ("agent", "lane"):
        for key, val in data[t].items():
            out[t][key] = val[perms[t]] if isinstance(val, torch.Tensor) else val
    out["mode"].num_nodes = n * k
    out["mode"].agent_index = torch.arange(n).repeat_interleave(k)
    out["mode"].mode_index = torch.arange(k).repeat(n)
    g = torch.Generator().manual_seed(1)
    for (s, r, d), store in data.edge_items():
        ei = store.edge_index
        order = torch.randperm(ei.size(1), generator=g)
        out[s, r, d].edge_index = torch.stack([inv[s][ei[0]], inv[d][ei[1]]])[:, order]
        if "edge_attr" in store:
            out[s, r, d].edge_attr = store.edge_attr[order]
    assert num_lanes == data["lane"].num_nodes
    return out


def test_output_shapes_and_attention_dict():
    model = small_model(num_heads=2)
    data = scene()
    out = model(data, return_attention=True)
    assert isinstance(out, ProInOutput)
    n = data["agent"].num_nodes
    assert out.traj.shape == (2, n, 6, 30, 2)
    assert out.logits.shape == out.prob.shape == (2, n, 6)
    torch.testing.assert_close(out.prob.sum(-1), torch.ones(2, n))
    assert set(out.attention) == {"a2l", "m2a_e", "a2a", "m2a_s", "m2a_m", "m2a_m.1"}
    assert model(data).attention is None


def test_forward_does_not_mutate_input():
    data = scene()
    before = {k: v.clone() for k, v in data["agent"].items() if isinstance(v, torch.Tensor)}
    keys = set(data.edge_types)
    small_model()(data)
    assert set(data.edge_types) == keys
    for k, v in before.items():
        assert torch.equal(data["agent"][k], v)


def test_permutation_equivariance():
    model = small_model()
    data = scene(n=7, lanes=80)
    g = torch.Generator().manual_seed(0)
    ap = torch.randperm(7, generator=g)
    lp = torch.randperm(80, generator=g)
    with torch.no_grad():
        ref = model(data)
        out = model(permute_scene(data, ap, lp, 6))
    torch.testing.assert_close(out.traj, ref.traj[:, ap], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.logits, ref.logits[:, ap], atol=1e-5, rtol=1e-5)


def test_batching_does_not_change_a_scene():
    model = small_model()
    scenes = [scene(seed=s, n=3 + s, lanes=40 + 10 * s) for s in range(3)]
    batch = next(iter(DataLoader(scenes, batch_size=3)))
    with torch.no_grad():
        out = model(batch)
        ptr = batch["agent"].ptr
        for i, s in enumerate(scenes):
            single = model(s)
            torch.testing.assert_close(out.traj[:, ptr[i]:ptr[i + 1]], single.traj, atol=1e-5, rtol=0)
            torch.testing.assert_close(out.prob[:, ptr[i]:ptr[i + 1]], single.prob, atol=1e-5, rtol=0)


def test_attention_sums_to_one_per_target_and_channel():
    model = small_model()
    data = scene()
    with torch.no_grad():
        att = model(data, return_attention=True).attention
    assert att
    for name, layers in att.items():
        for ei, w in layers:
            assert w.shape == (ei.size(1), HID)
            sums = scatter(w, ei[1], 0, reduce="sum")
            has = torch.zeros(sums.size(0), dtype=torch.bool)
            has[ei[1]] = True
            torch.testing.assert_close(sums[has], torch.ones_like(sums[has]), msg=name)


def test_every_parameter_gets_a_gradient():
    model = small_model(num_agent_types=3, num_heads=2).train()
    data = scene(num_agent_types=3)
    out = model(data)
    (out.traj.square().mean() + out.logits.square().mean()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_no_nan_without_lanes_in_range_or_single_agent():
    model = small_model()
    data = scene(n=4)
    # agent 2 has no lanes in range: drop its lane->agent / lane->mode / agent->lane edges
    for key, tgt in ((("lane", "to", "agent"), lambda d: d != 2),
                     (("lane", "to", "mode"), lambda d: d // 6 != 2)):
        store = data[key]
        keep = tgt(store.edge_index[1])
        store.edge_index, store.edge_attr = store.edge_index[:, keep], store.edge_attr[keep]
    out = model(data)
    assert torch.isfinite(out.traj).all() and torch.isfinite(out.prob).all()
    one = scene(n=1)
    assert one["agent", "to", "agent"].edge_index.size(1) == 0
    out = model(one)
    assert out.traj.shape == (1, 1, 6, 30, 2) and torch.isfinite(out.traj).all()
    # missing edge types entirely
    del one["lane", "to", "mode"], one["lane", "left", "lane"], one["agent", "to", "agent"]
    assert torch.isfinite(model(one).traj).all()


def _naive_interaction(conv: InteractionConv, x_src, x_dst, ei, ea):
    """eq. 3/4 with the literal concatenation (no splitting or folding)."""
    j, i = ei
    g = conv.phi2(torch.cat([conv.w1(x_dst)[i], x_src[j], conv.phi1(ea)], 1))
    alpha = softmax(conv.phi3(g), i, num_nodes=x_dst.size(0))
    agg = scatter(alpha * conv.w3(g), i, 0, dim_size=x_dst.size(0), reduce="sum")
    return conv.w2(x_dst) + agg, alpha


@pytest.mark.parametrize("src_dim,dst_dim", [(128, 128), (24, 40)])
def test_split_phi2_matches_naive(src_dim, dst_dim):
    torch.manual_seed(0)
    conv = InteractionConv(src_dim, dst_dim, hidden=128, post="none")
    x_src, x_dst = torch.randn(30, src_dim), torch.randn(11, dst_dim)
    ei = torch.stack([torch.randint(0, 30, (200,)), torch.randint(0, 10, (200,))])  # node 10: none
    ea = torch.randn(200, 2) * 10
    ref, ref_alpha = _naive_interaction(conv, x_src, x_dst, ei, ea)
    for fast in (True, False):  # sorted-CSR path and the propagate + PyG softmax reference
        out, alpha = conv(x_src, x_dst, ei, ea, return_attention=True, fast=fast)
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(alpha, ref_alpha, atol=1e-6, rtol=1e-4)
        torch.testing.assert_close(out[10], conv.w2(x_dst[10]))  # no neighbours: a_i W2


def test_shared_edge_features_match_plain():
    torch.manual_seed(0)
    conv = InteractionConv(16, 16, hidden=32)
    k, n = 3, 5
    pair = torch.randperm(20 * n)[:40]  # distinct (lane, agent) pairs
    l2a = torch.stack([pair // n, pair % n])
    l2m = torch.stack([l2a[0].repeat_interleave(k),
                       (l2a[1] * k).repeat_interleave(k) + torch.arange(k).repeat(40)])
    perm = torch.randperm(l2m.size(1))
    l2m, attr = l2m[:, perm], (torch.randn(40, 2).repeat_interleave(k, 0))[perm]
    x_src, x_dst = torch.randn(20, 16), torch.randn(n * k, 16)
    ref = conv(x_src, x_dst, l2m, attr, fast=False)
    edges = EdgeSet(l2m, 20, n * k)
    edges.share_edge_features(edges.src * n + edges.dst // k)
    assert edges.group_first.numel() < l2m.size(1)
    # each group's edges share their source: the group's source row is every member's source
    assert torch.equal(edges.group_src.gather_index[edges.group_op.gather_index], edges.src)
    torch.testing.assert_close(conv(x_src, x_dst, l2m, attr, edges=edges), ref, atol=1e-5, rtol=1e-5)


def test_shared_edge_features_across_sources_match_plain():
    """Groups whose edges share Δd but not their source: no per-group source part."""
    torch.manual_seed(0)
    conv = InteractionConv(8, 8, hidden=16)
    ei = torch.tensor([[0, 1, 2, 3, 1, 4], [0, 0, 1, 1, 2, 2]])
    group = torch.tensor([0, 0, 1, 1, 2, 2])  # two sources per group
    attr = torch.randn(3, 2)[group]
    x_src, x_dst = torch.randn(5, 8), torch.randn(3, 8)
    ref = conv(x_src, x_dst, ei, attr, fast=False)
    edges = EdgeSet(ei, 5, 3)
    edges.share_edge_features(group[edges.perm])
    assert edges.group_src is None and edges.group_first.numel() == 3
    with pytest.raises(ValueError, match="do not share"):
        edges.gather_group_src(x_src)
    torch.testing.assert_close(conv(x_src, x_dst, ei, attr, edges=edges), ref, atol=1e-5, rtol=1e-5)


def test_softmax_stable_for_far_apart_targets(monkeypatch: pytest.MonkeyPatch):
    torch.manual_seed(0)
    conv = InteractionConv(4, 4, hidden=8, post="none")
    x_src, x_dst = torch.randn(6, 4), torch.randn(2, 4)
    ei = torch.tensor([[0, 1, 2, 3, 4, 5], [0, 0, 0, 1, 1, 1]])
    ea = torch.randn(6, 2)
    base = conv(x_src, x_dst, ei, ea)
    # push target 1's logits 500 below target 0's: softmax is shift invariant per target, so the
    # output must not change (a shared shift alone would underflow target 1 to 0)
    logit_value = conv._logit_value
    pushed = []

    def push(hid, fw, biases=True):
        logit, value = logit_value(hid, fw, biases)
        pushed.append(True)
        return logit - 500.0 * (torch.arange(logit.size(0))[:, None] >= 3), value

    monkeypatch.setattr(conv, "_logit_value", push)
    out = conv(x_src, x_dst, ei, ea)
    assert pushed and torch.isfinite(out).all()
    torch.testing.assert_close(out, base, atol=1e-5, rtol=1e-5)


def test_fast_paths_match_reference_gradients():
    torch.manual_seed(0)
    conv = InteractionConv(16, 24, hidden=32).double()
    x_src = torch.randn(30, 16, dtype=torch.double, requires_grad=True)
    x_dst = torch.randn(11, 24, dtype=torch.double, requires_grad=True)
    ei = torch.stack([torch.randint(0, 30, (120,)), torch.randint(0, 10, (120,))])
    ea = torch.randn(120, 2, dtype=torch.double) * 5
    grads = []
    for fast in (True, False):
        out = conv(x_src, x_dst, ei, ea, fast=fast)
        g = torch.autograd.grad(out.square().sum(), [x_src, x_dst, *conv.parameters()])
        grads.append(g)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)
    rels = lane_relations([1])
    lane = LaneConv(8, len(rels)).double()
    x = torch.randn(15, 8, dtype=torch.double, requires_grad=True)
    idx = stack_relations({r: torch.randint(0, 15, (2, 20)) for r in rels}, rels, 15)
    ga = torch.autograd.grad(lane(x, idx).square().sum(), [x, *lane.parameters()])
    gb = torch.autograd.grad(lane(x, idx, fast=False).square().sum(), [x, *lane.parameters()])
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b)


def test_sparse_rows_transpose_equals_dense_product():
    # M [3, 5]: M^T rows hold 0 (row 3), 1 (rows 0, 2, 4) or 2+ entries (row 1: three, one repeated)
    row = torch.tensor([0, 1, 2, 0, 1, 1, 2])
    col = torch.tensor([1, 1, 0, 4, 2, 1, 1])
    dense = torch.zeros(3, 5)
    dense.index_put_((row, col), torch.ones(7), accumulate=True)
    g = torch.randn(3, 4)
    for flag in (True, False):
        op = SparseOp(row, col, (3, 5), sparse_rows_t=flag)
        torch.testing.assert_close(op.apply_t(g), dense.t() @ g)
        torch.testing.assert_close(op.apply(torch.ones(5, 2)), dense @ torch.ones(5, 2))
    out = SparseOp(row, col, (3, 5), sparse_rows_t=True).apply_t(g.bfloat16())
    assert out.dtype == torch.float32  # half input summed in float32
    torch.testing.assert_close(out, dense.t() @ g.bfloat16().float())


@pytest.mark.parametrize("sparse_below", [0.0, 0.5, 1.01])  # all dense, mixed, all sparse
def test_laneconv_sparse_relations_match_reference(sparse_below: float):
    torch.manual_seed(0)
    rels = lane_relations([1])  # pre_1, suc_1, left, right
    lanes = 30
    eis = {"pre_1": torch.stack([torch.randperm(lanes)[:25], torch.randint(0, lanes, (25,))]),
           "suc_1": torch.stack([torch.randperm(lanes)[:28], torch.randint(0, lanes, (28,))]),
           # left: 4 source lanes, one of them with 3 targets; right: a single edge
           "left": torch.tensor([[3, 3, 3, 7, 11, 29], [0, 1, 2, 8, 12, 28]]),
           "right": torch.tensor([[5], [6]])}
    idx = stack_relations(eis, rels, lanes)
    adjacency = LaneAdjacency(idx, lanes, len(rels), sparse_below, sparse_min_rows=0)
    dense_want = {0.0: [0, 1, 2, 3], 0.5: [0, 1], 1.01: []}[sparse_below]
    assert adjacency.dense_relations == dense_want
    assert [r for r, _ in adjacency.sparse_sources] == [r for r in range(4) if r not in dense_want]
    if sparse_below == 0.5:
        torch.testing.assert_close(adjacency.sparse_sources[0][1], torch.tensor([3, 7, 11, 29]))
        # left and right would save 26 + 29 rows: not enough for sparse_min_rows=56
        few = LaneAdjacency(idx, lanes, len(rels), sparse_below, sparse_min_rows=56)
        assert few.dense_relations == [0, 1, 2, 3] and few.sparse_sources == []
    conv = LaneConv(8, len(rels)).double()
    x = torch.randn(lanes, 8, dtype=torch.double, requires_grad=True)
    out = conv(x, idx, adjacency)
    ref = conv(x, idx, fast=False)
    torch.testing.assert_close(out, ref)
    ga = torch.autograd.grad(out.square().sum(), [x, *conv.parameters()])
    gb = torch.autograd.grad(ref.square().sum(), [x, *conv.parameters()])
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b)


def test_spmm_records_a_graph_only_when_needed():
    row, col = torch.tensor([0, 0, 2]), torch.tensor([1, 3, 3])
    op = SparseOp(row, col, (3, 4))
    x = torch.randn(4, 2, requires_grad=True)
    want = torch.stack([x[1] + x[3], torch.zeros(2), x[3]]).detach()
    out = spmm(op, x)
    assert out.grad_fn is not None
    torch.testing.assert_close(out.detach(), want)
    (grad,) = torch.autograd.grad(out.sum(), x)
    torch.testing.assert_close(grad, torch.tensor([[0.0, 0], [1, 1], [0, 0], [2, 2]]))
    with torch.no_grad():
        plain = spmm(op, x)
    assert plain.grad_fn is None
    torch.testing.assert_close(plain, want)


def test_interaction_post_block_residual():
    torch.manual_seed(0)
    conv = InteractionConv(8, 16, hidden=32)
    x_dst = torch.randn(5, 16)
    empty = torch.empty(2, 0, dtype=torch.long)
    out = conv(torch.randn(3, 8), x_dst, empty, torch.empty(0, 2))
    g = conv.w2(x_dst)
    ref = F.relu(x_dst + conv.post_lin_norm(conv.post_lin(F.relu(conv.post_norm(g)))))
    torch.testing.assert_close(out, ref)


def test_laneconv_matches_per_relation_sum():
    torch.manual_seed(0)
    rels = lane_relations([1, 2])
    conv = LaneConv(16, len(rels), norm="none")
    x = torch.randn(20, 16)
    eis = {r: torch.randint(0, 20, (2, 15)) for r in rels if r != "left"}  # 'left' missing
    out = conv(x, stack_relations(eis, rels, 20))
    c = 16
    w = conv.lin.weight
    y = x @ w[:, :c].T
    for r, name in enumerate(rels):
        if name in eis:
            agg = scatter(x[eis[name][0]], eis[name][1], 0, dim_size=20, reduce="sum")
            y = y + agg @ w[:, (r + 1) * c:(r + 2) * c].T
    ref = F.relu(conv.lin2(F.relu(y)) + x)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


ABLATIONS = {
    "one_stage": dict(use_m2a_s=False, use_m2a_m=False),
    "no_m2a_m": dict(use_m2a_m=False),
    "no_m2a_s": dict(use_m2a_s=False),
    "no_a2a": dict(use_a2a=False),
    "no_m2a_e": dict(use_m2a_e=False),
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_ablation_switches(name):
    flags = ABLATIONS[name]
    full, abl = small_model(), small_model(**flags)
    stages = {"use_m2a_e": "m2a_e", "use_a2a": "a2a", "use_m2a_s": "m2a_s"}
    for flag, attr in stages.items():
        assert (getattr(abl, attr) is None) == (flag in flags)
    assert (abl.decoders[0].m2a_m is None) == ("use_m2a_m" in flags)
    n_full = sum(p.numel() for p in full.parameters())
    n_abl = sum(p.numel() for p in abl.parameters())
    assert n_abl < n_full
    # same weights for the shared modules: outputs still differ
    abl.load_state_dict(full.state_dict(), strict=False)
    data = scene()
    with torch.no_grad():
        a_out = abl(data, return_attention=True)
        f_out = full(data)
    assert not torch.allclose(a_out.traj, f_out.traj)
    absent = {stages.get(f, "m2a_m") for f in flags}
    assert not absent & set(a_out.attention)


def test_av2_preset_runs():
    model = small_model(hist_steps=50, future_steps=60, lane_attr_dim=34, num_agent_types=10,
                        dilations=[1, 2, 4, 8], m2a_layers=2)
    data = random_scene(5, 50, hist=50, fut=60, lane_attr_dim=34, dilations=(1, 2, 4, 8),
                        num_agent_types=10)
    out = model(data, return_attention=True)
    assert out.traj.shape == (1, 5, 6, 60, 2)
    assert len(out.attention["m2a_e"]) == 2


def test_repeat_targets_lists_every_edge_once_per_copy():
    ei = torch.tensor([[4, 0, 2, 1, 3], [1, 0, 1, 2, 1]])  # target 3 has no edges
    edges = EdgeSet(ei, 5, 4)
    rep, base = edges.repeat_targets(2)
    got = sorted(zip(rep.src.tolist(), rep.dst.tolist()))
    want = sorted((j, i * 2 + c) for j, i in ei.t().tolist() for c in range(2))
    assert got == want
    assert bool((rep.dst[1:] >= rep.dst[:-1]).all()) and rep.num_dst == 8
    torch.testing.assert_close(edges.src[base], rep.src)  # base points at the copied edge
    assert torch.equal(edges.dst[base] * 2 <= rep.dst, torch.ones_like(rep.dst, dtype=torch.bool))
    # group_first: one representative copy per base edge, and it is a copy of that edge
    assert torch.equal(base[rep.group_first], torch.arange(edges.num_edges))
    # group_src: the copies of an edge share its source
    assert torch.equal(rep.group_src.gather_index[base], rep.src)


def test_lane_mode_edges_built_in_model_match_materialised():
    model = small_model(num_heads=2).train()
    data = scene(n=5)
    derived = data.clone()
    del derived["lane", "to", "mode"]
    outs, grads = [], []
    for d in (data, derived):
        model.zero_grad()
        out = model(d, return_attention=True)
        (out.traj.square().mean() + out.logits.square().mean()).backward()
        outs.append(out)
        grads.append([p.grad.clone() for p in model.parameters()])
    torch.testing.assert_close(outs[1].traj, outs[0].traj, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(outs[1].logits, outs[0].logits, atol=1e-5, rtol=1e-5)
    for a, b in zip(*grads):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
    # attention: same weight for the same (lane, mode) pair
    for (ei0, w0), (ei1, w1) in zip(outs[0].attention["m2a_m"], outs[1].attention["m2a_m"]):
        key0 = ei0[0] * 10_000 + ei0[1]
        key1 = ei1[0] * 10_000 + ei1[1]
        torch.testing.assert_close(w1[torch.argsort(key1)], w0[torch.argsort(key0)],
                                   atol=1e-5, rtol=1e-4)


def test_zero_init_layer_starts_as_identity_and_learns():
    torch.manual_seed(0)
    conv = InteractionConv(8, 16, hidden=32, zero_init=True)
    x_src, x_dst = torch.randn(6, 8), torch.randn(4, 16)
    ei = torch.tensor([[0, 1, 2, 3, 4, 5], [0, 0, 1, 2, 3, 3]])
    out = conv(x_src, x_dst, ei, torch.randn(6, 2))
    torch.testing.assert_close(out, F.relu(x_dst))
    conv.reset_parameters()
    assert bool((conv.post_lin_norm.weight == 0).all())
    out = conv(x_src, x_dst, ei, torch.randn(6, 2))
    out.sum().backward()
    assert conv.post_lin_norm.weight.grad.abs().sum() > 0  # the gate itself learns
    model = ProIn(hidden=16, zero_init_residual=True)
    assert all(bool((layer.post_lin_norm.weight == 0).all())
               for block in (model.m2a_e, model.a2a, model.m2a_s, model.decoders[0].m2a_m)
               for layer in block.layers)
    assert bool((model.map_encoder.fusion.layers[0].post_lin_norm.weight == 1).all())


def test_checkpointed_stages_give_the_same_gradients():
    data = scene(n=5)
    grads, outs = [], []
    for stages in ((), ("a2l", "m2a_e", "a2a", "m2a_s", "m2a_m")):
        model = small_model(checkpoint_stages=stages).train()
        for module in model.modules():
            if isinstance(module, InteractionConv):
                module.chunk_edges = 16  # several ranges per stage on this small scene
        out = model(data, return_attention=True)
        (out.traj.square().mean() + out.logits.square().mean()).backward()
        grads.append({n: p.grad for n, p in model.named_parameters()})
        outs.append(out)
        with torch.no_grad():
            torch.testing.assert_close(model(data).traj, out.traj)
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, atol=1e-6, rtol=1e-5, msg=name)
    for stage, layers in outs[0].attention.items():
        for (ei0, w0), (ei1, w1) in zip(layers, outs[1].attention[stage]):
            assert torch.equal(ei0, ei1) and w0.size(0) > 16
            torch.testing.assert_close(w1, w0)
    with pytest.raises(ValueError, match="m2a_x"):
        ProIn(checkpoint_stages=["m2a_x"])


def test_edge_chunks_cover_every_edge_once():
    ei = torch.stack([torch.randint(0, 9, (40,)), torch.randint(0, 12, (40,))])
    edges = EdgeSet(ei, 9, 12)
    parts = edges.chunks(7)
    assert parts[0][0] == 0 and parts[-1][1] == 12 and len(parts) >= 4
    got = []
    for (t0, t1, part), nxt in zip(parts, parts[1:] + [(12, None, None)]):
        assert t1 == nxt[0]
        got += list(zip(part.src.tolist(), (part.dst + t0).tolist()))
    assert got == list(zip(edges.src.tolist(), edges.dst.tolist()))


def test_folded_weight_cache_follows_parameter_updates():
    model = small_model().eval()
    data = scene(n=4)
    with torch.no_grad():
        before = model(data).traj
        again = model(data).traj  # served from the cache
    assert torch.equal(before, again)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    out = model.train()(data)
    (out.traj.square().mean() + out.logits.square().mean()).backward()
    opt.step()  # in-place update: the cached products must be dropped
    model.eval()
    fresh = small_model().eval()
    fresh.load_state_dict(model.state_dict())
    with torch.no_grad():
        after = model(data).traj
        want = fresh(data).traj
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, want)
    with torch.inference_mode():
        torch.testing.assert_close(model(data).traj, want)


def test_bf16_autocast_matches_float32_and_keeps_float32_sums():
    """Under torch.autocast(bfloat16), as Lightning's precision="bf16-mixed" runs it: the sparse sums
    run in float32 (CPU has no half CSR kernels) and the forecasts stay within bf16 rounding."""
    data = scene(n=5)
    model = small_model(checkpoint_stages=["m2a_m"]).train()
    ref = model(data)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(data)
        edges = EdgeSet(torch.tensor([[0, 1, 2], [0, 0, 1]]), 3, 2)
        summed = edges.scatter_sum(torch.ones(3, 4, dtype=torch.bfloat16) / 3)
    assert summed.dtype == torch.float32
    torch.testing.assert_close(summed, torch.tensor([[2 / 3] * 4, [1 / 3] * 4]), rtol=0, atol=1e-2)
    scale = ref.traj.abs().max()
    assert (out.traj.float() - ref.traj).abs().max() < 0.05 * scale  # bf16 keeps ~3 digits
    (out.traj.float().square().mean() + out.logits.float().square().mean()).backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)
    # inference under autocast (cached folded weights), then plain float32 (e.g. a plot callback)
    model.eval()
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            model(data)
        torch.testing.assert_close(model(data).traj, small_model(checkpoint_stages=["m2a_m"])(data).traj)
