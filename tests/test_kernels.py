"""The two implementations of the network's layers (``Execution(kernels=...)``): the reference PyG
layers and the fused kernels agree in outputs and gradients, hold the same parameters, and a
scene's forecast never depends on the other scenes of its batch. Runs on every available device."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import pytest
import torch
from torch_geometric.data import HeteroData
from torch_geometric.loader import DataLoader

from graphs import needs_cpu_bf16_lstm, random_scene
from proin_pyg.execution import Execution
from proin_pyg.nn import InteractionBlock, InteractionConv, LaneConv, ProIn
from proin_pyg.nn.interaction import repeat_targets
from proin_pyg.nn.kernels import (FusedInteractionBlock, FusedInteractionConv, FusedLaneConv,
                                  FusedLaneConvs, backend_of, interaction_block, lane_conv,
                                  set_backend)
from proin_pyg.nn.kernels.laneconv import adjacency
from proin_pyg.nn.kernels.sparse import EdgeSet, LaneAdjacency, SparseOp, shared_edge_set, spmm
from proin_pyg.nn.laneconv import lane_relations, stack_relations

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
AV1_NET = dict(hist_steps=20, future_steps=30, lane_attr_dim=4, dilations=[1, 2, 4])
AV2_NET = dict(hist_steps=50, future_steps=60, lane_attr_dim=34, dilations=[1, 2, 4, 8],
               num_agent_types=10, m2a_layers=2)



def _model(kernels: str, device: str, checkpoint_stages: tuple[str, ...] = (), **kw) -> ProIn:
    torch.manual_seed(0)
    run = Execution(kernels=kernels, checkpoint_stages=list(checkpoint_stages))
    return run.apply(ProIn(**{**dict(hidden=32), **kw})).to(device)


def _run(model: ProIn, data: HeteroData) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    model.train()
    model.zero_grad()
    out = model(data)
    (out.traj.square().mean() + out.logits.square().mean()).backward()
    return out.traj.detach(), out.logits.detach(), {n: p.grad for n, p in model.named_parameters()}


def _assert_same(ref, fused, rtol: float = 1e-4, grad_tol: float = 1e-5) -> None:
    """Outputs and gradients equal up to ``rtol`` and ``grad_tol`` × each gradient's largest entry."""
    for a, b in zip(ref[:2], fused[:2]):
        torch.testing.assert_close(b.to(a.dtype), a, rtol=rtol, atol=rtol * float(a.abs().max()))
    assert ref[2].keys() == fused[2].keys()
    for name, g in ref[2].items():
        torch.testing.assert_close(fused[2][name].to(g.dtype), g, rtol=grad_tol * 100,
                                   atol=grad_tol * float(g.abs().max()) + 1e-12, msg=name)


def _double(data: HeteroData) -> HeteroData:
    out = data.clone()
    for store in out.stores:
        for key, value in store.items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                store[key] = value.double()
    return out


def _real_scenes(av1_root: Path, av2_root: Path, which: str, count: int) -> list[HeteroData]:
    from proin_pyg.data.scene import build_av1_scene, build_av2_scene
    from proin_pyg.data.transforms import InteractionGraph

    transform = InteractionGraph()
    if which == "av1":
        files = sorted(av1_root.glob("*/*.csv")) + sorted(av1_root.glob("*/data/*.csv"))
        return [transform(build_av1_scene(f, av1_root / "map_files")) for f in files[:count]]
    folders = sorted(p for p in (av2_root / "train").iterdir() if p.is_dir())
    return [transform(build_av2_scene(f)) for f in folders[:count]]


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("which", ["av1", "av2"])
def test_reference_and_fused_agree_on_real_scenes(av1_root: Path, av2_root: Path, which: str,
                                                  device: str):
    scenes = _real_scenes(av1_root, av2_root, which, 2)
    assert "mode" not in scenes[0].node_types or ("lane", "to", "mode") not in scenes[0].edge_types
    batch = next(iter(DataLoader(scenes, batch_size=len(scenes)))).to(device)
    net = dict(AV1_NET if which == "av1" else AV2_NET, hidden=128, zero_init_residual=False)
    # the same function: in float64 the two backends agree to 1e-9
    exact = _run(_model("reference", device, **net).double(), _double(batch))
    _assert_same(exact, _run(_model("fused", device, **net).double(), _double(batch)), 1e-9, 1e-9)
    # in float32 each is as close to it as float32 allows (LayerNorm backward on nearly constant
    # per-edge rows amplifies rounding: up to ~6e-3 of a gradient's largest entry, in both)
    for kernels in ("reference", "fused"):
        _assert_same(exact, _run(_model(kernels, device, **net), batch), 1e-4, 2e-2)
    # and one scene alone, as inference runs it
    single = scenes[0].to(device)
    with torch.no_grad():
        a = _model("reference", device, **net).eval()(single).traj
        b = _model("fused", device, **net).eval()(single).traj
    torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5 * float(a.abs().max()))


