"""Argoverse 2 multi-agent ("multi-world") metrics, as the official av2 API defines them.

A scenario has A scored agents (``object_category`` >= 2: SCORED_TRACK and FOCAL_TRACK) and K
worlds: world k holds one trajectory per scored agent and one probability, shared by all of them.
The definitions live in one place, :func:`world_metrics`; the ``torchmetrics`` classes only add up
its outputs in sum states (``dist_reduce_fx="sum"``), so the results are exact under DDP.

Per scenario (av2 0.3.x ``av2.datasets.motion_forecasting.eval.metrics``; docs/metrics.md):

1. keep ``n = min(k, K)`` worlds: the most probable, by a **stable** descending sort (equal
   probabilities keep submission order); renormalise their probabilities to sum to 1;
2. world FDE / ADE = mean over the scored agents of the agent's FDE / ADE (``compute_world_fde``,
   ``compute_world_ade``); the best world is the first kept world with the smallest world FDE
   (the rule of the single-agent metrics, :func:`proin_pyg.metrics.select_best`);
3. avgMinFDE / avgMinADE = world FDE / ADE of the best world; avgBrierMinFDE = its world FDE +
   (1 − p_best)² (``compute_world_brier_fde`` with ``normalize=True`` on the kept worlds); each
   averaged over scenarios;
4. an agent *misses* when its FDE in the best world is > ``miss_threshold`` (2 m, strict;
   ``compute_world_misses``) and *collides* when, in the best world, its forecast comes closer than
   ``collision_threshold`` (1 m, strict) to the forecast of another scored agent of the scenario at
   the same step, any of the F steps (``compute_world_collisions``: forecasts only, the ground
   truth and the agents that are not scored play no part). actorMR / actorCR = missed / colliding
   agents over all the scored agents evaluated.

Counting rules:

* a scored agent without a complete future (``valid`` not all true) is left out of its scenario,
  as if it were not there (its forecast plays no part, not even in collisions), and counted;
* a **non-finite** scenario (NaN / inf in a kept world of an evaluated agent, in any probability,
  or kept probabilities that sum to 0) is the single-agent metrics' non-finite sample: each of its
  agents counts as missed and as colliding, and the scenario is left out of the three distance
  means (NaN per scenario; the classes count it in ``num_non_finite``). So a broken model never
  gets a good score, and a NaN never reaches a mean.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric, MetricCollection

from proin_pyg.metrics import displacement_errors, select_best
from proin_pyg.worlds import num_scenes, scene_index, scored_agents, world_probabilities

__all__ = [
    "ActorCollisionRate",
    "ActorMissRate",
    "AvgBrierMinFDE",
    "AvgMinADE",
    "AvgMinFDE",
    "world_collisions",
    "world_inputs",
    "world_metric_collection",
    "world_metrics",
    "world_scores",
]

_PAIR_CHUNK = 1 << 22
"""Collision distances are computed for blocks of agents of about this many (agent, agent, step)."""


def world_collisions(traj: Tensor, scene: Tensor, counted: Tensor, threshold: float = 1.0) -> Tensor:
    """Which agents come closer than ``threshold`` to another agent of their scene (same step).

    Args:
        traj: [N, F, 2] one trajectory per agent (its scene's best world).
        scene: long [N] scene of each agent; counted: bool [N] agents that take part.
        threshold: metres; a collision is a distance < threshold (strict).

    Returns:
        bool [N] (False for an agent not counted).
    """
    num = traj.shape[0]
    rows = max(1, _PAIR_CHUNK // max(1, num * traj.shape[1]))
    partner = counted[None, :] & (scene[None, :] == scene[:, None])  # [N, N]
    partner &= ~torch.eye(num, dtype=torch.bool, device=traj.device)
    out = []
    for start in range(0, num, rows):  # N is a shape: the loop needs no host sync
        block = traj[start:start + rows]
        dist = torch.linalg.vector_norm(block[:, None] - traj[None], dim=-1)  # [r, N, F]
        close = (dist < threshold).any(dim=-1) & partner[start:start + rows]
        out.append(close.any(dim=-1))
    collided = torch.cat(out) if out else torch.zeros(0, dtype=torch.bool, device=traj.device)
    return collided & counted


def world_metrics(
    traj: Tensor,
    prob: Tensor,
    y: Tensor,
    valid: Tensor,
    scene: Tensor | None = None,
    k: int = 6,
    miss_threshold: float = 2.0,
    collision_threshold: float = 1.0,
) -> dict[str, Tensor]:
    """Per-scenario AV2 world metrics of a batch of B scenarios (rules in the module docstring).

    Computed in float64 (as av2), without a host sync.

    Args:
        traj: [N, K, F, 2] forecasts of the scored agents of all B scenarios; ``traj[i, k]`` is
            agent i's trajectory in world k of its scenario.
        prob: [B, K] non-negative world scores (renormalised over the kept worlds).
        y: [N, F, 2] ground truth (any value where ``valid`` is false).
        valid: bool [N, F]; an agent is evaluated when all its F steps are valid.
        scene: long [N] scenario of each agent, in [0, B) (None: all in one scenario, B = 1).
        k: max number of worlds (6 or 1 on the leaderboard); ``n = min(k, K)`` are kept.
        miss_threshold: metres (strict >). collision_threshold: metres (strict <).

    Returns:
        Per scenario [B]: ``avgMinADE``, ``avgMinFDE``, ``avgBrierMinFDE`` (float64, NaN where not
        ``evaluated``), ``best`` (long, index into the K worlds), ``p_best`` (renormalised),
        ``num_agents`` (long, agents evaluated), ``non_finite`` (bool, among scenarios with an
        evaluated agent), ``evaluated`` (bool: an agent evaluated and finite).
        Per agent [N]: ``counted`` (complete future), ``missed``, ``collided`` (bool; False where
        not counted, True for the agents of a non-finite scenario).
    """
    num_scenes, num_worlds = prob.shape
    num_agents_all, _, steps, _ = traj.shape
    device = traj.device
    if scene is None:
        scene = torch.zeros(num_agents_all, dtype=torch.long, device=device)
    traj, y, prob = traj.double(), y.double(), prob.double()
    n = min(k, num_worlds)

    kept = torch.sort(prob, dim=-1, descending=True, stable=True).indices[:, :n]  # [B, n]
    agent_kept = kept[scene]  # [N, n]
    kept_traj = traj.gather(1, agent_kept[:, :, None, None].expand(-1, -1, steps, 2))  # [N, n, F, 2]
    counted = valid.all(dim=-1)  # [N]
    finite = torch.isfinite(kept_traj).flatten(2).all(dim=-1)  # [N, n]
    ok = counted[:, None] & finite
    ade, fde = displacement_errors(kept_traj, torch.where(counted[:, None, None], y, 0.0))
    zeros = torch.zeros(num_scenes, n, dtype=torch.float64, device=device)
    num_agents = torch.zeros(num_scenes, dtype=torch.long, device=device).index_add_(0, scene, counted.long())
    world_fde = zeros.index_add(0, scene, torch.where(ok, fde, 0.0)) / num_agents[:, None]  # [B, n]
    world_ade = zeros.index_add(0, scene, torch.where(ok, ade, 0.0)) / num_agents[:, None]

    kept_prob = prob.gather(1, kept)
    j = select_best(world_fde)  # [B] position among the kept (first minimum)
    p_best = kept_prob.gather(1, j[:, None]).squeeze(1) / kept_prob.sum(dim=-1)
    bad_agent = counted & ~finite.all(dim=-1)
    bad = torch.zeros(num_scenes, dtype=torch.long, device=device).index_add_(0, scene, bad_agent.long()) > 0
    bad |= ~torch.isfinite(prob).all(dim=-1) | ~torch.isfinite(p_best)
    bad &= num_agents > 0
    evaluated = (num_agents > 0) & ~bad

    nan = torch.full((num_scenes,), float("nan"), dtype=torch.float64, device=device)
    min_fde = world_fde.gather(1, j[:, None]).squeeze(1)
    min_ade = world_ade.gather(1, j[:, None]).squeeze(1)
    agent_j = j[scene][:, None]  # [N, 1]
    agent_fde = fde.gather(1, agent_j).squeeze(1)
    best_traj = kept_traj.gather(1, agent_j[:, :, None, None].expand(-1, -1, steps, 2)).squeeze(1)
    scene_bad = bad[scene] & counted
    ok_agent = counted & ~scene_bad
    return {
        "avgMinADE": torch.where(evaluated, min_ade, nan),
        "avgMinFDE": torch.where(evaluated, min_fde, nan),
        "avgBrierMinFDE": torch.where(evaluated, min_fde + (1.0 - p_best).pow(2), nan),
        "best": kept.gather(1, j[:, None]).squeeze(1),
        "p_best": p_best,
        "num_agents": num_agents,
        "non_finite": bad,
        "evaluated": evaluated,
        "counted": counted,
        "missed": (ok_agent & (agent_fde > miss_threshold)) | scene_bad,
        "collided": world_collisions(torch.where(ok_agent[:, None, None], best_traj, 0.0), scene,
                                     ok_agent, collision_threshold) | scene_bad,
    }


# ----------------------------------------------------------------------------------------------
# torchmetrics classes
# ----------------------------------------------------------------------------------------------
class _WorldMetric(Metric):
    """Mean of one output of :func:`world_metrics`: over the evaluated scenarios (``key`` a
    per-scenario distance) or over the evaluated agents (``key`` ``missed`` / ``collided``).

    States (summed across devices): the sum and count (``{name}_{k}_sum`` / ``_count``, names that
    keep a ``MetricCollection`` from merging metrics), ``num_non_finite`` (scenarios) and
    ``num_incomplete`` (scored agents left out: no complete future).
    """

    key: str = ""
    name: str = ""
    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, k: int = 6, miss_threshold: float = 2.0, collision_threshold: float = 1.0,
                 **kwargs) -> None:
        super().__init__(**kwargs)
        self.k, self.miss_threshold, self.collision_threshold = k, miss_threshold, collision_threshold
        self._sum_name, self._count_name = f"{self.name}_{k}_sum", f"{self.name}_{k}_count"
        self.add_state(self._sum_name, torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state(self._count_name, torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("num_non_finite", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("num_incomplete", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, traj: Tensor, prob: Tensor, y: Tensor, valid: Tensor,
               scene: Tensor | None = None) -> None:
        """Accumulate a batch of scenarios: traj [N, K, F, 2], prob [B, K], y [N, F, 2],
        valid bool [N, F], scene long [N] (None: one scenario); see :func:`world_metrics`."""
        out = world_metrics(traj.detach(), prob.detach(), y, valid, scene, self.k,
                            self.miss_threshold, self.collision_threshold)
        value = out[self.key]
        scored = out["counted"] if self.key in ("missed", "collided") else out["evaluated"]
        total = getattr(self, self._sum_name) + torch.where(scored, value.double(), 0.0).sum()
        setattr(self, self._sum_name, total)
        setattr(self, self._count_name, getattr(self, self._count_name) + scored.sum())
        self.num_non_finite += out["non_finite"].sum()
        self.num_incomplete += (~out["counted"]).sum()

    def compute(self) -> Tensor:
        """The mean, float32 (NaN before any update or when nothing was evaluated)."""
        return (getattr(self, self._sum_name) / getattr(self, self._count_name)).float()


class AvgMinADE(_WorldMetric):
    """avgMinADE_k: world ADE of the best-by-world-FDE world, averaged over scenarios."""

    key, name = "avgMinADE", "avgMinADE"


class AvgMinFDE(_WorldMetric):
    """avgMinFDE_k: smallest world FDE among the top-k worlds, averaged over scenarios."""

    key, name = "avgMinFDE", "avgMinFDE"


class AvgBrierMinFDE(_WorldMetric):
    """avgBrierMinFDE_k: avgMinFDE + (1 − p_best)², p_best renormalised over the top-k worlds."""

    key, name = "avgBrierMinFDE", "avgBrierMinFDE"


class ActorMissRate(_WorldMetric):
    """actorMR_k: share of the scored agents whose FDE in the best world is > 2 m."""

    key, name = "missed", "actorMR"


class ActorCollisionRate(_WorldMetric):
    """actorCR_k: share of the scored agents within 1 m of another one in the best world."""

    key, name = "collided", "actorCR"


def world_metric_collection(ks: tuple[int, ...] = (6, 1), miss_threshold: float = 2.0,
                            collision_threshold: float = 1.0) -> MetricCollection:
    """The multi-agent leaderboard metrics for each k, keyed ``avgMinADE_6``, ``avgMinFDE_6``,
    ``avgBrierMinFDE_6``, ``actorMR_6``, ``actorCR_6``, ``avgMinADE_1``, ...;
    ``update(traj, prob, y, valid, scene)`` as for each metric."""
    metrics: dict[str, Metric] = {}
    for k in ks:
        for cls in (AvgMinADE, AvgMinFDE, AvgBrierMinFDE, ActorMissRate, ActorCollisionRate):
            metrics[f"{cls.name}_{k}"] = cls(k=k, miss_threshold=miss_threshold,
                                             collision_threshold=collision_threshold)
    return MetricCollection(metrics, compute_groups=False)


def world_inputs(batch: Any, traj: Tensor, prob: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """What the world metrics' ``update`` takes for a batch, from every agent's forecast.

    Args:
        traj: [N, K, F, 2] scene-frame forecasts of all agents; prob: [N, K].
    Returns:
        traj [A, K, F, 2] of the A scored agents, world probabilities [B, K]
        (:func:`proin_pyg.worlds.world_probabilities`: for a single-agent model, mode k of every
        agent read as world k), y [A, F, 2], valid bool [A, F], scene long [A].
    """
    agent = batch["agent"]
    scene, scored = scene_index(agent), scored_agents(agent)
    worlds = world_probabilities(prob, scene, scored, num_scenes(batch))
    return traj[scored], worlds, agent.y[scored], agent.y_valid[scored], scene[scored]


def world_scores(predict_modes: Callable[[Any], tuple[Tensor, Tensor]], batches: Iterable[Any],
                 ks: tuple[int, ...] = (6,)) -> dict[str, float]:
    """The world metrics (:func:`world_metric_collection`, for ``ks``) over ``batches``, from
    ``predict_modes(batch) -> (traj [N, K, F, 2], prob [N, K])`` (e.g.
    :meth:`proin_pyg.module.ProInModule.predict_modes`), without gradients."""
    metrics = world_metric_collection(ks=ks)
    with torch.no_grad():
        for batch in batches:
            metrics.update(*world_inputs(batch, *predict_modes(batch)))
    return {name: float(value) for name, value in metrics.compute().items()}
