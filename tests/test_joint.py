"""The joint (multi-world) decoder, its world-level loss and the scenes that keep every scored agent
(issue 24, items 2 and 7).

Expected values are computed by hand from the definitions in docs/choices.md ("joint decoder"), read
from the raw AV2 parquet files, or (the single-agent fingerprints) recorded from the code before the
joint decoder existed (commit 74b218b).
"""
from __future__ import annotations

import hashlib
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from torch_geometric.data import Batch

from graphs import random_scene, one_thread
from proin_pyg.data.av2 import build_av2_scene
from proin_pyg.data.datasets import Argoverse2Dataset
from proin_pyg.losses import WorldLoss
from proin_pyg.nn import ProIn
from proin_pyg.nn.joint import JointDecoder, mode_mode_edges, scene_mean, world_graph
from proin_pyg.worlds import first_of_scene, world_probabilities


def _sha(*arrays: torch.Tensor) -> str:
    return hashlib.sha256(b"".join(a.detach().cpu().numpy().tobytes() for a in arrays)).hexdigest()


#: (constructor args, seed, scenes, sha256 of the state_dict keys, of the weights, of traj + logits),
#: recorded by building the same networks with the code of commit 74b218b (before the joint decoder)
FINGERPRINTS = [
    (dict(hidden=16, kernels="reference"), 7, [(5, 40, 1), (4, 30, 2)], (1, 2, 4),
     "d782323e084e3b7d480bc8b750cad20107ecdb3b94f0582f89c2cc3526279400",
     "a635f0a51bd5873ca2fbf75e0307780bd3aa8732160e0001dbcc9b73256d595c",
     "ae0a9b769193e16c6aae9897cdfcd278b0d2eb90077f2a5e857da7df0b734448"),
    (dict(hidden=16, dilations=(1, 2, 4, 8), m2a_layers=2, num_heads=2, zero_init_residual=True,
          detach_scores="offsets", kernels="auto"), 11, [(5, 40, 3), (3, 30, 4)], (1, 2, 4, 8),
     "8d09d493c303806229c89e4dec7b7b8b2e7cd033d4b55a7dc33bef7e92fed875",
     "67842b088ebdf91515942f5eb37ca848b5c2c3bb2cc7943c0b4cab0db6d278f9",
     "7258e82dd9b7c112d99223b02eca94ac6ed74cc6b202442bd8da0f6cbd6f72b6"),
]


@pytest.mark.parametrize("joint_off", [{}, {"joint_worlds": False}])
@pytest.mark.parametrize("args, seed, scenes, dilations, keys, weights, outputs", FINGERPRINTS)
def test_single_agent_network_is_bit_equal_to_the_one_before_the_joint_decoder(
        joint_off, args, seed, scenes, dilations, keys, weights, outputs) -> None:
    torch.manual_seed(seed)
    args = dict(args)
    kernels = args.pop("kernels")  # how it runs: an execution option since issue 27
    net = ProIn(hist_steps=20, future_steps=30, **args, **joint_off).eval()
    net.set_kernels(kernels)
    state = net.state_dict()
    assert hashlib.sha256("|".join(state).encode()).hexdigest() == keys
    assert _sha(*state.values()) == weights
    batch = Batch.from_data_list([random_scene(n, lanes, dilations=dilations, seed=s)
                                  for n, lanes, s in scenes])
    with torch.no_grad(), one_thread():  # recorded at one thread: two sum in another order
        out = net(batch)
    assert hashlib.sha256(out.traj.numpy().tobytes() + out.logits.numpy().tobytes()).hexdigest() == outputs


def test_mode_mode_edges_repeat_each_agent_edge_per_mode() -> None:
    ei = torch.tensor([[0, 2], [1, 1]])  # agent 0 -> 1, agent 2 -> 1
    attr = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    got, got_attr = mode_mode_edges(ei, attr, 2)
    # modes i*2 + k: (0 -> 2), (1 -> 3), (4 -> 2), (5 -> 3)
    assert got.tolist() == [[0, 1, 4, 5], [2, 3, 2, 3]]
    assert got_attr.tolist() == [[1.0, 2.0], [1.0, 2.0], [3.0, 4.0], [3.0, 4.0]]