@pytest.mark.parametrize("device", DEVICES)
def test_reference_and_fused_agree_with_materialised_mode_edges_and_checkpointing(device: str):
    data = random_scene(6, 70).to(device)  # carries ('lane', 'to', 'mode') edges
    for kw in (dict(num_heads=2), dict(checkpoint_stages=["a2l", "m2a_e", "a2a", "m2a_s", "m2a_m"])):
        models = [_model(k, device, **kw) for k in ("reference", "fused")]
        for m in models:
            for mod in m.modules():
                if isinstance(mod, InteractionConv):
                    mod.chunk_edges = 64  # several ranges per stage in the fused kernels
        _assert_same(_run(models[0], data), _run(models[1], data))


def test_state_dict_is_shared_between_backends():
    data = random_scene(5, 50)
    ref = Execution(kernels="reference").apply(ProIn(hidden=16)).eval()
    fused = Execution(kernels="fused").apply(ProIn(hidden=16)).eval()
    assert list(ref.state_dict()) == list(fused.state_dict())
    fused.load_state_dict(ref.state_dict())  # strict: same keys, same shapes
    with torch.no_grad():
        torch.testing.assert_close(fused(data).traj, ref(data).traj, rtol=1e-4, atol=1e-4)
    assert fused.kernels == "fused" and "kernels" not in fused.init_args  # how it runs, not what it is
    twins = (FusedInteractionConv, FusedInteractionBlock, FusedLaneConv, FusedLaneConvs)
    assert not any(isinstance(m, twins) for m in ref.modules())
    classes = [type(m) for m in fused.modules()]
    assert {c for c in classes if c in twins} == set(twins)  # every layer kind has its twin
    ref.set_kernels("fused")
    assert [type(m) for m in ref.modules()] == classes
    assert all(backend_of(m) == "fused" for m in ref.modules() if isinstance(m, twins))
    ref.set_kernels("auto")
    assert all(backend_of(m) == "auto" for m in ref.modules() if isinstance(m, twins))
    ref.set_kernels("reference")  # and back: the reference classes, no backend left behind
    assert not any(isinstance(m, twins) or "backend" in vars(m) for m in ref.modules())
    assert list(ref.state_dict()) == list(fused.state_dict())
    with pytest.raises(ValueError, match="kernels"):
        Execution(kernels="fast")


def test_old_checkpoint_with_phi3_bias_loads():
    model = ProIn(hidden=16)
    state = model.state_dict()
    key = "m2a_e.layers.0.phi3.lin2.weight"
    state[key.replace("weight", "bias")] = torch.ones(16)  # as written before the bias was dropped
    model.load_state_dict(state)


def test_resuming_training_from_a_checkpoint_with_phi3_bias_is_refused_by_name():
    from types import SimpleNamespace

    from proin_pyg.module import ProInModule

    module = ProInModule(ProIn(hidden=16))
    state = {f"model.{k}": v for k, v in module.model.state_dict().items()}
    state["model.m2a_e.layers.0.phi3.lin2.bias"] = torch.ones(16)
    ckpt = {"state_dict": state, "optimizer_states": [{"state": {}, "param_groups": []}],
            "proin_network": {"init_args": module.model.init_args}}
    for fn, refused in (("fit", True), ("test", False), ("predict", False)):
        module._trainer = SimpleNamespace(state=SimpleNamespace(fn=fn))
        if refused:
            with pytest.raises(ValueError, match="phi3.lin2.bias.*cannot resume"):
                module.on_load_checkpoint(ckpt)
        else:
            module.on_load_checkpoint(ckpt)  # weights only: loads


def test_reference_forward_goes_through_propagate(monkeypatch: pytest.MonkeyPatch):
    calls: list[str] = []
    for cls in (InteractionConv, LaneConv):
        original = cls.propagate

        def spy(self, *args, _original=original, _name=cls.__name__, **kwargs):
            calls.append(_name)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(cls, "propagate", spy)
    data = random_scene(4, 40)
    model = Execution(kernels="reference").apply(ProIn(hidden=16))
    model(data)
    layers = sum(isinstance(m, InteractionConv) for m in model.modules())
    assert calls.count("InteractionConv") == layers and calls.count("LaneConv") == 3
    calls.clear()
    Execution(kernels="fused").apply(ProIn(hidden=16))(data)
    assert calls == []


