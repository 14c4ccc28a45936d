"""Backends as subclasses, chosen in one place (``proin_pyg.nn.kernels.set_backend``), and the
interaction-layer seam (``ProIn(interaction_layer=...)``, ``InteractionBlock(conv=...)``): a layer
without a fused twin runs its own forward under every backend, the swap keeps every parameter, and
a new layer G is one file plus one argument (tests/extra_layers.py, docs/extending.md)."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from extra_layers import MeanConv
from graphs import random_scene
from proin_pyg.execution import Execution
from proin_pyg.nn import InteractionBlock, InteractionConv, LaneConv, LaneConvs, ProIn
from proin_pyg.nn.kernels import (FUSED, FusedInteractionBlock, FusedInteractionConv, FusedLaneConv,
                                  FusedLaneConvs, backend_of, reference_class, register_fused,
                                  set_backend)
from proin_pyg.nn.proin import STAGES

BACKENDS = ("auto", "fused", "reference")
TWINS = (FusedInteractionConv, FusedInteractionBlock, FusedLaneConv, FusedLaneConvs)


def _blocks(model: ProIn) -> dict[str, InteractionBlock]:
    """Stage name -> its InteractionBlock (decoder 0 for m2a_m)."""
    return {"a2l": model.map_encoder.fusion, "m2a_e": model.m2a_e, "a2a": model.a2a,
            "m2a_s": model.m2a_s, "m2a_m": model.decoders[0].m2a_m}


def _train_step(model: ProIn, data) -> None:
    model.train().zero_grad()
    out = model(data, return_attention=True)
    (out.traj.square().mean() + out.logits.square().mean()).backward()
    assert torch.isfinite(out.traj).all() and torch.isfinite(out.logits).all()
    assert set(STAGES) <= set(out.attention)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


class CountingConv(InteractionConv):
    """A subclass of the reference G that changes its message: it has no fused twin (the fused
    kernels would compute InteractionConv's message, not this one)."""

    calls = 0

    def message(self, m_j, aw_i, edge_attr, index, ptr, size_i):  # noqa: ANN001, ANN201
        CountingConv.calls += 1
        return 0.5 * super().message(m_j, aw_i, edge_attr, index, ptr, size_i)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_layer_without_a_fused_twin_dropped_into_a_stage_runs_under_every_backend(backend: str):
    torch.manual_seed(0)
    model = ProIn(hidden=16)  # the default backend: auto
    model.a2a.layers[0] = MeanConv(16, 16, 16)  # a new MessagePassing layer
    model.m2a_s.layers[0] = CountingConv(16, 16, 16)  # a reference subclass
    model.set_kernels(backend)
    assert type(model.a2a.layers[0]) is MeanConv and type(model.m2a_s.layers[0]) is CountingConv
    # their blocks cannot run them through the fused block kernel: they stay reference
    assert type(model.a2a) is InteractionBlock and type(model.m2a_s) is InteractionBlock
    fused = backend != "reference"
    for block in (model.m2a_e, model.decoders[0].m2a_m, model.map_encoder.fusion):
        assert (type(block) is FusedInteractionBlock) == fused
        assert all((type(layer) is FusedInteractionConv) == fused for layer in block.layers)
    assert (type(model.map_encoder.convs) is FusedLaneConvs) == fused
    CountingConv.calls = 0
    _train_step(model, random_scene(5, 50))
    assert CountingConv.calls >= 1  # its own message ran, under every backend


def test_auto_runs_the_reference_forward_where_the_input_is_not_on_a_cpu(
        monkeypatch: pytest.MonkeyPatch):
    """``auto``'s device rule, decided per call: fused on a CPU, the reference forward elsewhere
    (a ``meta`` tensor stands for a CUDA one here)."""
    calls: list[str] = []
    for cls in (InteractionConv, InteractionBlock, LaneConv, LaneConvs):
        monkeypatch.setattr(cls, "forward", lambda self, *a, _n=cls.__name__, **k: calls.append(_n))
    block = set_backend(InteractionBlock(1, 8, 8, hidden=8), "auto")
    conv = set_backend(InteractionConv(8, 8, hidden=8), "auto")
    lane, lanes = set_backend(LaneConv(8, 2), "auto"), set_backend(LaneConvs(2, 8, 2), "auto")
    assert [type(m) for m in (block, conv, lane, lanes)] == list(
        (FusedInteractionBlock, FusedInteractionConv, FusedLaneConv, FusedLaneConvs))
    for device in ("meta", "cpu"):
        x, ei = torch.zeros(3, 8, device=device), torch.tensor([[0, 1], [1, 2]], device=device)
        attr, et = torch.zeros(2, 2, device=device), torch.zeros(2, dtype=torch.long, device=device)
        calls.clear()
        block(x, x, ei, attr)
        conv(x, x, ei, attr)
        lane(x, ei, et)
        lanes(x, ei, et)
        want = ["InteractionBlock", "InteractionConv", "LaneConv", "LaneConvs"] if device == "meta" else []
        assert calls == want, device


def test_set_backend_swaps_classes_and_keeps_every_parameter():
    torch.manual_seed(0)
    model = Execution(kernels="reference").apply(ProIn(hidden=16))
    params = dict(model.named_parameters())
    state = {k: v.clone() for k, v in model.state_dict().items()}
    for backend in ("fused", "auto", "reference", "auto"):
        model.set_kernels(backend)
        assert model.kernels == backend and "kernels" not in model.init_args
        assert dict(model.named_parameters()).keys() == params.keys()
        assert all(p is params[n] for n, p in model.named_parameters())  # the same tensors
        assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
        layers = [m for m in model.modules() if isinstance(m, (InteractionConv, InteractionBlock,
                                                                LaneConv, LaneConvs))]
        assert all(backend_of(m) == backend for m in layers)
        assert all(reference_class(m) in FUSED for m in layers)
    with pytest.raises(ValueError, match="kernels"):
        model.set_kernels("fast")


def test_a_registered_twin_is_swapped_in_and_out():
    calls = []

    class FastMeanConv(MeanConv):
        def forward(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201
            calls.append(self.backend)
            return super().forward(*args, **kwargs)

    register_fused(FastMeanConv)
    try:
        model = Execution(kernels="fused").apply(ProIn(hidden=16, interaction_layer=MeanConv))
        assert all(type(layer) is FastMeanConv for block in _blocks(model).values()
                   for layer in block.layers)
        assert all(type(block) is InteractionBlock for block in _blocks(model).values())
        model(random_scene(4, 40))
        assert calls == ["fused"] * len(STAGES)
        model.set_kernels("reference")
        assert not any(isinstance(m, FastMeanConv) for m in model.modules())
    finally:
        del FUSED[MeanConv]
    with pytest.raises(TypeError, match="exactly one"):
        register_fused(type("Twin", (MeanConv, nn.Identity), {}))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_custom_interaction_layer_in_every_stage_trains(backend: str):
    """One file (tests/extra_layers.py) plus one argument: every stage's G is the new layer; the
    rest of the network is as before, under every backend."""
    torch.manual_seed(0)
    run = Execution(kernels=backend)
    model = run.apply(ProIn(hidden=16, num_heads=2, interaction_layer="extra_layers.MeanConv"))
    default = run.apply(ProIn(hidden=16, num_heads=2))
    for blocks in (_blocks(model), {"m2a_m.1": model.decoders[1].m2a_m}):
        for name, block in blocks.items():
            assert type(block) is InteractionBlock, name
            assert [type(layer) for layer in block.layers] == [MeanConv], name
    # the other layers are unchanged: same names, shapes and classes outside the stages' layers
    def outside(net: ProIn) -> dict[str, tuple]:
        return {k: v.shape for k, v in net.state_dict().items() if ".layers." not in k
                or k.startswith("map_encoder.convs.")}

    assert outside(model) == outside(default)
    assert ([type(m) for m in model.map_encoder.convs.modules()]
            == [type(m) for m in default.map_encoder.convs.modules()])
    assert type(model.agent_encoder) is type(default.agent_encoder)
    assert model.init_args["interaction_layer"] == "extra_layers.MeanConv"
    _train_step(model, random_scene(5, 50))
    # rebuilt from its init_args (as a checkpoint is): the same network
    rebuilt = ProIn(**model.init_args)
    rebuilt.load_state_dict(model.state_dict())  # strict
    data = random_scene(4, 40, seed=3)
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.eval()(data).traj, model.eval()(data).traj)


def test_interaction_block_passes_a_factory_the_options_it_names():
    seen = []

    def sizes_only(src: int, dst: int, hidden: int) -> nn.Module:
        seen.append(("sizes_only", src, dst, hidden))
        return MeanConv(src, dst, hidden)

    def everything(src: int, dst: int, hidden: int, **options) -> nn.Module:
        seen.append(("everything", sorted(options)))
        return InteractionConv(src, dst, hidden, **options)

    InteractionBlock(2, 8, 12, hidden=4, conv=sizes_only)
    block = InteractionBlock(1, 8, 12, hidden=4, recompute=True, chunk_edges=7, conv=everything)
    assert seen == [("sizes_only", 8, 12, 4)] * 2 + [
        ("everything", ["chunk_edges", "edge_dim", "norm", "num_groups", "recompute", "zero_init"])]
    assert block.layers[0].recompute and block.layers[0].chunk_edges == 7
    default = InteractionBlock(1, 8, 12, hidden=4, zero_init=True, recompute=True)
    assert type(default.layers[0]) is InteractionConv and default.layers[0].recompute
    assert default.layers[0].zero_init
    for bad, match in (("MeanConv", "class path"), ("extra_layers.NoSuchConv", "cannot be imported"),
                       ("extra_layers.torch", "not a torch.nn.Module class")):
        with pytest.raises(ValueError, match=match):
            ProIn(hidden=8, interaction_layer=bad)
