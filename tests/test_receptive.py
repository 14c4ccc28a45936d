"""Fused inference computes the map encoder at the lanes the output reads only
(``proin_pyg.nn.kernels.receptive``, issue 25): the premise (other lanes cannot change the output),
the lane sets on a hand-made graph, and the pruned network against the plain reference layers."""
from __future__ import annotations

import copy

import pytest
import torch

from graphs import one_thread, random_scene
from proin_pyg.data.transforms import AddModeNodes
from proin_pyg.nn import LaneConv, ProIn
from proin_pyg.nn.kernels import receptive


def test_lane_sets_on_a_chain_grow_by_one_hop_per_layer():
    # lanes 0 -> 1 -> 2 -> 3 -> 4 -> 5 (edge j -> i: i reads j), plus 5 -> 4 (a second relation)
    index = torch.tensor([[0, 1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 4]])
    needed = torch.zeros(6, dtype=torch.bool)
    needed[3] = True
    sets = receptive.lane_sets(needed, index, 2)
    assert [s.nonzero().squeeze(1).tolist() for s in sets] == [[1, 2, 3], [2, 3], [3]]
    needed[:] = False
    needed[4] = True  # 4 reads 3 and 5; 3 reads 2, 5 reads 4
    assert [s.nonzero().squeeze(1).tolist() for s in receptive.lane_sets(needed, index, 2)] == \
        [[2, 3, 4, 5], [3, 4, 5], [4]]


def test_nested_rows_make_every_lane_set_a_prefix():
    # lanes 0 -> 1 -> 2 -> 3 -> 4 -> 5 and 5 -> 4, as above; needed: lane 4
    index = torch.tensor([[0, 1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 4]])
    etype = torch.tensor([0, 0, 0, 0, 0, 1])
    needed = torch.zeros(6, dtype=torch.bool)
    needed[4] = True
    levels = receptive.lane_levels(needed, index, 2)  # S_0 = {2..5}, S_1 = {3, 4, 5}, S_2 = {4}
    assert receptive.set_sizes(levels, 2) == [4, 3, 1]
    rows = receptive.nested_rows(levels, [4, 3, 1], index, etype, 2)
    assert rows.order.tolist() == [4, 3, 5, 2]  # S_2, then S_1 minus S_2, then S_0 minus S_1
    assert rows.rank.tolist() == [-1, -1, 3, 1, 0, 2]
    # per target row of S_1 (lanes 4, 3, 5) and slot (self, relation 0, relation 1): row + 1 in
    # [0; x] of the first source, 0 for none: lane 4 reads 3 (r 0) and 5 (r 1), 3 reads 2, 5 reads 4
    assert rows.table.tolist() == [1, 2, 3, 2, 4, 0, 3, 1, 0]
    assert rows.extra_slot.numel() == 0 and rows.extra_counts == [0, 0]


def test_lane_conv_prefix_is_the_layers_rows():
    torch.manual_seed(0)
    conv = LaneConv(8, 3).eval()
    x = torch.randn(7, 8)
    # lane 3 reads 2 (r 2), 0 and 5 (both r 1: a slot with two edges), 6 reads 5 (r 2) and 3 (r 0)
    index = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 0, 5], [1, 2, 3, 4, 5, 6, 0, 3, 3]])
    etype = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1, 1])
    needed = torch.zeros(7, dtype=torch.bool)
    needed[[3, 6]] = True
    levels = receptive.lane_levels(needed, index, 1)
    rows = receptive.nested_rows(levels, receptive.set_sizes(levels, 1), index, etype, 3)
    assert rows.extra_counts == [1]
    with torch.no_grad():
        full = conv(x, index, etype)
        got = receptive.lane_conv_prefix(conv, x[rows.order], rows, 1)
    assert rows.order[:2].tolist() == [3, 6]
    torch.testing.assert_close(got, full[[3, 6]], rtol=0, atol=1e-6)


def _scene(lanes: int = 600, seed: int = 3):
    """A map larger than the agents' reach (about a third of the lanes read, as on AV1)."""
    return random_scene(num_agents=2, num_lanes=lanes, seed=seed)


