"""ProIn training objectives (paper §III-E): max-margin scoring loss and the regression terms.

Shapes (see ``docs/schema.md``): ``traj`` [N, K, F, 2] predicted positions, ``prob`` [N, K]
mode probabilities (softmax output), ``y`` [N, F, 2] ground-truth positions, ``y_valid`` [N, F]
bool. N agents, K modes, F future steps.

Conventions shared by every term:

* The endpoint 𝒯 of agent i is its **last valid** future step (``y_valid[i]``). It equals the
  final step T+F when the future is complete.
* Agents without any valid future step are excluded everywhere: "N" counts only agents with at
  least one valid step, and their predictions receive no gradient.
* The best mode k̂ is the mode with the smallest endpoint error at 𝒯; ties go to the lowest k.
* φ is smooth-L1 (beta = 1) summed over x and y.
* A term whose normaliser is zero (no valid agent/step) is 0, not NaN.
"""
from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from proin_pyg.worlds import first_of_scene

__all__ = [
    "ProInLoss",
    "WorldLoss",
    "allocation_loss",
    "allocation_weights",
    "best_mode",
    "cls_loss",
    "endpoint_errors",
    "endpoint_index",
    "endpoint_loss",
    "has_future",
    "reg_l1_loss",
    "smooth_l1",
    "world_best",
    "world_endpoint_errors",
]


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def has_future(y_valid: Tensor) -> Tensor:
    """Agents with at least one valid future step. ``y_valid`` [N, F] -> bool [N]."""
    return y_valid.any(dim=-1)


def endpoint_index(y_valid: Tensor) -> Tensor:
    """Index of the last valid future step (the endpoint 𝒯) of each agent.

    Args:
        y_valid: bool [N, F].

    Returns:
        long [N]; -1 for agents with no valid step.
    """
    steps = torch.arange(y_valid.shape[-1], device=y_valid.device).expand_as(y_valid)
    return torch.where(y_valid, steps, torch.full_like(steps, -1)).amax(dim=-1)


def endpoint_errors(traj: Tensor, y: Tensor, y_valid: Tensor) -> Tensor:
    """Squared L2 endpoint error ‖p^k(𝒯) − p*(𝒯)‖² of every mode, at each agent's last valid step.

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F].

    Returns:
        [N, K]. Rows of agents without a valid step are computed at step 0 and are meaningless;
        callers mask them with :func:`has_future`.
    """
    t_end = endpoint_index(y_valid).clamp(min=0)  # [N]
    n, k = traj.shape[:2]
    idx = t_end.view(n, 1, 1, 1).expand(n, k, 1, 2)
    pred_end = traj.gather(2, idx).squeeze(2)  # [N, K, 2]
    gt_end = y.gather(1, t_end.view(n, 1, 1).expand(n, 1, 2))  # [N, 1, 2]
    return (pred_end - gt_end).pow(2).sum(dim=-1)


@torch.no_grad()
def best_mode(traj: Tensor, y: Tensor, y_valid: Tensor) -> Tensor:
    """k̂: the mode with the smallest endpoint error at the last valid step; ties -> lowest k.

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F].

    Returns:
        long [N] (0 for agents without a valid step).
    """
    # torch.argmin returns the first minimal index, which is the lowest k on ties.
    return endpoint_errors(traj, y, y_valid).argmin(dim=-1)


def smooth_l1(diff: Tensor) -> Tensor:
    """φ: smooth-L1 with beta = 1, summed over the last (x, y) dimension. [..., 2] -> [...]."""
    return F.smooth_l1_loss(diff, torch.zeros_like(diff), reduction="none", beta=1.0).sum(dim=-1)


def _safe_div(num: Tensor, count: Tensor) -> Tensor:
    """``num / count`` where a zero count gives 0 (``num`` is then 0; its graph is kept).

    ``count`` stays a tensor, so no host-device synchronisation happens.
    """
    return num / count.to(num.dtype).clamp(min=1.0)


def _take_mode(traj: Tensor, mode: Tensor) -> Tensor:
    """Select one mode per agent. traj [N, K, F, 2], mode long [N] -> [N, F, 2]."""
    return traj[torch.arange(traj.shape[0], device=traj.device), mode]


