"""The datasets as a PyG user takes them: plain DataLoader, ``to_hetero`` and ``HeteroConv``
on the output of the default ``InteractionGraph()``, on the real AV1 and AV2 samples."""
from __future__ import annotations

from typing import Any, Callable

import pytest
import torch
from torch_geometric.loader import DataLoader
from torch_geometric.nn import GATConv, GraphSAGE, HeteroConv, to_hetero
from torch_geometric.transforms import Compose

from processed import ProcessedRoot
from proin_pyg.data import AddModeNodes, FlattenHistory, InteractionGraph, ScenarioDataset


@pytest.fixture()
def real_dataset(av1_processed: ProcessedRoot, av2_processed: ProcessedRoot
                 ) -> Callable[[str, Any], ScenarioDataset]:
    """``(which, transform)`` -> the shared samples, processed once per session (conftest): AV1's
    forecasting sample, AV2's first six train scenes."""
    def make(which: str, transform: Any) -> ScenarioDataset:
        if which == "av1":
            return av1_processed.dataset("forecasting_sample", transform=transform)
        return av2_processed.dataset("train", transform=transform, subset=6)
    return make


@pytest.mark.parametrize("which", ["av1", "av2"])
def test_to_hetero_graphsage_trains_on_real_samples(which: str, real_dataset) -> None:
    ds = real_dataset(which, Compose([InteractionGraph(), FlattenHistory()]))
    batch = next(iter(DataLoader(ds, batch_size=len(ds))))
    node_types, edge_types = batch.metadata()
    assert node_types == ["agent", "lane"]
    assert {dst for _, _, dst in edge_types} == {"agent", "lane"}  # every type gets messages
    t = ds.num_hist
    assert batch["agent"].x.shape == (batch["agent"].num_nodes, 3 * t)
    assert batch["lane"].x.dim() == 2

    torch.manual_seed(0)
    model = to_hetero(GraphSAGE(-1, 32, num_layers=2, out_channels=2), batch.metadata(), aggr="sum")
    with torch.no_grad():  # initialise the lazy layers
        model(batch.x_dict, batch.edge_index_dict)
    params = dict(model.named_parameters())
    before = {name: p.detach().clone() for name, p in params.items()}
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    agent = batch["agent"]
    known = agent.y_valid[:, -1]
    losses = []
    for _ in range(10):
        end = model(batch.x_dict, batch.edge_index_dict)["agent"]  # [N, 2] final position
        loss = (end[known] - agent.y[known, -1]).norm(dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in params.values() if p.grad is not None)
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.7 * losses[0]
    # the layers on the paths into the agents' output changed (the last lane layer feeds nothing)
    changed = {name for name, p in params.items() if not torch.equal(before[name], p)}
    assert changed == {name for name, p in params.items() if p.grad is not None}
    assert any("convs.0" in name and "lane__to__agent" in name for name in changed)


def test_flatten_history_is_step_major_and_keeps_the_schema_x(real_dataset) -> None:
    ds = real_dataset("av1", InteractionGraph())
    data = ds[0]
    flat = FlattenHistory()(data)
    x = data["agent"].x  # the input keeps its [N, T, 3] history
    assert x.dim() == 3
    assert torch.equal(flat["agent"].x[:, 3 * 5: 3 * 5 + 3], x[:, 5])  # step 5 = columns 15..17
    assert torch.equal(flat["lane"].x, data["lane"].x)


def test_lane_edge_attr_and_heteroconv_with_edge_features(real_dataset) -> None:
    ds = real_dataset("av2", Compose([InteractionGraph(lane_edge_attr=True), FlattenHistory()]))
    batch = next(iter(DataLoader(ds, batch_size=3)))
    pos = {"agent": batch["agent"].pos, "lane": batch["lane"].pos}
    for (src, rel, dst) in batch.edge_types:  # every relation: edge_attr = source - target
        store = batch[src, rel, dst]
        expected = pos[src][store.edge_index[0]] - pos[dst][store.edge_index[1]]
        assert torch.allclose(store.edge_attr, expected, atol=1e-5), rel
    assert "edge_attr" not in InteractionGraph()(ds.get(0))["lane", "pre_1", "lane"]

    conv = HeteroConv({et: GATConv((-1, -1), 16, edge_dim=2, add_self_loops=False)
                       for et in batch.edge_types}, aggr="sum")
    out = conv(batch.x_dict, batch.edge_index_dict, batch.edge_attr_dict)
    assert out["agent"].shape == (batch["agent"].num_nodes, 16)
    assert out["lane"].shape == (batch["lane"].num_nodes, 16)
    out["agent"].sum().backward()


def test_mode_nodes_only_from_their_transform(real_dataset) -> None:
    ds = real_dataset("av1", InteractionGraph())
    data = ds[0]
    assert "mode" not in data.node_types
    moded = AddModeNodes(num_modes=6)(data)
    assert moded["mode"].num_nodes == 6 * data["agent"].num_nodes


def test_proin_needs_no_mode_nodes(av1_processed: ProcessedRoot) -> None:
    """The data module's mode nodes (num_modes > 0) only let ProIn check K: same output without."""
    from proin_pyg.data import ScenarioDataModule
    from proin_pyg.nn import ProIn

    maps = str(av1_processed.kwargs["map_dir"])
    batches = []
    for k in (6, 0):
        dm = ScenarioDataModule(root=str(av1_processed.root), map_dir=maps, val_split="forecasting_sample",
                                train_split=None, test_split=None, num_modes=k, batch_size=5)
        dm.setup("validate")
        batches.append(next(iter(dm.val_dataloader())))
    assert "mode" in batches[0].node_types and "mode" not in batches[1].node_types
    torch.manual_seed(0)
    net = ProIn(hidden=16).eval()
    with torch.no_grad():
        a, b = net(batches[0]), net(batches[1])
    assert torch.equal(a.traj, b.traj) and torch.equal(a.prob, b.prob)
