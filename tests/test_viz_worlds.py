"""The multi-agent scene plot (issue 24, item 6): all scored agents' trajectories of world k in one
colour, worlds ranked by probability and named in the legend, the ground truth dashed."""
from __future__ import annotations

import matplotlib.colors
import numpy as np
import torch
from matplotlib.image import imread
from torch_geometric.data import Batch, HeteroData

from proin_pyg import viz

T, F, K = 5, 6, 3


def _scene(scenario_id: str = "s1") -> HeteroData:
    """3 agents: the focal one and agent 2 scored, agent 1 not; 2 lane nodes."""
    data = HeteroData()
    data.scenario_id, data.city = scenario_id, "austin"
    data.origin, data.rotation = torch.zeros(1, 2), torch.eye(2)[None]
    x = torch.zeros(3, T, 3)
    x[:, 1:, 0] = 1.0
    x[:, :, 2] = 1.0
    data["agent"].x = x
    data["agent"].pos = torch.tensor([[0.0, 0.0], [-5.0, 3.5], [0.0, -7.0]])
    data["agent"].y = torch.stack([torch.arange(1, F + 1.0), torch.zeros(F)], -1)[None].repeat(3, 1, 1)
    data["agent"].y[2, :, 1] = -7.0
    data["agent"].y_valid = torch.ones(3, F, dtype=torch.bool)
    data["agent"].is_focal = torch.tensor([True, False, False])
    data["agent"].is_scored = torch.tensor([True, False, True])
    data["agent"].track_id = ["a", "b", "c"]
    data["lane"].pos = torch.tensor([[-5.0, 0.0], [5.0, 0.0]])
    delta = torch.tensor([[10.0, 0.0]]).repeat(2, 1)
    data["lane"].x = torch.cat([delta, data["lane"].pos, torch.zeros(2, 4)], 1)
    data["lane"].lane_id = torch.tensor([1, 1])
    return data


def _worlds(n: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """traj [n, K, F, 2]: agent i, world k ends at y = start + (k - 1) * 2; world probs [n, K]."""
    steps = torch.arange(1, F + 1.0)
    start = torch.tensor([0.0, 3.5, -7.0])[:n]
    traj = torch.stack([torch.stack([torch.stack([steps, s + (k - 1) * 2 * steps / F], -1)
                                     for k in range(K)]) for s in start])
    return traj, torch.tensor([[0.2, 0.5, 0.3]]).repeat(n, 1)


def _legend(fig) -> list[str]:
    return [t.get_text() for t in fig.legends[0].get_texts()]


def _line_colour(ax, xy: np.ndarray) -> list[str]:
    """Colours (hex) of the solid lines of ``ax`` drawn through exactly the points ``xy``."""
    return [matplotlib.colors.to_hex(line.get_color()) for line in ax.lines
            if line.get_linestyle() == "-" and np.array_equal(np.asarray(line.get_xydata()), xy)]


def test_plot_worlds_colours_each_world_names_it_and_dashes_the_truth(tmp_path) -> None:
    traj, prob = _worlds()
    path = tmp_path / "worlds.png"
    fig = viz.plot_worlds(_scene(), traj, prob[0], path)
    img = imread(path)
    assert img.shape[:2] == (round(fig.get_figheight() * viz.DPI), 800) and img[..., :3].std() > 0
    # the worlds by probability: mode 1 (0.5), mode 2 (0.3), mode 0 (0.2)
    labels = _legend(fig)
    worlds = [label for label in labels if label.startswith("world")]
    assert worlds == ["world 1 (mode 1), p = 0.50", "world 2 (mode 2), p = 0.30",
                      "world 3 (mode 0), p = 0.20"]
    assert "focal ground truth" in labels and "other agents' ground truth" in labels
    (ax,) = fig.axes
    rank = {1: 0, 2: 1, 0: 2}
    for k in range(K):
        colour = viz.draw.WORLD_COLORS[rank[k]]
        for i in (0, 2):  # both scored agents of world k in world k's colour
            assert _line_colour(ax, traj[i, k].numpy().astype(np.float64)) == [colour], (i, k)
        assert _line_colour(ax, traj[1, k].numpy().astype(np.float64)) == []  # agent 1 is not scored
    dashed = [line for line in ax.lines if line.get_linestyle() == "--"]
    assert len(dashed) == 3  # every agent's ground truth, dashed
    fig.clear()


class _JointModel(torch.nn.Module):
    def forward(self, data, return_attention: bool = False):
        traj, prob = _worlds()
        n = data["agent"].num_nodes
        return {"traj": traj.repeat(n // 3, 1, 1, 1)[None], "prob": prob.repeat(n // 3, 1)[None]}


def test_callback_of_a_multi_agent_module_plots_the_worlds(tmp_path) -> None:
    import lightning.pytorch as pl

    batch = Batch.from_data_list([_scene("s1"), _scene("s2")])
    items = viz.scene_outputs(batch, _JointModel()(batch), num_scenes=2, worlds=True)
    traj, prob = items[1]["worlds"]
    assert traj.shape == (3, K, F, 2)
    torch.testing.assert_close(prob, torch.tensor([0.2, 0.5, 0.3]))  # the scored agents' mean

    class Module(pl.LightningModule):
        multi_agent = True

        def __init__(self):
            super().__init__()
            self.model = _JointModel()

    class Trainer:  # the attributes PlotCallback reads
        sanity_checking, is_global_zero, current_epoch, global_step = False, True, 0, 0
        datamodule, default_root_dir, logger, loggers = None, str(tmp_path), None, []
        val_dataloaders = [[batch]]

    viz.PlotCallback(num_scenes=1).on_validation_epoch_end(Trainer(), Module())
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == ["epoch000_s1.png"]
    fig = viz.plot_scene_outputs(items[0])["scene"]
    assert [label for label in _legend(fig) if label.startswith("world")][0] == "world 1 (mode 1), p = 0.50"