# ----------------------------------------------------------------------------------------------
# loss terms
# ----------------------------------------------------------------------------------------------
def cls_loss(
    prob: Tensor, best: Tensor, y_valid: Tensor, margin: float = 0.2, eta: float = 2.0,
    brier_norm: Literal["NK", "N"] = "NK",
) -> Tensor:
    """Max-margin scoring loss with the Brier term, eq. (cls).

    Reading of the formula used by default (``brier_norm="NK"``): the η term sits inside the sum
    over agents and is added once per agent, and the whole sum is normalised by N·K::

        L_cls = 1/(N K) Σ_i [ Σ_{k≠k̂} max(0, s_i^k + ε − s_i^k̂) + η (1 − s_i^k̂)² ]

    so each agent's Brier term weighs η/K. ``brier_norm="N"`` reads the η term as outside the
    1/(N K) factor, averaged over the N agents only::

        L_cls = 1/(N K) Σ_i Σ_{k≠k̂} max(0, s_i^k + ε − s_i^k̂) + η/N Σ_i (1 − s_i^k̂)²

    with s the mode probabilities, ε = ``margin`` and N the number of agents with a valid step.

    Args:
        prob: [N, K] probabilities.
        best: long [N] k̂ (see :func:`best_mode`).
        y_valid: bool [N, F]; agents without a valid step are excluded.
        margin: ε. eta: η.
        brier_norm: the η term's normaliser, ``"NK"`` (N·K) or ``"N"``.

    Returns:
        scalar.
    """
    keep = has_future(y_valid)
    s_best = prob.gather(1, best.unsqueeze(1))  # [N, 1]
    hinge = (prob + margin - s_best).clamp(min=0.0)  # [N, K]
    not_best = torch.ones_like(hinge, dtype=torch.bool).scatter(1, best.unsqueeze(1), False)
    if brier_norm not in ("NK", "N"):
        raise ValueError(f"brier_norm must be 'NK' or 'N', got {brier_norm!r}")
    hinges = torch.where(not_best, hinge, 0.0).sum(dim=1)  # [N]
    brier = eta * (1.0 - s_best.squeeze(1)).pow(2)  # [N]
    count = keep.sum()
    if brier_norm == "NK":
        return _safe_div(torch.where(keep, hinges + brier, 0.0).sum(), count * prob.shape[1])
    return (_safe_div(torch.where(keep, hinges, 0.0).sum(), count * prob.shape[1])
            + _safe_div(torch.where(keep, brier, 0.0).sum(), count))


def reg_l1_loss(traj: Tensor, y: Tensor, y_valid: Tensor, best: Tensor) -> Tensor:
    """Winner-take-all smooth-L1 regression, eq. (L_1).

    ``1/(N F) Σ_i Σ_t φ(p_i^k̂(t) − p_i*(t))`` with masks: the sum runs over valid (i, t) and the
    normaliser is the number of valid (i, t).

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F]; best: long [N].

    Returns:
        scalar.
    """
    err = smooth_l1(_take_mode(traj, best) - y)  # [N, F]
    return _safe_div(torch.where(y_valid, err, 0.0).sum(), y_valid.sum())


@torch.no_grad()
def allocation_weights(
    traj: Tensor, y: Tensor, y_valid: Tensor, zeta: float = 8.0, varsigma: float = 4.0
) -> Tensor:
    """Allocation weights, eq. (7): ``w_i^k = softmax_k(ζ / (ς + ‖p_i^k(𝒯) − p_i*(𝒯)‖²))``.

    Computed without gradient (the paper: 𝓕 "is not back-propagated").

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F].

    Returns:
        [N, K], rows summing to 1 (rows of agents without a valid step are meaningless).
    """
    score = zeta / (varsigma + endpoint_errors(traj, y, y_valid))
    return score.softmax(dim=-1)


def allocation_loss(
    traj: Tensor, y: Tensor, y_valid: Tensor, zeta: float = 8.0, varsigma: float = 4.0
) -> Tensor:
    """Allocation loss over all modes, eq. (reg2).

    ``Σ_i Σ_t Σ_k w_i^k φ(p_i^k(t) − p_i*(t)) / (#valid (i, t) · K)``, w from
    :func:`allocation_weights` (detached).

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F].

    Returns:
        scalar.
    """
    w = allocation_weights(traj, y, y_valid, zeta, varsigma)  # [N, K]
    return _weighted_allocation(traj, y, y_valid, w)


def _weighted_allocation(traj: Tensor, y: Tensor, y_valid: Tensor, w: Tensor) -> Tensor:
    """eq. (reg2)'s sum with given weights w [N, K] (see :func:`allocation_loss`)."""
    err = smooth_l1(traj - y.unsqueeze(1)) * w.unsqueeze(-1)  # [N, K, F]
    weighted = torch.where(y_valid.unsqueeze(1), err, 0.0).sum()
    return _safe_div(weighted, y_valid.sum() * traj.shape[1])


