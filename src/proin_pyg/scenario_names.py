"""The scenario ids of a batch, for messages, reports and output files."""
from __future__ import annotations

from torch_geometric.data import HeteroData

__all__ = ["scenario_names"]


def scenario_names(batch: HeteroData) -> list[str]:
    """Scenario ids of a batch (a list even for a single scene)."""
    ids = getattr(batch, "scenario_id", None)
    if ids is None:
        return []
    return [ids] if isinstance(ids, str) else [str(i) for i in ids]
