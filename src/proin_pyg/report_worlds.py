"""The multi-agent columns of ``test_per_scenario.csv`` (``ProInModule(multi_agent=True)``).

For every tested scenario, from :func:`proin_pyg.metrics_multi.world_metrics` (the definitions of
the ``test_avgMinFDE_6``, ... entries of ``test_metrics.json``, so the mean of a distance column over
the scenarios is the reported metric, and the sum of ``agents_missed_k`` over the sum of
``scored_agents`` is ``actorMR_k``):

``scored_agents`` (scored agents evaluated: complete future), then for k = 6 and 1
``avgMinADE_k, avgMinFDE_k, avgBrierMinFDE_k, agents_missed_k, agents_colliding_k``. A scenario
without an evaluated agent, or with a non-finite world, has empty distance cells.

:func:`merge_rows` appends them to the focal agent's columns of :mod:`proin_pyg.report` (same
scenario id); a scenario with world columns but no focal row gets empty focal cells.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from proin_pyg.metrics_multi import world_metrics
from proin_pyg.report import ScenarioReport, _cities, columns
from proin_pyg.scenario_names import scenario_names

KS = (6, 1)
DISTANCES = ("avgMinADE", "avgMinFDE", "avgBrierMinFDE")
COUNTS = ("agents_missed", "agents_colliding")


def world_columns() -> list[str]:
    """The multi-agent CSV columns (after the focal ones)."""
    return ["scored_agents"] + [f"{name}_{k}" for k in KS for name in (*DISTANCES, *COUNTS)]


def count_columns() -> set[str]:
    """The integer columns among :func:`world_columns`."""
    return {"scored_agents"} | {f"{name}_{k}" for k in KS for name in COUNTS}


class WorldReport(ScenarioReport):
    """Accumulates the per-scenario world metrics over a test epoch (rows as
    :meth:`ScenarioReport.rows`: ``[scenario_id, city, *values]``, gathered under DDP the same way).

    Args:
        miss_threshold: metres (2). collision_threshold: metres (1).
    """

    def __init__(self, miss_threshold: float = 2.0, collision_threshold: float = 1.0) -> None:
        super().__init__(miss_threshold, 0)
        self.collision_threshold = float(collision_threshold)

    def update(self, batch: HeteroData, traj: Tensor, prob: Tensor, y: Tensor,  # type: ignore[override]
               valid: Tensor, scene: Tensor) -> None:
        """Record the B scenes of ``batch``: the arguments of :func:`world_metrics` (scored agents
        only: traj [N, K, F, 2], prob [B, K], y [N, F, 2], valid [N, F], scene [N])."""
        values: list[Tensor] = []
        num_scenes = prob.shape[0]
        for k in KS:
            out = world_metrics(traj.detach(), prob.detach(), y, valid, scene, k, self.miss_threshold,
                                self.collision_threshold)
            if not values:
                values.append(out["num_agents"].double())
            values += [out[name] for name in DISTANCES]
            for key in ("missed", "collided"):
                hits = torch.where(out["counted"], out[key], False).double()
                values.append(hits.new_zeros(num_scenes).index_add(0, scene, hits))
        self._values.append(torch.stack(values, dim=1))
        self._scenes.append(torch.arange(num_scenes, device=prob.device))
        self._names.append((scenario_names(batch), _cities(batch)))


def merge_rows(focal: Sequence[Sequence[Any]], worlds: Sequence[Sequence[Any]]) -> list[list[Any]]:
    """Focal rows (:func:`proin_pyg.report.columns`) with each scenario's world values appended
    (:func:`world_columns`; empty where a scenario has none), in focal order, then the scenarios
    that have only world values."""
    blank_world = [float("nan")] * len(world_columns())
    by_id = {row[0]: list(row[2:]) for row in worlds}
    out = [[*row, *by_id.pop(row[0], blank_world)] for row in focal]
    blank_focal = [float("nan")] * (len(columns()) - 2)
    out += [[row[0], row[1], *blank_focal, *row[2:]] for row in worlds if row[0] in by_id]
    return out