def endpoint_loss(traj: Tensor, y: Tensor, y_valid: Tensor, best: Tensor) -> Tensor:
    """Endpoint loss, eq. (reg3): ``1/N Σ_i ‖p_i^k̂(𝒯) − p_i*(𝒯)‖²``.

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F]; best: long [N].

    Returns:
        scalar.
    """
    keep = has_future(y_valid)
    err = endpoint_errors(traj, y, y_valid).gather(1, best.unsqueeze(1)).squeeze(1)  # [N]
    return _safe_div(torch.where(keep, err, 0.0).sum(), keep.sum())


# ----------------------------------------------------------------------------------------------
# module
# ----------------------------------------------------------------------------------------------
class ProInLoss(nn.Module):
    """The ProIn objective ``L = L_cls + L_reg`` for the two training stages.

    * stage 1: ``L_reg = reg_L1``
    * stage 2: ``L_reg = reg_L1 + α reg_a + β reg_e`` (eq. reg_s2)

    Args:
        margin: ε of the max-margin loss. eta: η, weight of the Brier term (1 − s^k̂)².
        zeta, varsigma: ζ and ς of the allocation weights (eq. 7).
        alpha, beta: weights of reg_a and reg_e in stage 2.
        brier_norm: normaliser of eq:cls's η term, ``"NK"`` (default: inside the 1/(N·K) sum) or
            ``"N"`` (averaged over agents); see :func:`cls_loss`.
    """

    def __init__(
        self,
        margin: float = 0.2,
        eta: float = 2.0,
        zeta: float = 8.0,
        varsigma: float = 4.0,
        alpha: float = 1.0,
        beta: float = 0.2,
        brier_norm: Literal["NK", "N"] = "NK",
    ) -> None:
        super().__init__()
        self.margin = margin
        self.eta = eta
        self.zeta = zeta
        self.varsigma = varsigma
        self.alpha = alpha
        self.beta = beta
        self.brier_norm = brier_norm

    def forward(
        self, traj: Tensor, prob: Tensor, y: Tensor, y_valid: Tensor, stage: int
    ) -> dict[str, Tensor]:
        """Compute every term and the stage's total.

        Args:
            traj: [N, K, F, 2]; prob: [N, K]; y: [N, F, 2]; y_valid: bool [N, F].
            stage: 1 or 2.

        Returns:
            dict of scalars: ``cls``, ``reg_l1``, ``reg_a``, ``reg_e`` (all four in both stages, for
            logging), ``reg`` (the stage's L_reg) and ``loss`` (L_cls + L_reg).
        """
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        best = best_mode(traj, y, y_valid)
        out = {
            "cls": cls_loss(prob, best, y_valid, self.margin, self.eta, self.brier_norm),
            "reg_l1": reg_l1_loss(traj, y, y_valid, best),
            "reg_a": allocation_loss(traj, y, y_valid, self.zeta, self.varsigma),
            "reg_e": endpoint_loss(traj, y, y_valid, best),
        }
        return self.total(out, stage)

    def total(self, out: dict[str, Tensor], stage: int) -> dict[str, Tensor]:
        """``out`` with ``reg`` (eq:L_1 in stage 1: reg_l1; eq:reg_s2 in stage 2: reg_l1 + α reg_a +
        β reg_e) and ``loss`` = cls + reg added."""
        reg = out["reg_l1"]
        if stage == 2:
            reg = reg + self.alpha * out["reg_a"] + self.beta * out["reg_e"]
        out["reg"] = reg
        out["loss"] = out["cls"] + reg
        return out

    def extra_repr(self) -> str:
        return (
            f"margin={self.margin}, eta={self.eta}, zeta={self.zeta}, varsigma={self.varsigma}, "
            f"alpha={self.alpha}, beta={self.beta}, brier_norm={self.brier_norm!r}"
        )


