"""Baselines evaluated under the same metrics as ProIn.

``ConstantVelocity`` extrapolates each agent's last observed velocity (the mean of the last
``window`` valid displacements) over the F future steps; one mode with probability 1. It has no
parameters and plugs into :class:`proin_pyg.module.ProInModule` like the network
(``model: class_path: proin_pyg.baselines.ConstantVelocity``) for ``validate``/``test``/``predict``.
The one-stage baseline of Table I is ``conf/ablation/one_stage.yaml``.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData

from proin_pyg.nn import ProInOutput


class ConstantVelocity(nn.Module):
    """Constant-velocity forecasts.

    Args:
        future_steps: F.
        window: number of last history steps whose valid displacements are averaged.
    """

    num_modes = 1

    def __init__(self, future_steps: int = 30, window: int = 1) -> None:
        super().__init__()
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.future_steps = future_steps
        self.window = window

    def forward(self, data: HeteroData) -> ProInOutput:
        """traj [1, N, 1, F, 2], logits [1, N, 1] (zeros), prob [1, N, 1] (ones)."""
        x: Tensor = data["agent"].x  # [N, T, 3]
        disp, valid = x[:, -self.window:, :2], x[:, -self.window:, 2:3]
        count = valid.sum(dim=1).clamp(min=1.0)
        velocity = (disp * valid).sum(dim=1) / count  # [N, 2] metres per step
        steps = torch.arange(1, self.future_steps + 1, dtype=x.dtype, device=x.device)
        traj = data["agent"].pos[:, None, :] + steps[None, :, None] * velocity[:, None, :]
        traj = traj[None, :, None]  # [1, N, 1, F, 2]
        logits = torch.zeros(traj.shape[:3], dtype=x.dtype, device=x.device)
        return ProInOutput(traj=traj, logits=logits, prob=torch.ones_like(logits))
