"""A token-budget batch sampler: batches bounded by their node and edge counts, not a scene count.

A fixed ``batch_size`` lets one batch of large scenes need many times the memory of an average one
(a training step's activations grow with the nodes and edges of the batch). :class:`BudgetBatchSampler`
packs the scenes of an order (shuffled per epoch or sequential) into consecutive batches while their
summed costs stay within ``max_nodes`` and ``max_edges``; a scene above the budget on its own forms a
batch of one (the scene caps, :class:`~proin_pyg.data.scene.SceneLimits`, bound it).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence

import numpy as np
from torch.utils.data import Sampler


class BudgetBatchSampler(Sampler[list[int]]):
    """Batches of consecutive scenes of ``order`` within a node and an edge budget.

    Args:
        order: the scene indices of an epoch, in order (a sampler, e.g.
            :class:`~proin_pyg.data.datamodule.EpochRandomSampler`, iterated anew each epoch).
        nodes / edges: int [n] cost of each scene (node and edge counts, or estimates).
        max_nodes / max_edges: the budget of one batch (None: that one is not bounded).
        max_scenes: at most this many scenes per batch (None: no bound).
    """

    def __init__(self, order: Iterable[int], nodes: Sequence[int], edges: Sequence[int],
                 max_nodes: int | None = None, max_edges: int | None = None,
                 max_scenes: int | None = None) -> None:
        for name, value in (("max_nodes", max_nodes), ("max_edges", max_edges),
                            ("max_scenes", max_scenes)):
            if value is not None and value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        self.order = order
        self.nodes = np.asarray(nodes, dtype=np.int64)
        self.edges = np.asarray(edges, dtype=np.int64)
        if self.nodes.shape != self.edges.shape:
            raise ValueError(f"{self.nodes.size} node costs but {self.edges.size} edge costs")
        self.max_nodes, self.max_edges, self.max_scenes = max_nodes, max_edges, max_scenes

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.order, "set_epoch"):
            self.order.set_epoch(epoch)

    def batches(self) -> list[list[int]]:
        """The batches of the current epoch (greedy: a batch closes when the next scene would
        exceed a bound)."""
        inf = np.iinfo(np.int64).max
        max_nodes = self.max_nodes or inf
        max_edges = self.max_edges or inf
        max_scenes = self.max_scenes or inf
        out: list[list[int]] = []
        batch: list[int] = []
        nodes = edges = 0
        for idx in self.order:
            n, e = int(self.nodes[idx]), int(self.edges[idx])
            if batch and (nodes + n > max_nodes or edges + e > max_edges or len(batch) >= max_scenes):
                out.append(batch)
                batch, nodes, edges = [], 0, 0
            batch.append(int(idx))
            nodes += n
            edges += e
        if batch:
            out.append(batch)
        return out

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches()

    def __len__(self) -> int:
        return len(self.batches())
