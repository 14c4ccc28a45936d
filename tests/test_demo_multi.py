"""The multi-agent demo's claim (issue 24, item 5) on a CPU-sized set: on generated AV2-format
scenes, the joint decoder after a short training beats the constant-velocity world (every scored
agent at its last velocity; one world, i.e. K copies) on avgMinFDE_6 of the generated val split.
100 generated scenes (80 train, 10 val), hidden 16, 500 Adam steps at 1e-2, torch seed 0 (measured
below; about 2 minutes of one CPU core). At this size other seeds land on both sides of the
baseline, so the test is a smoke test of the whole path at one measured seed; the claim at several
seeds is the full demo's, conf/demo_multi.yaml (3 of 3 seeds per arm under the baseline:
bench/README.md, "Multi-agent demo")."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch_geometric.loader import DataLoader

from graphs import one_thread
from proin_pyg import metrics_multi
from proin_pyg.baselines import ConstantVelocity
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.losses import WorldLoss
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn
from proin_pyg.worlds import scored_agents

STEPS = 500


def world_scores(module: ProInModule, loader: list) -> dict[str, float]:
    """The av2 world metrics (K = 6) of ``module`` over the scenes of ``loader``."""
    return metrics_multi.world_scores(module.eval().predict_modes, loader)


@pytest.mark.slow
def test_joint_decoder_beats_the_constant_velocity_world_on_generated_av2(tmp_path: Path) -> None:
    dm = GeneratedDataModule(format="av2", root=str(tmp_path / "gen"), num_scenes=100, seed=0, batch_size=8,
                             processed_root=str(tmp_path / "processed"), flip_p=0.0, mask_p=0.0,
                             test_split="val", dataset_kwargs={"keep_scored": True})
    dm.prepare_data()
    dm.setup("fit")
    with one_thread():  # the measured run below: one thread (two sum in another order)
        _train_and_compare(dm)


def _train_and_compare(dm: GeneratedDataModule) -> None:
    torch.manual_seed(0)
    net = ProIn(**dm.network_args(), hidden=16, joint_worlds=True, zero_init_residual=True)
    module = ProInModule(net, loss=WorldLoss(), multi_agent=True)
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)
    train = list(DataLoader(dm.dataset("train"), batch_size=8, shuffle=True))  # one order, every epoch
    val = list(DataLoader(dm.dataset("val"), batch_size=8))
    assert sum(int(scored_agents(b["agent"]).sum()) for b in val) > len(val)  # several per scene
    baseline = world_scores(ProInModule(ConstantVelocity(future_steps=60), multi_agent=True), val)
    module.train()
    for step in range(STEPS):
        opt.zero_grad()
        module.training_step(train[step % len(train)], 0).backward()
        opt.step()
    joint = world_scores(module, val)
    # measured (torch CPU, 10 val scenes, 42 scored agents): constant velocity 7.36 m
    # (avgMinADE_6 3.02, actorMR_6 0.405), joint decoder 6.72 m (2.78, 0.405); on the way 8.81 m
    # at 300 steps, 6.69 at 350, 7.38 at 450: a short, noisy training, above the baseline from ~350
    # (torch seed 1 of the same setting ends at 13.1 m, far above it: bench/README.md, bench/worlds.py)
    assert joint["avgMinFDE_6"] < baseline["avgMinFDE_6"], (joint, baseline)