def test_mode_k_interacts_only_with_mode_k_of_its_neighbours() -> None:
    torch.manual_seed(0)
    k, hidden = 3, 8
    dec = JointDecoder(hidden, k, 4, 0)
    ei = torch.tensor([[0, 1, 2], [1, 2, 0]])
    one_scene, all_scored = torch.zeros(3, dtype=torch.long), torch.ones(3, dtype=torch.bool)
    world = world_graph(ei, torch.randn(3, 2), one_scene, all_scored, 1, k)
    modes = torch.randn(3 * k, hidden, requires_grad=True)
    out, _ = dec.w2w(modes, modes, world.edge_index, world.edge_attr)
    for target in range(3 * k):
        (grad,) = torch.autograd.grad(out[target].sum(), modes, retain_graph=True)
        touched = {row for row in range(3 * k) if grad[row].abs().sum() > 0}
        assert touched and all(row % k == target % k for row in touched), target


def test_scene_mean_and_world_probabilities_by_hand() -> None:
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])
    scene = torch.tensor([0, 0, 1, 1])
    weight = torch.tensor([True, True, False, True])
    assert scene_mean(x, scene, weight, 3).tolist() == [[2.0, 3.0], [7.0, 8.0], [0.0, 0.0]]
    prob = torch.tensor([[0.5, 0.5], [0.1, 0.9], [1.0, 0.0], [0.2, 0.8]])
    assert torch.allclose(world_probabilities(prob, scene, weight, 2), torch.tensor([[0.3, 0.7], [0.2, 0.8]]))
    assert first_of_scene(torch.tensor([0, 0, 2, 2, 2]), 3).tolist() == [0, 5, 2]


def test_joint_network_gives_one_probability_per_world_and_scene() -> None:
    torch.manual_seed(0)
    net = ProIn(hidden=16, joint_worlds=True).eval()
    net.set_kernels("reference")
    scenes = [random_scene(5, 40, seed=1), random_scene(4, 30, seed=2)]
    for s in scenes:
        s["agent"].is_scored[:3] = True  # three scored agents
    with torch.no_grad():
        both = net(Batch.from_data_list(scenes))
        alone = net(Batch.from_data_list(scenes[:1]))
    prob = both.prob[0]
    assert torch.equal(prob[:5], prob[:1].expand(5, -1)) and torch.equal(prob[5:], prob[5:6].expand(4, -1))
    assert torch.allclose(prob.sum(-1), torch.ones(9))
    assert not torch.allclose(prob[0], prob[5])
    # a scene's worlds do not depend on the other scenes of the batch
    assert torch.allclose(alone.prob[0], prob[:5], atol=1e-6)
    assert torch.allclose(alone.traj[0], both.traj[0, :5], atol=1e-5)
    assert {k for k in net.state_dict() if ".w2w." in k} and net.init_args["joint_worlds"] is True


def test_joint_decoder_refuses_the_self_ensemble() -> None:
    with pytest.raises(ValueError, match="num_heads=1"):
        ProIn(hidden=8, joint_worlds=True, num_heads=2)


def _shift(values: list[list[float]], steps: int = 2) -> torch.Tensor:
    """traj [N, K, F, 2]: agent i, mode k at (values[i][k], 0) for every step."""
    v = torch.tensor(values)
    return torch.stack([v, torch.zeros_like(v)], -1)[:, :, None].expand(-1, -1, steps, -1).clone()


def test_world_loss_by_hand() -> None:
    # two scored agents, K = 2, ground truth at the origin: endpoint errors a0 (0, 3), a1 (10, 4);
    # per agent the best modes are 0 and 1, the world means are 5 and 3.5: k̂ = 1 for both
    traj = _shift([[0.0, 3.0], [10.0, 4.0]])
    y, valid = torch.zeros(2, 2, 2), torch.ones(2, 2, dtype=torch.bool)
    prob = torch.tensor([[0.7, 0.3], [0.7, 0.3]])
    out = WorldLoss()(traj, prob, y, valid, stage=2, scene=torch.zeros(2, dtype=torch.long),
                      scored=torch.ones(2, dtype=torch.bool), num_scenes=1)
    phi = lambda d: d - 0.5  # smooth-L1 for |d| >= 1  # noqa: E731
    assert out["reg_l1"].item() == pytest.approx((phi(3) + phi(4)) / 2)
    assert out["reg_e"].item() == pytest.approx((9 + 16) / 2)
    hinge, brier = max(0.0, 0.7 + 0.2 - 0.3), 2.0 * (1 - 0.3) ** 2
    assert out["cls"].item() == pytest.approx((hinge + brier) / 2)
    s0, s1 = 8 / (4 + (0 + 100) / 2), 8 / (4 + (9 + 16) / 2)
    w1 = 1 / (1 + math.exp(s0 - s1))
    reg_a = 2 * ((1 - w1) * (0 + phi(10)) + w1 * (phi(3) + phi(4))) / (4 * 2)
    assert out["reg_a"].item() == pytest.approx(reg_a)
    assert out["loss"].item() == pytest.approx((hinge + brier) / 2 + 3.0 + reg_a + 0.2 * 12.5)