def _extreme(data: HeteroData) -> HeteroData:
    """A copy with huge but finite float32 inputs everywhere."""
    out = data.clone()
    for store in out.node_stores + out.edge_stores:
        for key, value in store.items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                store[key] = torch.full_like(value, 1e30)
    return out


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_a_scene_does_not_depend_on_the_others_in_its_batch(kernels: str, device: str):
    scene = random_scene(5, 60, seed=1)
    del scene["lane", "to", "mode"], scene["mode"]  # as InteractionGraph builds scenes
    other = _extreme(random_scene(7, 80, seed=2))
    del other["lane", "to", "mode"], other["mode"]
    model = _model(kernels, device).eval()
    with torch.no_grad():
        alone = model(scene.to(device))
        for scenes, at in (([scene, other], 0), ([other, scene], 1)):
            batch = next(iter(DataLoader(scenes, batch_size=2))).to(device)
            out = model(batch)
            ptr = batch["agent"].ptr
            got = out.traj[:, ptr[at]:ptr[at + 1]]
            assert torch.isfinite(got).all()
            torch.testing.assert_close(got, alone.traj, rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(out.prob[:, ptr[at]:ptr[at + 1]], alone.prob, rtol=1e-5,
                                       atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("chunk_edges", [None, 50])  # copies as column blocks; repeated edges, recomputed
def test_fused_block_with_copies_matches_reference_on_repeated_edges(device: str, chunk_edges: Optional[int]):
    torch.manual_seed(0)
    options = {} if chunk_edges is None else dict(recompute=True, chunk_edges=chunk_edges)
    block = InteractionBlock(2, 16, 24, hidden=32, **options).double().to(device)
    k, n, lanes = 3, 5, 20
    pair = torch.randperm(lanes * n)[:40]  # distinct (lane, agent) pairs; agent 4 may have none
    ei = torch.stack([pair // n, pair % n]).to(device)
    attr = torch.randn(40, 2, dtype=torch.double, device=device)
    x_src = torch.randn(lanes, 16, dtype=torch.double, device=device, requires_grad=True)
    x_dst = torch.randn(n * k, 24, dtype=torch.double, device=device, requires_grad=True)
    ref, ref_w = block(x_src, x_dst, *repeat_targets(ei, attr, k), True)  # plain repeated edges
    out, w = interaction_block(block.layers, x_src, x_dst, ei, attr, True, k)
    torch.testing.assert_close(out, ref)
    for a, b in zip(w, ref_w):
        torch.testing.assert_close(a, b)
    ga = torch.autograd.grad(out.square().sum(), [x_src, x_dst, *block.parameters()])
    gb = torch.autograd.grad(ref.square().sum(), [x_src, x_dst, *block.parameters()])
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("sparse_below", [0.0, 0.5, 1.01])  # all dense, mixed, all sparse
def test_fused_laneconv_sparse_relations_match_reference(sparse_below: float, device: str):
    torch.manual_seed(0)
    rels = lane_relations([1])  # pre_1, suc_1, left, right
    lanes = 30
    eis = {"pre_1": torch.stack([torch.randperm(lanes)[:25], torch.randint(0, lanes, (25,))]),
           "suc_1": torch.stack([torch.randperm(lanes)[:28], torch.randint(0, lanes, (28,))]),
           # left: 4 source lanes, one of them with 3 targets; right: a single edge
           "left": torch.tensor([[3, 3, 3, 7, 11, 29], [0, 1, 2, 8, 12, 28]]),
           "right": torch.tensor([[5], [6]])}
    ei, et = (t.to(device) for t in stack_relations(eis, rels))
    stacked = torch.stack([ei[0], ei[1] * len(rels) + et])
    adj = LaneAdjacency(stacked, lanes, len(rels), sparse_below, sparse_min_rows=0)
    dense_want = {0.0: [0, 1, 2, 3], 0.5: [0, 1], 1.01: []}[sparse_below]
    assert adj.dense_relations == dense_want
    assert [r for r, _ in adj.sparse_sources] == [r for r in range(4) if r not in dense_want]
    if sparse_below == 0.5:
        assert adj.sparse_sources[0][1].tolist() == [3, 7, 11, 29]
        # left and right would save 26 + 29 rows: not enough for sparse_min_rows=56
        few = LaneAdjacency(stacked, lanes, len(rels), sparse_below, sparse_min_rows=56)
        assert few.dense_relations == [0, 1, 2, 3] and few.sparse_sources == []
    conv = LaneConv(8, len(rels)).double().to(device)
    x = torch.randn(lanes, 8, dtype=torch.double, device=device, requires_grad=True)
    out = conv.fuse_block(lane_conv(conv, x, ei, et, adj), x)
    ref = conv(x, ei, et)
    torch.testing.assert_close(out, ref)
    ga = torch.autograd.grad(out.square().sum(), [x, *conv.parameters()])
    gb = torch.autograd.grad(ref.square().sum(), [x, *conv.parameters()])
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b)
    assert adjacency(x, ei, et, len(rels)).dense_relations  # the default thresholds: some dense


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("num_dst, num_edges", [(11, 120), (40, 25)])  # fewer edges than targets: per edge
def test_fused_layers_match_reference_gradients_in_float64(device: str, num_dst: int, num_edges: int):
    torch.manual_seed(0)
    conv = InteractionConv(16, 24, hidden=32).double().to(device)
    x_src = torch.randn(30, 16, dtype=torch.double, device=device, requires_grad=True)
    x_dst = torch.randn(num_dst, 24, dtype=torch.double, device=device, requires_grad=True)
    ei = torch.stack([torch.randint(0, 30, (num_edges,)), torch.randint(0, num_dst - 1, (num_edges,))]).to(device)
    ea = torch.randn(num_edges, 2, dtype=torch.double, device=device) * 5
    grads, outs = [], []
    for kernels in ("fused", "reference"):
        set_backend(conv, kernels)
        out, alpha = conv(x_src, x_dst, ei, ea, return_attention=True)
        outs.append((out, alpha))
        grads.append(torch.autograd.grad(out.square().sum(), [x_src, x_dst, *conv.parameters()]))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    torch.testing.assert_close(outs[0][1], outs[1][1])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_parameter_edits_in_place_are_seen_by_both_backends():
    """An optimizer step, and an EMA / SWA callback writing p.data in place (which bumps no
    version counter), change the weights: the next inference call must use the new ones (the
    fused kernels cache their folded weight products between inference calls)."""
    data = random_scene(4, 40)
    for kernels in ("reference", "fused"):
        model = _model(kernels, "cpu").eval()
        with torch.no_grad():
            before = model(data).traj
            torch.testing.assert_close(model(data).traj, before, rtol=0, atol=0)  # cached
        opt = torch.optim.SGD(model.parameters(), lr=0.1)
        out = model.train()(data)
        (out.traj.square().mean() + out.logits.square().mean()).backward()
        opt.step()
        model.eval()
        with torch.no_grad():
            stepped = model(data).traj
            for p in model.parameters():
                p.data.mul_(0.9)
            edited = model(data).traj
            fresh = _model(kernels, "cpu").eval()
            fresh.load_state_dict(model.state_dict())
            torch.testing.assert_close(edited, fresh(data).traj)
        with torch.inference_mode():
            torch.testing.assert_close(model(data).traj, edited)
        assert not torch.allclose(stepped, before) and not torch.allclose(edited, stepped)


@pytest.mark.slow
def test_torch_compile_of_the_reference_model_runs_inference():
    data = random_scene(3, 30)
    del data["lane", "to", "mode"], data["mode"]
    model = Execution(kernels="reference").apply(ProIn(hidden=16, laneconv_layers=1)).eval()
    # aot_eager: dynamo's graph capture and AOT autograd without inductor's C++ build (seconds,
    # not a minute); `python -m bench` measures the inductor compile
    compiled = torch.compile(model, dynamic=True, backend="aot_eager")
    with torch.no_grad():
        want = model(data).traj
        got = compiled(data).traj
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


@needs_cpu_bf16_lstm
def test_bf16_autocast_on_cpu_keeps_float32_sums_in_the_fused_kernels():
    """Under torch.autocast(bfloat16), as Lightning's precision="bf16-mixed" runs it: the CPU
    sparse sums run in float32 (CPU has no half CSR kernels), forecasts within bf16 rounding."""
    data = random_scene(5, 60)
    model = _model("fused", "cpu", checkpoint_stages=["m2a_m"]).train()
    ref = model(data)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(data)
        edges = EdgeSet(torch.tensor([[0, 1, 2], [0, 0, 1]]), 3, 2)
        summed = edges.scatter_sum(torch.ones(3, 4, dtype=torch.bfloat16) / 3)
    assert summed.dtype == torch.float32
    torch.testing.assert_close(summed, torch.tensor([[2 / 3] * 4, [1 / 3] * 4]), rtol=0, atol=1e-2)
    assert (out.traj.float() - ref.traj).abs().max() < 0.05 * ref.traj.abs().max()
    (out.traj.float().square().mean() + out.logits.float().square().mean()).backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 and torch.isfinite(p.grad).all()
               for p in model.parameters())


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
    assert out.dtype == torch.float32  # half input summed in float32 on the CPU
    torch.testing.assert_close(out, dense.t() @ g.bfloat16().float())


def test_index_sums_of_small_edge_sets_equal_the_csr_products(monkeypatch: pytest.MonkeyPatch):
    """A target-sorted scatter (and the gather's backward) of up to INDEX_SUM_MAX_ROWS edges runs
    as index_add_: the same values and gradients as the CSR products, half input summed in float32."""
    from proin_pyg.nn.kernels import sparse

    ei = torch.stack([torch.randint(0, 6, (40,)), torch.randint(0, 9, (40,))])
    ei[1, ei[1] == 4] = 5  # a target without edges
    x, g = torch.randn(40, 3, requires_grad=True), torch.randn(9, 3, requires_grad=True)
    results = []
    for limit in (0, sparse.INDEX_SUM_MAX_ROWS):
        monkeypatch.setattr(sparse, "INDEX_SUM_MAX_ROWS", limit)
        edges = EdgeSet(ei, 6, 9)
        out = edges.scatter_sum(x) + edges.gather_dst(g).sum(0)
        results.append((out, *torch.autograd.grad(out.square().sum(), (x, g)),
                        edges.scatter_sum(x.detach().bfloat16())))
    for base, small in zip(*results):
        torch.testing.assert_close(small, base, rtol=0, atol=0)
    assert results[1][3].dtype == torch.float32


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


def test_repeat_targets_lists_every_edge_once_per_copy():
    ei = torch.tensor([[4, 0, 2, 1, 3], [1, 0, 1, 2, 1]])  # target 3 has no edges
    edges = EdgeSet(ei, 5, 4)
    rep, base = edges.repeat_targets(2)
    got = sorted(zip(rep.src.tolist(), rep.dst.tolist()))
    want = sorted((j, i * 2 + c) for j, i in ei.t().tolist() for c in range(2))
    assert got == want
    assert bool((rep.dst[1:] >= rep.dst[:-1]).all()) and rep.num_dst == 8
    torch.testing.assert_close(edges.src[base], rep.src)  # base points at the copied edge
    assert torch.equal(rep.group_src.gather_index[base], rep.src)  # copies keep their source
    # the plain version, edge-major
    plain, attr = repeat_targets(ei, torch.arange(5.0)[:, None], 2)
    assert plain.t().tolist() == [[j, i * 2 + c] for j, i in ei.t().tolist() for c in range(2)]
    assert attr.flatten().tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]


def test_a_shared_edge_set_is_reused_only_for_the_same_unchanged_tensor():
    ei = torch.tensor([[0, 1, 2, 3], [1, 0, 1, 0]])
    first = shared_edge_set(ei, 4, 2)
    assert shared_edge_set(ei, 4, 2) is first  # same tensor, same values, same node counts
    assert shared_edge_set(ei, 4, 3) is not first  # other node counts
    assert shared_edge_set(ei.clone(), 4, 2) is not first  # equal values, another tensor
    with torch.inference_mode():  # its tensors could not be saved for a backward pass outside
        assert shared_edge_set(ei, 4, 2) is not first
    ei[1, 0] = 0  # edited in place: the edges into target 0 are now 0, 1 and 3
    edited = shared_edge_set(ei, 4, 2)
    assert edited is not first
    assert edited.ptr.tolist() == [0, 3, 4] and edited.src.tolist() == [0, 1, 3, 2]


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


@pytest.mark.slow
def test_cli_fit_and_test_with_reference_kernels(generated_root: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch):
    """``execution.kernels: reference`` from the command line trains and tests end to end."""
    import json

    from proin_pyg.cli import main

    monkeypatch.chdir(tmp_path)
    conf = Path(__file__).resolve().parents[1] / "conf" / "demo.yaml"
    main(["fit", "-c", str(conf), "--data.init_args.root", str(generated_root),
          "--data.init_args.num_scenes", "40", "--data.init_args.seed", "3",
          "--data.init_args.batch_size", "4", "--data.init_args.num_workers", "0",
          "--model.init_args.model.init_args.hidden", "16",
          "--execution.kernels", "reference",
          "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2",
          "--trainer.limit_val_batches", "1", "--trainer.enable_progress_bar", "false"])
    run = tmp_path / "runs" / "demo"
    assert (run / "checkpoints" / "last.ckpt").is_file()
    metrics = json.loads(next(run.glob("logs/version_*/test_metrics.json")).read_text())
    assert metrics["test_minFDE_6"] == metrics["test_minFDE_6"]  # present and not NaN


@pytest.mark.parametrize("device", DEVICES)
def test_reference_training_step_does_not_synchronise_with_the_host(device: str,
                                                                   monkeypatch: pytest.MonkeyPatch):
    """No ``.item()``, ``bool()``, ``int()``, ``.tolist()`` or ``nonzero`` on tensors in the
    reference network's forward and backward (on CUDA also every implicit sync, via
    ``torch.cuda.set_sync_debug_mode``)."""
    data = random_scene(5, 60)
    del data["lane", "to", "mode"], data["mode"]
    data = data.to(device)
    model = _model("reference", device, checkpoint_stages=["m2a_m"]).train()

    def forbidden(name: str):
        def call(self, *args, **kwargs):
            raise AssertionError(f"host sync in the reference path: Tensor.{name}")
        return call

    for name in ("item", "tolist", "__bool__", "__int__", "__float__", "nonzero"):
        monkeypatch.setattr(torch.Tensor, name, forbidden(name))
    if device == "cuda":
        torch.cuda.set_sync_debug_mode("error")
    try:
        out = model(data)
        (out.traj.square().mean() + out.logits.square().mean()).backward()
    finally:
        if device == "cuda":
            torch.cuda.set_sync_debug_mode(0)
        monkeypatch.undo()
    assert all(p.grad is not None for p in model.parameters())


@pytest.mark.parametrize("device", [pytest.param(d, marks=needs_cpu_bf16_lstm) if d == "cpu" else d
                                    for d in DEVICES])
def test_bf16_autocast_runs_the_reference(device: str):
    """The reference under bf16 autocast keeps autocast's dtypes (no float32 forcing) and stays
    within bf16 rounding of float32."""
    data = random_scene(5, 60)
    del data["lane", "to", "mode"], data["mode"]
    data = data.to(device)
    model = _model("reference", device).train()
    ref = model(data)
    with torch.autocast(device, dtype=torch.bfloat16):
        out = model(data)
        conv = model.m2a_e.layers[0]
        x = torch.randn(4, 32, device=device)
        msg = conv.attend(x, x, torch.tensor([[0, 1], [1, 1]], device=device),
                          torch.randn(2, 2, device=device))[0]
    assert msg.dtype == torch.bfloat16
    assert (out.traj.float() - ref.traj).abs().max() < 0.05 * ref.traj.abs().max()
    (out.traj.float().square().mean() + out.logits.float().square().mean()).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_float16_sums_keep_a_target_without_edges_finite(monkeypatch: pytest.MonkeyPatch):
    """Under float16 autocast on a GPU the fused softmax's sums stay float16, where a clamp at
    1e-30 is 0: a target without edges became 0/0 = NaN. Here the CPU sums are cast to float16 as a
    GPU's would be; the fused layer must then match the reference layer, finite for every target."""
    torch.manual_seed(0)
    conv = InteractionConv(8, 8, hidden=8)
    x_src, x_dst, attr = torch.randn(3, 8), torch.randn(4, 8), torch.randn(3, 2)
    edge_index = torch.tensor([[0, 1, 2], [0, 0, 2]])  # targets 1 and 3 have no edges
    scatter_sum = EdgeSet.scatter_sum
    monkeypatch.setattr(EdgeSet, "scatter_sum", lambda self, msg: scatter_sum(self, msg).to(msg.dtype))
    outs = {}
    for kernels in ("reference", "fused"):
        set_backend(conv, kernels)
        with torch.autocast("cpu", dtype=torch.float16):
            out, alpha = conv(x_src, x_dst, edge_index, attr, return_attention=True)
        assert torch.isfinite(out).all() and torch.isfinite(alpha).all(), kernels
        outs[kernels] = out.float()
    assert outs["fused"].dtype == torch.float32
    torch.testing.assert_close(outs["fused"], outs["reference"], rtol=1e-2, atol=1e-2)
