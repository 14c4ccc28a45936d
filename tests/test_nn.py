"""Tests of the ProIn network (src/proin_pyg/nn) on random scenario graphs."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch_geometric.data import HeteroData
from torch_geometric.loader import DataLoader
from torch_geometric.utils import scatter

from graphs import random_scene
from proin_pyg.execution import Execution
from proin_pyg.nn import InteractionConv, LaneConv, ProIn, ProInOutput
from proin_pyg.nn.kernels import set_backend
from proin_pyg.nn.laneconv import lane_relations, stack_relations

HID = 32


def small_model(kernels: str = "auto", checkpoint_stages: tuple[str, ...] = (), **kw) -> ProIn:
    torch.manual_seed(0)
    args = dict(hist_steps=20, future_steps=30, num_modes=6, hidden=HID, lane_attr_dim=4)
    args.update(kw)
    run = Execution(kernels=kernels, checkpoint_stages=list(checkpoint_stages))
    return run.apply(ProIn(**args)).eval()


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


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_permutation_equivariance(kernels):
    model = small_model(kernels=kernels)
    data = scene(n=7, lanes=80)
    g = torch.Generator().manual_seed(0)
    ap = torch.randperm(7, generator=g)
    lp = torch.randperm(80, generator=g)
    with torch.no_grad():
        ref = model(data)
        out = model(permute_scene(data, ap, lp, 6))
    torch.testing.assert_close(out.traj, ref.traj[:, ap], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.logits, ref.logits[:, ap], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_batching_does_not_change_a_scene(kernels):
    model = small_model(kernels=kernels)
    scenes = [scene(seed=s, n=3 + s, lanes=40 + 10 * s) for s in range(3)]
    batch = next(iter(DataLoader(scenes, batch_size=3)))
    with torch.no_grad():
        out = model(batch)
        ptr = batch["agent"].ptr
        for i, s in enumerate(scenes):
            single = model(s)
            torch.testing.assert_close(out.traj[:, ptr[i]:ptr[i + 1]], single.traj, atol=1e-5, rtol=0)
            torch.testing.assert_close(out.prob[:, ptr[i]:ptr[i + 1]], single.prob, atol=1e-5, rtol=0)


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_attention_sums_to_one_per_target_and_channel(kernels):
    model = small_model(kernels=kernels)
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


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_every_parameter_gets_a_gradient(kernels):
    model = small_model(num_agent_types=3, num_heads=2, kernels=kernels).train()
    data = scene(num_agent_types=3)
    out = model(data)
    (out.traj.square().mean() + out.logits.square().mean()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


@pytest.mark.parametrize("mode", ["none", "offsets", "all", True, False])
def test_detach_scores_chooses_what_eq_cls_trains(mode):
    """A loss on the scores alone (as eq:cls): ``all`` reaches only the score MLP; ``offsets``
    also the trunk through the mode features but not the trajectory MLPs; ``none`` every module."""
    data = scene()
    model = small_model(detach_scores=mode).train()
    model(data).logits.square().sum().backward()
    reached = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    traj = {n for n in reached if ".traj." in n}
    trunk = {n for n in reached if n.startswith(("agent_encoder.", "m2a_s.")) or ".branches." in n}
    assert any(".score." in n for n in reached)
    expected = {"none": (True, True), "offsets": (False, True), "all": (False, False)}
    read = {True: "all", False: "none"}.get(mode, mode)  # booleans of older configs
    assert (bool(traj), bool(trunk)) == expected[read], (sorted(traj)[:2], sorted(trunk)[:2])
    assert model.init_args["detach_scores"] == read
    # same forward values whatever is detached
    torch.manual_seed(0)
    plain = small_model()
    torch.manual_seed(0)
    other = small_model(detach_scores=mode)
    torch.testing.assert_close(plain(data).logits, other(data).logits)


def test_detach_scores_refuses_an_unknown_value():
    with pytest.raises(ValueError, match="detach_scores must be one of"):
        small_model(detach_scores="trunk")


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_no_nan_without_lanes_in_range_or_single_agent(kernels):
    model = small_model(kernels=kernels)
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


def _per_target_loop(conv: InteractionConv, x_src, x_dst, ei, ea):
    """eq. 3/4 target by target with torch.softmax over each target's edge list (independent of
    PyG's scatter and softmax)."""
    out = conv.w2(x_dst)
    alpha = torch.zeros(ei.size(1), conv.hidden)
    for i in range(x_dst.size(0)):
        e = (ei[1] == i).nonzero().flatten()
        if e.numel() == 0:
            continue
        g = conv.phi2(torch.cat([conv.w1(x_dst[i]).expand(e.numel(), -1), x_src[ei[0, e]],
                                 conv.phi1(ea[e])], 1))
        a = torch.softmax(conv.phi3(g), dim=0)
        alpha[e] = a
        out[i] = out[i] + (a * conv.w3(g)).sum(0)
    return out, alpha


