"""Multi-modal decoder: K residual branches, M2A_m, K trajectory MLPs and the score head."""
from __future__ import annotations

from typing import Callable, Literal, Optional, Union, get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .interaction import InteractionBlock
from .mlp import MLP, GroupedMLP


#: what the score head's inputs pass back to the rest of the network (docs/choices.md, "scores"):
#: ``none`` both (the paper's silence read literally), ``offsets`` only the mode features (the
#: trajectory offsets are detached: LaneGCN detaches its destination coordinates and keeps the actor
#: features attached), ``all`` neither (eq:cls then trains only the score MLP)
DetachScores = Literal["none", "offsets", "all"]


def detach_scores_mode(value: Union[DetachScores, bool]) -> DetachScores:
    """The ``detach_scores`` setting; the booleans of older configs and checkpoints read as
    ``True`` -> ``all``, ``False`` -> ``none``."""
    if isinstance(value, bool):
        return "all" if value else "none"
    if value not in get_args(DetachScores):
        raise ValueError(f"detach_scores must be one of {get_args(DetachScores)} (or a boolean), got {value!r}")
    return value


class ModeBranches(nn.Module):
    """K residual MLP branches: mode feature ``i*K + k`` = a_i + MLP_k(a_i).

    Shapes: [N, H] -> [N*K, H] (agent-major).
    """

    def __init__(self, hidden: int, num_modes: int) -> None:
        super().__init__()
        self.mlps = GroupedMLP(num_modes, hidden, hidden, hidden)

    def forward(self, a: Tensor) -> Tensor:
        return (a[:, None] + self.mlps(a[:, None])).reshape(-1, a.size(1))


class TrajectoryHead(nn.Module):
    """K trajectory MLPs (mode k uses MLP_k) predicting F offsets added to the position at T.

    Shapes: modes [N*K, H], pos [N, 2] -> traj [N, K, F, 2] (scene frame, absolute).
    """

    def __init__(self, hidden: int, num_modes: int, future_steps: int) -> None:
        super().__init__()
        self.num_modes, self.future_steps = num_modes, future_steps
        self.mlps = GroupedMLP(num_modes, hidden, hidden, future_steps * 2)

    def forward(self, modes: Tensor, pos: Tensor) -> Tensor:
        # sizes from K and F only (no view(N, ...)): torch.export then accepts N = 1 (issue 25)
        off = self.mlps(modes.unflatten(0, (-1, self.num_modes)))
        return off.unflatten(-1, (self.future_steps, 2)) + pos[:, None, None]


class ScoreHead(nn.Module):
    """One logit per mode from concat(trajectory offsets flattened, mode feature); shared MLP.

    Shapes: offsets [N, K, F, 2], modes [N*K, H] -> logits [N, K].
    """

    def __init__(self, hidden: int, future_steps: int) -> None:
        super().__init__()
        self.mlp = MLP(future_steps * 2 + hidden, hidden, 1)

    def forward(self, offsets: Tensor, modes: Tensor) -> Tensor:
        n, k = offsets.shape[:2]
        z = torch.cat([offsets.reshape(n * k, -1), modes], 1)
        return self.mlp(z).view(n, k)


class Decoder(nn.Module):
    """One decoder of the self-ensemble: branches, M2A_m (optional), trajectories, scores.

    Args:
        hidden: feature size H.
        num_modes: K.
        future_steps: F.
        m2a_layers: interaction layers of M2A_m; 0 disables it.
        zero_init: start M2A_m's residual branches at zero.
        detach_scores: which score-head inputs pass no gradient back (:data:`DetachScores`).
        conv: M2A_m's layer factory (:class:`InteractionBlock`; ``None``: InteractionConv).
    """

    def __init__(self, hidden: int, num_modes: int, future_steps: int, m2a_layers: int,
                 zero_init: bool = False, detach_scores: Union[DetachScores, bool] = "none",
                 conv: Union[str, Callable[..., nn.Module], None] = None) -> None:
        super().__init__()
        self.detach_scores = detach_scores_mode(detach_scores)
        self.branches = ModeBranches(hidden, num_modes)
        self.m2a_m = (InteractionBlock(m2a_layers, hidden, hidden, hidden, zero_init=zero_init, conv=conv)
                      if m2a_layers > 0 else None)
        self.traj = TrajectoryHead(hidden, num_modes, future_steps)
        self.score = ScoreHead(hidden, future_steps)

    def forward(self, a: Tensor, pos: Tensor, lane: Tensor, l2m_index: Tensor,
                l2m_attr: Tensor, return_attention: bool = False, copies: int = 1
                ) -> tuple[Tensor, Tensor, Optional[list[Tensor]]]:
        """
        Args:
            a: [N, H] agent features; pos: [N, 2] positions at T.
            lane: [L, H] lane features; l2m_index: long [2, E] lane -> mode edges, or, with
                ``copies`` = K, lane -> agent edges that every mode of the agent attends over;
                l2m_attr: [E, 2].

        Returns:
            traj [N, K, F, 2], logits [N, K], M2A_m weights (list of [E·copies, H]) or None if
            disabled.
        """
        modes = self.branches(a)
        weights = None
        if self.m2a_m is not None:
            modes, weights = self.m2a_m(lane, modes, l2m_index, l2m_attr, return_attention, copies)
        traj = self.traj(modes, pos)
        logits = self.score(*self.score_inputs(traj, pos, modes))
        return traj, logits, weights

    def score_inputs(self, traj: Tensor, pos: Tensor, modes: Tensor) -> tuple[Tensor, Tensor]:
        """The score head's inputs, detached as ``detach_scores`` says.

        Shapes: traj [N, K, F, 2], pos [N, 2], modes [N*K, H] -> offsets [N, K, F, 2], modes.
        """
        offsets = traj - pos[:, None, None]
        if self.detach_scores != "none":
            offsets = offsets.detach()
        if self.detach_scores == "all":
            modes = modes.detach()
        return offsets, modes


def mode_softmax(logits: Tensor) -> Tensor:
    """Softmax over the K modes (last dim)."""
    return F.softmax(logits, -1)
