"""The multi-agent demo's claim (issue 24, item 5) on a CPU-sized set: on generated AV2-format
scenes, the joint decoder after a short training beats the constant-velocity world (every scored
agent at its last velocity; one world, i.e. K copies) on avgMinFDE_6 of the generated val split.
200 generated scenes (160 train, 20 val), hidden 32, 600 Adam steps at 3e-3 (3e-4 from step 540),
stage 2 from step 210, batch 8, one thread: 2 to 3 minutes of one CPU core. Measured at torch seeds
0, 1 and 2, the joint decoder ends 1.85 to 2.11 m under the baseline's 4.87 m (bench/README.md,
"Multi-agent demo"); the test runs seed 0. The full demo, conf/demo_multi.yaml, holds the claim on
500 scenes at 3 seeds per arm."""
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

STEPS = 600
LR_DROP = 540     # Adam's 3e-3 becomes 3e-4 here
STAGE2_FROM = 210  # eq:reg_s2 (stage 2) from here on


def world_scores(module: ProInModule, loader: list) -> dict[str, float]:
    """The av2 world metrics (K = 6) of ``module`` over the scenes of ``loader``."""
    return metrics_multi.world_scores(module.eval().predict_modes, loader)


@pytest.mark.slow
def test_joint_decoder_beats_the_constant_velocity_world_on_generated_av2(tmp_path: Path) -> None:
    dm = GeneratedDataModule(format="av2", root=str(tmp_path / "gen"), num_scenes=200, seed=0, batch_size=8,
                             processed_root=str(tmp_path / "processed"), flip_p=0.0, mask_p=0.0,
                             test_split="val", dataset_kwargs={"keep_scored": True})
    dm.prepare_data()
    dm.setup("fit")
    with one_thread():  # the measured run below: one thread (two sum in another order)
        _train_and_compare(dm)


def _train_and_compare(dm: GeneratedDataModule) -> None:
    torch.manual_seed(0)
    net = ProIn(**dm.network_args(), hidden=32, joint_worlds=True, zero_init_residual=True)
    module = ProInModule(net, loss=WorldLoss(), multi_agent=True, stage2_start_epoch=1)
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    train = list(DataLoader(dm.dataset("train"), batch_size=8, shuffle=True))  # one order, every epoch
    val = list(DataLoader(dm.dataset("val"), batch_size=8))
    assert sum(int(scored_agents(b["agent"]).sum()) for b in val) > len(val)  # several per scene
    baseline = world_scores(ProInModule(ConstantVelocity(future_steps=60), multi_agent=True), val)
    module.train()
    for step in range(STEPS):
        if step == LR_DROP:
            opt.param_groups[0]["lr"] = 3e-4
        if step == STAGE2_FROM:
            module.stage2_start_epoch = 0  # no Trainer: the epoch stays 0, so stage 2 starts here
        assert module.stage == (2 if step >= STAGE2_FROM else 1)
        opt.zero_grad()
        module.training_step(train[step % len(train)], 0).backward()
        opt.step()
    joint = world_scores(module, val)
    # measured (torch CPU, one thread, 20 val scenes): constant velocity 4.87 m; joint decoder at
    # torch seeds 0 / 1 / 2: 3.02 / 2.76 / 2.87 m, on the way 7.6 m at 150 steps, 5.6 at 300, 4.1-4.5
    # at 450 (bench/README.md, bench/worlds.py); a 1 m margin holds at every seed measured
    assert joint["avgMinFDE_6"] < baseline["avgMinFDE_6"] - 1.0, (joint, baseline)