def test_world_loss_selects_by_scored_agents_and_regresses_every_supervised_one() -> None:
    # scene 0: scored a0, a1 as above (k̂ = 1) and an unscored a2 whose error (0 at k = 0, 50 at
    # k = 1) would flip the choice; scene 1: no scored agent, so its own agent selects (k̂ = 0)
    traj = _shift([[0.0, 3.0], [10.0, 4.0], [0.0, 50.0], [1.0, 2.0]])
    y, valid = torch.zeros(4, 2, 2), torch.ones(4, 2, dtype=torch.bool)
    scene = torch.tensor([0, 0, 0, 1])
    scored = torch.tensor([True, True, False, False])
    prob = torch.tensor([[0.7, 0.3]] * 3 + [[0.4, 0.6]])
    out = WorldLoss()(traj, prob, y, valid, stage=1, scene=scene, scored=scored, num_scenes=2)
    phi = lambda d: d - 0.5 if d >= 1 else 0.5 * d * d  # noqa: E731
    assert out["reg_l1"].item() == pytest.approx((phi(3) + phi(4) + phi(50) + phi(1)) / 4)
    cls0 = (max(0.0, 0.7 + 0.2 - 0.3) + 2 * 0.7 ** 2) / 2
    cls1 = (max(0.0, 0.6 + 0.2 - 0.4) + 2 * 0.6 ** 2) / 2
    assert out["cls"].item() == pytest.approx((cls0 + cls1) / 2)
    # the same probabilities given per scene [B, K]
    again = WorldLoss()(traj, prob[[0, 3]], y, valid, stage=1, scene=scene, scored=scored, num_scenes=2)
    assert again["loss"].item() == pytest.approx(out["loss"].item())


# ---------------------------------------------------------------------------------- keep_scored
def _scored_at_t(folder: Path) -> set[str]:
    """Scored tracks (object_category >= 2) observed at the last history step, from the parquet."""
    frame = pd.read_parquet(next(folder.glob("scenario_*.parquet")))
    rows = frame[(frame.object_category >= 2) & (frame.timestep == 49)]
    return set(rows.track_id.astype(str))


def test_keep_scored_keeps_every_scored_agent_of_the_real_scenes(av2_root: Path) -> None:
    dropped = 0
    for folder in sorted((av2_root / "train").iterdir()) + sorted((av2_root / "val").iterdir()):
        want = _scored_at_t(folder)
        wide = build_av2_scene(folder, keep_scored=True)
        kept = {t for t, s in zip(wide["agent"].track_id, wide["agent"].is_scored.tolist()) if s}
        assert want <= kept, folder.name
        pos, lanes = wide["agent"].pos[wide["agent"].is_scored], wide["lane"].pos
        # lanes around each scored agent (the nearest centerline segment within 30 m)
        assert torch.cdist(pos, lanes).amin(1).max() < 30.0, folder.name
        narrow = build_av2_scene(folder)
        dropped += len(want - set(narrow["agent"].track_id))
    assert dropped > 0  # the 100 m crop alone drops some (one train scene's scored agents lie 157 m out)


def test_keep_scored_changes_the_processed_folder_only_when_on(tmp_path: Path, av2_root: Path) -> None:
    folder = sorted((av2_root / "train").iterdir())[0]
    shutil.copytree(folder, tmp_path / "train" / folder.name)
    kw = dict(log=False, processed_root=tmp_path / "processed")
    def folder(**options) -> str:
        return Path(Argoverse2Dataset(tmp_path, "train", **kw, **options).processed_dir).name

    default, off = folder(), folder(keep_scored=False, scored_margin=20.0)
    on, on20 = folder(keep_scored=True), folder(keep_scored=True, scored_margin=20.0)
    assert default == off and len({default, on, on20}) == 3