# ----------------------------------------------------------------------------------------------
# world level (the joint decoder, docs/choices.md "joint decoder")
# ----------------------------------------------------------------------------------------------
def world_endpoint_errors(traj: Tensor, y: Tensor, y_valid: Tensor, scene: Tensor, scored: Tensor,
                          num_scenes: int, squared: bool = False) -> tuple[Tensor, Tensor]:
    """Mean endpoint error of every world over the scene's selecting agents.

    The selecting agents S_b of scene b are its scored agents with a valid future step; a scene
    without one selects by all its agents with a valid step. ``E_b^k = 1/|S_b| Σ_{i∈S_b} e_i^k``
    with e the endpoint distance (``squared``: its square) at each agent's last valid step.

    Args:
        traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F]; scene: long [N] in [0, B);
        scored: bool [N]; num_scenes: B.

    Returns:
        (E [B, K], has_world bool [B]: scenes with a selecting agent).
    """
    live = has_future(y_valid)
    sq = endpoint_errors(traj, y, y_valid)
    err = sq if squared else sq.sqrt()
    zeros = err.new_zeros(num_scenes)
    n_scored = zeros.index_add(0, scene, (live & scored).to(err.dtype))
    pick = live & (scored | (n_scored[scene] == 0))  # scored ones, else every live agent
    count = zeros.index_add(0, scene, pick.to(err.dtype))
    total = err.new_zeros(num_scenes, err.shape[1]).index_add(0, scene, torch.where(pick[:, None], err, 0.0))
    return total / count.clamp(min=1.0)[:, None], count > 0


@torch.no_grad()
def world_best(traj: Tensor, y: Tensor, y_valid: Tensor, scene: Tensor, scored: Tensor,
               num_scenes: int) -> tuple[Tensor, Tensor]:
    """k̂_b: the world with the smallest mean endpoint error (first minimum), and has_world [B]
    (see :func:`world_endpoint_errors`)."""
    err, has_world = world_endpoint_errors(traj, y, y_valid, scene, scored, num_scenes)
    return err.argmin(dim=-1), has_world


class WorldLoss(ProInLoss):
    """The world-level objective of the joint decoder: ``L = L_cls^W + L_reg^W``.

    Per scene b: k̂_b = argmin_k E_b^k (mean endpoint error over its scored agents,
    :func:`world_best`). Every supervised agent i of scene b is regressed toward its world-k̂_b
    trajectory (eq:L_1 and eq:reg3 with k̂_i := k̂_b); eq:reg2's allocation weights are the world's,
    ``w_b^k = softmax_k(ζ / (ς + Ē_b^k))`` with Ē the mean *squared* endpoint error; eq:cls runs over
    the B scenes with the world probabilities s_b^k (N -> B scenes with a selecting agent).
    Same arguments as :class:`ProInLoss`; equations and config names in docs/choices.md.
    """

    world_level = True  #: the module passes ``scene``, ``scored`` and ``num_scenes``

    def forward(  # type: ignore[override]
        self, traj: Tensor, prob: Tensor, y: Tensor, y_valid: Tensor, stage: int,
        scene: Tensor | None = None, scored: Tensor | None = None, num_scenes: int | None = None,
    ) -> dict[str, Tensor]:
        """Compute every term and the stage's total.

        Args:
            traj: [N, K, F, 2]; y: [N, F, 2]; y_valid: bool [N, F] (the supervised steps).
            prob: [N, K] each agent's scene's world probabilities (the joint decoder's output:
                equal rows within a scene; the first agent's row is the scene's), or [B, K].
            stage: 1 or 2.
            scene: long [N] (None: one scene); scored: bool [N] (None: all agents);
            num_scenes: B (None: from ``scene``, one host sync).

        Returns:
            as :meth:`ProInLoss.forward`.
        """
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        n = traj.shape[0]
        if scene is None:
            scene = torch.zeros(n, dtype=torch.long, device=traj.device)
        if scored is None:
            scored = torch.ones(n, dtype=torch.bool, device=traj.device)
        if num_scenes is None:
            num_scenes = int(scene.max()) + 1 if n else 0
        if prob.shape[0] != num_scenes:
            prob = prob[first_of_scene(scene, num_scenes).clamp(max=max(n - 1, 0))]
        best_w, has_world = world_best(traj, y, y_valid, scene, scored, num_scenes)  # [B]
        best = best_w[scene]  # [N]
        with torch.no_grad():
            sq, _ = world_endpoint_errors(traj, y, y_valid, scene, scored, num_scenes, squared=True)
            w = (self.zeta / (self.varsigma + sq)).softmax(dim=-1)[scene]  # [N, K]
        out = {
            "cls": cls_loss(prob, best_w, has_world[:, None], self.margin, self.eta, self.brier_norm),
            "reg_l1": reg_l1_loss(traj, y, y_valid, best),
            "reg_a": _weighted_allocation(traj, y, y_valid, w),
            "reg_e": endpoint_loss(traj, y, y_valid, best),
        }
        return self.total(out, stage)