def _lanes_outside(model: ProIn, scene) -> torch.Tensor:
    """The lanes no l2a source reaches within the map encoder's hops (computed from the edges
    here, independently of the module under test)."""
    reach = torch.zeros(scene["lane"].num_nodes, dtype=torch.bool)
    reach[scene["lane", "to", "agent"].edge_index[0]] = True
    edges = torch.cat([scene["lane", r, "lane"].edge_index for r in model.relations
                       if ("lane", r, "lane") in scene.edge_types], 1)
    for _ in range(len(model.map_encoder.convs)):
        reach = reach | torch.zeros_like(reach).index_fill_(0, edges[0][reach[edges[1]]], True)
    return (~reach).nonzero().squeeze(1)


def test_the_premise_lanes_beyond_the_receptive_field_change_nothing():
    torch.manual_seed(0)
    model = ProIn(hidden=16).eval()
    model.set_kernels("reference")
    scene = _scene()
    outside = _lanes_outside(model, scene)
    assert 0 < outside.numel() < scene["lane"].num_nodes
    moved = copy.copy(scene)
    moved["lane"].x = scene["lane"].x.clone()
    moved["lane"].x[outside] += 5.0
    with torch.no_grad(), one_thread():
        a, b = model(scene), model(moved)
    torch.testing.assert_close(a.traj, b.traj, rtol=0, atol=1e-5)
    torch.testing.assert_close(a.prob, b.prob, rtol=0, atol=1e-6)


@pytest.mark.parametrize("backend", ["fused", "auto"])
@pytest.mark.parametrize("lane_mode_edges", [False, True])
def test_fused_inference_on_the_needed_lanes_equals_the_reference(backend: str, lane_mode_edges: bool,
                                                                   monkeypatch: pytest.MonkeyPatch):
    torch.manual_seed(0)
    ref = ProIn(hidden=32, m2a_layers=2).eval()
    ref.set_kernels("reference")
    fused = copy.deepcopy(ref)
    fused.set_kernels(backend)
    scene = _scene()
    if lane_mode_edges:
        scene = AddModeNodes(lane_mode_edges=True)(scene)
    before = {k: v.clone() for k, v in scene["lane"].items() if torch.is_tensor(v)}
    ran = []
    real = receptive.needed_lanes_map_encoder

    def spy(*args):  # noqa: ANN002, ANN202
        out = real(*args)
        ran.append(out is not None)
        return out

    monkeypatch.setattr(receptive, "needed_lanes_map_encoder", spy)
    with torch.inference_mode(), one_thread():
        want, got = ref(scene), fused(scene)
    assert ran == [True], "the fused inference path did not run on the needed lanes"
    torch.testing.assert_close(got.traj, want.traj, rtol=0, atol=1e-4)
    torch.testing.assert_close(got.prob, want.prob, rtol=0, atol=1e-5)
    for key, value in before.items():  # forward never mutates its input
        assert torch.equal(scene["lane"][key], value)


def test_training_and_attention_run_the_whole_map_encoder(monkeypatch: pytest.MonkeyPatch):
    torch.manual_seed(0)
    model = ProIn(hidden=16).eval()
    model.set_kernels("fused")
    monkeypatch.setattr(receptive, "needed_lanes_map_encoder",
                        lambda *a: pytest.fail("pruned where it must not be"))
    scene = _scene(200)
    with torch.no_grad():
        out = model(scene, return_attention=True)
    assert out.attention["a2l"][0][1].size(0) == scene["agent", "to", "lane"].edge_index.size(1)
    model(scene).traj.sum().backward()  # gradient recorded: the whole encoder
    model.set_kernels("reference")
    with torch.no_grad():
        model(scene)


def test_a_scene_whose_lanes_are_all_read_runs_the_whole_encoder():
    torch.manual_seed(0)
    model = ProIn(hidden=16).eval()
    model.set_kernels("fused")
    scene = random_scene(num_agents=4, num_lanes=12, seed=1)  # a small map: every lane is close
    lane_index = torch.cat([scene["lane", r, "lane"].edge_index for r in model.relations
                            if ("lane", r, "lane") in scene.edge_types], 1)
    a = torch.zeros(4, 16)
    with torch.no_grad():
        out = receptive.needed_lanes_map_encoder(
            model.map_encoder, scene["lane"].x, a, scene["agent", "to", "lane"].edge_index,
            scene["agent", "to", "lane"].edge_attr, lane_index, torch.zeros(lane_index.size(1), dtype=torch.long),
            torch.stack([torch.arange(12), torch.zeros(12, dtype=torch.long)]), None)
    assert out is None
