"""Small building blocks shared by the network modules: norms, two-layer MLPs, grouped MLPs."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def make_norm(kind: str, channels: int, num_groups: int = 1) -> nn.Module:
    """Return a feature norm for [*, C] inputs.

    Args:
        kind: ``"layer"`` (LayerNorm over C), ``"group"`` (GroupNorm with ``num_groups`` groups; one
            group equals LayerNorm) or ``"none"`` (identity).
        channels: C.
        num_groups: groups for ``"group"``.
    """
    if kind == "layer":
        return nn.LayerNorm(channels)
    if kind == "group":
        return nn.GroupNorm(num_groups, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r} (use 'layer', 'group' or 'none')")


class MLP(nn.Module):
    """Two-layer MLP: Linear -> LayerNorm -> ReLU -> Linear.

    Shapes: [*, in_channels] -> [*, out_channels]. ``out_bias=False`` leaves the second Linear
    without bias.
    """

    def __init__(self, in_channels: int, hidden: int, out_channels: int,
                 out_bias: bool = True) -> None:
        super().__init__()
        self.lin1 = nn.Linear(in_channels, hidden)
        self.norm = nn.LayerNorm(hidden)
        self.lin2 = nn.Linear(hidden, out_channels, bias=out_bias)

    def hidden(self, x: Tensor) -> Tensor:
        """The activation before the second Linear: ReLU(LN(x W1 + b1)), [*, hidden]."""
        return F.relu_(self.norm(self.lin1(x)))

    def forward(self, x: Tensor) -> Tensor:
        return self.lin2(self.hidden(x))


class GroupedLinear(nn.Module):
    """K independent Linear layers applied to K groups at once.

    Shapes: x [N, K, in] (or [N, 1, in], broadcast over K) -> [N, K, out].
    """

    def __init__(self, groups: int, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(groups, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(groups, out_channels))
        bound = 1.0 / math.sqrt(in_channels)  # same ranges as nn.Linear's default init
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        if x.size(1) == 1:
            # shared input: one [N, in] x [in, K*out] matmul
            k, i, o = self.weight.shape
            w = self.weight.permute(1, 0, 2).reshape(i, k * o)
            return (x[:, 0] @ w).view(-1, k, o) + self.bias
        # one bmm over K (what einsum("nki,kio->nko") runs, same bits); written out, as einsum's
        # size-1 shortcuts keep torch.export from accepting N = 1 (issue 25)
        return torch.bmm(x.transpose(0, 1), self.weight).transpose(0, 1) + self.bias


class GroupedMLP(nn.Module):
    """K independent two-layer MLPs (Linear -> LayerNorm -> ReLU -> Linear), one per group.

    Shapes: x [N, K, in] or [N, 1, in] -> [N, K, out]. Mathematically K separate :class:`MLP`.
    """

    def __init__(self, groups: int, in_channels: int, hidden: int, out_channels: int) -> None:
        super().__init__()
        self.lin1 = GroupedLinear(groups, in_channels, hidden)
        self.norm_weight = nn.Parameter(torch.ones(groups, hidden))
        self.norm_bias = nn.Parameter(torch.zeros(groups, hidden))
        self.lin2 = GroupedLinear(groups, hidden, out_channels)

    def forward(self, x: Tensor) -> Tensor:
        h = self.lin1(x)
        h = F.layer_norm(h, h.shape[-1:]) * self.norm_weight + self.norm_bias
        return self.lin2(F.relu(h))