def test_checkpointed_reference_layer_keeps_no_weights_after_backward():
    torch.manual_seed(0)
    conv = InteractionConv(4, 4, hidden=8, post="none", recompute=True)
    set_backend(conv, "reference")
    x_src, x_dst = torch.randn(6, 4, requires_grad=True), torch.randn(3, 4)
    ei = torch.tensor([[0, 1, 2, 3, 4, 5], [0, 0, 1, 1, 2, 2]])
    out, alpha = conv(x_src, x_dst, ei, torch.randn(6, 2), return_attention=True)
    out.sum().backward()  # recomputes message() inside the backward pass
    assert conv._alpha is None and alpha.shape == (6, 8)
    assert x_src.grad is not None and torch.isfinite(x_src.grad).all()


@pytest.mark.parametrize("kernels", ["reference", "fused"])
@pytest.mark.parametrize("src_dim,dst_dim", [(128, 128), (24, 40)])
def test_interaction_matches_per_target_loop(src_dim, dst_dim, kernels):
    torch.manual_seed(0)
    conv = InteractionConv(src_dim, dst_dim, hidden=128, post="none")
    set_backend(conv, kernels)
    x_src, x_dst = torch.randn(30, src_dim), torch.randn(11, dst_dim)
    ei = torch.stack([torch.randint(0, 30, (200,)), torch.randint(0, 10, (200,))])  # node 10: none
    ea = torch.randn(200, 2) * 10
    with torch.no_grad():
        ref, ref_alpha = _per_target_loop(conv, x_src, x_dst, ei, ea)
        out, alpha = conv(x_src, x_dst, ei, ea, return_attention=True)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(alpha, ref_alpha, atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(out[10], conv.w2(x_dst[10]))  # no neighbours: a_i W2


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_interaction_hand_computed_weights(kernels):
    """One neighbour: α = 1, so a' = g W3 + a W2; two equal neighbours: α = 1/2 each."""
    torch.manual_seed(0)
    conv = InteractionConv(4, 4, hidden=8, post="none")
    set_backend(conv, kernels)
    x_src, x_dst = torch.randn(2, 4), torch.randn(2, 4)
    ei = torch.tensor([[0, 1, 1], [0, 1, 1]])  # target 0: source 0; target 1: source 1 twice
    ea = torch.tensor([[1.0, -2.0], [0.5, 0.5], [0.5, 0.5]])
    with torch.no_grad():
        out, alpha = conv(x_src, x_dst, ei, ea, return_attention=True)
        g0 = conv.phi2(torch.cat([conv.w1(x_dst[0]), x_src[0], conv.phi1(ea[0])]))
        g1 = conv.phi2(torch.cat([conv.w1(x_dst[1]), x_src[1], conv.phi1(ea[1])]))
    torch.testing.assert_close(alpha, torch.tensor([1.0, 0.5, 0.5])[:, None].expand(3, 8))
    torch.testing.assert_close(out[0], conv.w3(g0) + conv.w2(x_dst[0]), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out[1], conv.w3(g1) + conv.w2(x_dst[1]), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_softmax_per_target_for_far_apart_targets(kernels):
    """A target whose logits are huge does not change another target's result (the softmax is
    shifted per target, not by a max over all edges)."""
    torch.manual_seed(0)
    conv = InteractionConv(4, 4, hidden=8, post="none")
    set_backend(conv, kernels)
    x_src, x_dst = torch.randn(6, 4), torch.randn(2, 4)
    ei = torch.tensor([[0, 1, 2, 3, 4, 5], [0, 0, 0, 1, 1, 1]])
    ea = torch.randn(6, 2)
    with torch.no_grad():
        base = conv(x_src, x_dst, ei, ea)
        far = x_src.clone()
        far[3:] = 1e30  # target 1's sources
        out = conv(far, x_dst, ei, ea)
    assert torch.isfinite(out[0]).all()
    torch.testing.assert_close(out[0], base[0], atol=1e-6, rtol=1e-5)


def test_interaction_post_block_residual():
    torch.manual_seed(0)
    conv = InteractionConv(8, 16, hidden=32)
    x_dst = torch.randn(5, 16)
    empty = torch.empty(2, 0, dtype=torch.long)
    out = conv(torch.randn(3, 8), x_dst, empty, torch.empty(0, 2))
    g = conv.w2(x_dst)
    ref = F.relu(x_dst + conv.post_lin_norm(conv.post_lin(F.relu(conv.post_norm(g)))))
    torch.testing.assert_close(out, ref)


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_laneconv_matches_per_relation_sum(kernels):
    torch.manual_seed(0)
    rels = lane_relations([1, 2])
    conv = LaneConv(16, len(rels), norm="none")
    set_backend(conv, kernels)
    x = torch.randn(20, 16)
    eis = {r: torch.randint(0, 20, (2, 15)) for r in rels if r != "left"}  # 'left' missing
    out = conv(x, *stack_relations(eis, rels))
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


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_lane_mode_edges_built_in_model_match_materialised(kernels):
    model = small_model(num_heads=2, kernels=kernels).train()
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


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_checkpointed_stages_give_the_same_gradients(kernels):
    data = scene(n=5)
    grads, outs = [], []
    for stages in ((), ("a2l", "m2a_e", "a2a", "m2a_s", "m2a_m")):
        model = small_model(checkpoint_stages=stages, kernels=kernels).train()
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
        Execution(checkpoint_stages=["m2a_x"])
