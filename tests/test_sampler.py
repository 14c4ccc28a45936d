"""Token-budget batches (issue 23 item 8) and worker counts capped by the machine (item 13)."""
from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

import proin_pyg.data.datasets as datasets_mod
import proin_pyg.data.processing as processing
from processed import ProcessedRoot
from proin_pyg.data import ScenarioDataModule
from proin_pyg.data.sampler import BudgetBatchSampler


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_budget_batches_cover_every_scene_once_within_the_budget(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 200
    nodes, edges = rng.integers(1, 400, n), rng.integers(0, 3000, n)
    order = rng.permutation(n).tolist()
    sampler = BudgetBatchSampler(order, nodes, edges, max_nodes=1000, max_edges=6000, max_scenes=8)
    batches = list(sampler)
    assert len(sampler) == len(batches)
    assert [i for b in batches for i in b] == order  # every scene once, in the given order
    for batch, following in zip(batches, batches[1:] + [None]):
        assert len(batch) <= 8
        assert len(batch) == 1 or (nodes[batch].sum() <= 1000 and edges[batch].sum() <= 6000)
        if following is not None:  # greedy: the next scene did not fit
            grown = batch + following[:1]
            assert (len(grown) > 8 or nodes[grown].sum() > 1000 or edges[grown].sum() > 6000)


def test_a_scene_above_the_budget_is_a_batch_of_its_own() -> None:
    sampler = BudgetBatchSampler(range(4), nodes=[10, 500, 10, 10], edges=[0, 0, 0, 0], max_nodes=100)
    assert list(sampler) == [[0], [1], [2, 3]]
    with pytest.raises(ValueError, match="max_nodes must be at least 1"):
        BudgetBatchSampler(range(4), [1] * 4, [1] * 4, max_nodes=0)


@pytest.fixture()
def av2_small(tmp_path: Path, av2_root: Path) -> Path:
    root = tmp_path / "av2"
    for split, count in (("train", 6), ("val", 2)):
        for folder in sorted((av2_root / split).iterdir())[:count]:
            shutil.copytree(folder, root / split / folder.name)
    return root


def test_datamodule_budget_bounds_every_train_batch(av2_processed: ProcessedRoot) -> None:
    # the first 6 train and 2 val scenes of the real samples, processed once per session (conftest)
    small = dict(root=str(av2_processed.root), train_subset=6, val_subset=2)
    dm = ScenarioDataModule(dataset_class="av2", **small, batch_size=6, num_modes=6,
                            test_split=None, max_nodes=1500, flip_p=0.0, mask_p=0.0)
    dm.setup("fit")
    ds = dm.dataset("train")
    batches = list(dm.train_dataloader())
    assert sum(b.num_graphs for b in batches) == len(ds) == 6
    assert len(batches) > 1  # six AV2 scenes hold ~500 lane nodes each: not one batch
    for batch in batches:
        nodes = batch["lane"].num_nodes + 7 * batch["agent"].num_nodes  # agents + 6 modes each
        assert batch.num_graphs == 1 or nodes <= 1500
    fixed = ScenarioDataModule(dataset_class="av2", **small, batch_size=6, test_split=None)
    fixed.setup("fit")
    assert [b.num_graphs for b in fixed.train_dataloader()] == [6]


def test_worker_counts_are_capped_by_the_usable_cpus(av2_small: Path, monkeypatch) -> None:
    """Issue 23 item 13: a config's 4 workers on a machine with fewer CPUs."""
    monkeypatch.setattr(datasets_mod.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    pools = []
    original = processing.pool_map
    monkeypatch.setattr(processing, "pool_map", lambda tasks, n: pools.append(n) or original(tasks, n))
    dm = ScenarioDataModule(dataset_class="av2", root=str(av2_small), batch_size=2, num_workers=4,
                            process_workers=4, train_split=None, test_split=None)
    dm.setup("validate")
    assert pools == [1]  # one usable CPU: a pool of one, not four
    loader = dm.val_dataloader()
    assert loader.num_workers == 1
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*worker processes in total.*")
        assert sum(b.num_graphs for b in loader) == 2
    assert datasets_mod.capped_workers(0) == 0 and datasets_mod.capped_workers(4) == 1
