"""The layer option ``recompute`` under its former name ``checkpoint``: it warns and does the same."""
from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

import proin_pyg.nn.interaction as interaction
from proin_pyg.execution import Execution
from proin_pyg.nn import InteractionConv, ProIn
from proin_pyg.nn.interaction import InteractionBlock, RenamedOptionWarning
from proin_pyg.nn.kernels import set_backend


def _renamed(caught: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in caught if issubclass(w.category, RenamedOptionWarning)]


def _scene() -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    x_src, x_dst = torch.randn(6, 4, generator=g), torch.randn(3, 4, generator=g)
    edge_index = torch.tensor([[0, 1, 2, 3, 4, 5], [0, 0, 1, 1, 2, 2]])
    return x_src, x_dst, edge_index, torch.randn(6, 2, generator=g)


def _run(conv: nn.Module) -> tuple[torch.Tensor, list[torch.Tensor], int]:
    """(output, parameter gradients, torch.utils.checkpoint calls) of one forward and backward."""
    calls = []
    original = interaction.recompute_in_backward

    def counted(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        calls.append(1)
        return original(*args, **kwargs)
    interaction.recompute_in_backward = counted
    try:
        out = conv(*_scene())
        out.square().sum().backward()
    finally:
        interaction.recompute_in_backward = original
    return out.detach(), [p.grad for p in conv.parameters()], len(calls)


@pytest.mark.parametrize("old", [True, False])
def test_the_former_keyword_warns_and_gives_the_same_layer(old: bool) -> None:
    torch.manual_seed(0)
    new = InteractionConv(4, 4, hidden=8, recompute=old)
    with pytest.warns(RenamedOptionWarning, match="recompute"):
        torch.manual_seed(0)
        former = InteractionConv(4, 4, hidden=8, checkpoint=old)
    assert former.recompute is old and list(former.state_dict()) == list(new.state_dict())
    for conv in (new, former):
        set_backend(conv, "reference")
    out_new, grads_new, calls_new = _run(new)
    out_old, grads_old, calls_old = _run(former)
    assert calls_new == calls_old == (1 if old else 0)  # recomputed in backward only when asked
    torch.testing.assert_close(out_old, out_new, rtol=0, atol=0)
    for a, b in zip(grads_old, grads_new):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_former_attribute_and_block_keyword_still_work() -> None:
    conv = InteractionConv(4, 4, hidden=8)
    with pytest.warns(RenamedOptionWarning):
        conv.checkpoint = True
    assert conv.recompute is True
    with pytest.warns(RenamedOptionWarning):
        assert conv.checkpoint is True
    with pytest.warns(RenamedOptionWarning):
        block = InteractionBlock(2, 4, 4, hidden=8, checkpoint=True)
    assert all(layer.recompute for layer in block.layers)
    with pytest.raises(ValueError, match="disagree"):
        InteractionConv(4, 4, hidden=8, recompute=True, checkpoint=False)


class OldContractConv(nn.Module):
    """A layer of one's own written against the former names: takes and offers ``checkpoint``."""

    def __init__(self, src: int, dst: int, hidden: int, checkpoint: bool = False,
                 chunk_edges: int = 1) -> None:
        super().__init__()
        self.inner = InteractionConv(src, dst, hidden)
        self.checkpoint, self.chunk_edges = checkpoint, chunk_edges

    def forward(self, x_src, x_dst, edge_index, edge_attr, return_attention=False):  # noqa: ANN001, ANN201
        return self.inner(x_src, x_dst, edge_index, edge_attr, return_attention)


def test_a_layer_of_the_former_contract_is_passed_and_set_its_checkpoint() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        block = InteractionBlock(1, 4, 4, hidden=8, recompute=True, chunk_edges=5, conv=OldContractConv)
    assert block.layers[0].checkpoint is True and block.layers[0].chunk_edges == 5
    assert any("OldContractConv" in m for m in _renamed(caught))
    net = ProIn(hidden=8, interaction_layer=OldContractConv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        Execution(checkpoint_stages=["a2a"], chunk_edges=7).apply(net)
    assert _renamed(caught)
    assert all(layer.checkpoint and layer.chunk_edges == 7 for layer in net.a2a.layers)
    assert not any(layer.checkpoint for layer in net.m2a_e.layers)


def test_a_layer_pickled_before_the_rename_unpickles_with_its_setting() -> None:
    import pickle

    conv = InteractionConv(4, 4, hidden=8, recompute=True)
    state = conv.__dict__.copy()
    state["checkpoint"] = state.pop("recompute")  # the instance dict of the former class
    old = InteractionConv.__new__(InteractionConv)
    old.__setstate__(state)
    assert old.recompute is True and "checkpoint" not in vars(old)
    again = pickle.loads(pickle.dumps(old))
    assert again.recompute is True and list(again.state_dict()) == list(conv.state_dict())
