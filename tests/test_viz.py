"""Scene plots: PNG size, history reconstruction, the attention helper and the Lightning callback."""
from __future__ import annotations

import warnings

import matplotlib
import matplotlib.colors
import matplotlib.text
import numpy as np
import pytest
import torch
from matplotlib.collections import LineCollection
from matplotlib.image import imread
from torch_geometric.data import HeteroData

from proin_pyg import viz

T, F, K = 5, 6, 3


def _scene(scenario_id: str = "2645", shift: float = 0.0) -> HeteroData:
    """2 agents (focal first), 4 lane nodes along y = 0 and y = 3.5."""
    data = HeteroData()
    data.scenario_id = scenario_id
    data.city = "MIA"
    data.origin = torch.zeros(1, 2)
    data.rotation = torch.eye(2)[None]
    x = torch.zeros(2, T, 3)
    x[:, 1:, 0] = 1.0  # 1 m/step along +x
    x[:, :, 2] = 1.0
    x[1, :2] = 0.0  # agent 1 observed from step 2 on (first valid displacement 0)
    x[1, 2:, 2] = 1.0
    x[1, 2, 0] = 0.0
    data["agent"].x = x
    data["agent"].pos = torch.tensor([[0.0, 0.0], [-5.0, 3.5 + shift]])
    data["agent"].y = torch.stack([torch.arange(1, F + 1.0), torch.zeros(F)], -1).repeat(2, 1, 1)
    data["agent"].y_valid = torch.ones(2, F, dtype=torch.bool)
    data["agent"].is_focal = torch.tensor([True, False])
    data["agent"].is_scored = torch.tensor([True, False])
    data["agent"].track_id = ["a", "b"]
    lane_pos = torch.tensor([[-5.0, 0.0], [5.0, 0.0], [-5.0, 3.5], [5.0, 3.5]])
    delta = torch.tensor([[10.0, 0.0]]).repeat(4, 1)
    data["lane"].x = torch.cat([delta, lane_pos, torch.zeros(4, 4)], 1)
    data["lane"].pos = lane_pos
    data["lane"].lane_id = torch.tensor([1, 1, 2, 2])
    return data


def _pred(n: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    steps = torch.arange(1, F + 1.0)
    traj = torch.stack([torch.stack([steps, steps * (k - 1) * 0.3], -1) for k in range(K)])
    return traj.repeat(n, 1, 1, 1), torch.tensor([[0.6, 0.3, 0.1]]).repeat(n, 1)


def test_agent_histories():
    hist = viz.agent_histories(_scene()["agent"].x, _scene()["agent"].pos)
    np.testing.assert_allclose(hist[0, :, 0], [-4, -3, -2, -1, 0])
    assert np.isnan(hist[1, :2]).all()
    np.testing.assert_allclose(hist[1, 2:], [[-7, 3.5], [-6, 3.5], [-5, 3.5]])


def test_lane_attention_sums_per_lane():
    edge_index = torch.tensor([[0, 1, 2, 1, 3, 2],   # lane (source)
                               [7, 7, 7, 5, 7, 7]])  # target
    weights = torch.tensor([[0.2, 0.4], [0.1, 0.1], [0.3, 0.1], [9.0, 9.0], [0.0, 0.2], [0.1, 0.3]])
    out = viz.lane_attention(edge_index, weights, target_index=7, num_lanes=5)
    torch.testing.assert_close(out, torch.tensor([0.3, 0.1, 0.4, 0.1, 0.0]))
    one_channel = viz.lane_attention(edge_index, weights[:, 0], 5, 5)
    torch.testing.assert_close(one_channel, torch.tensor([0.0, 9.0, 0.0, 0.0, 0.0]))


def _texts(fig) -> list[str]:
    return [t.get_text() for t in fig.findobj(matplotlib.text.Text)]


def _legend_rows(fig) -> list[list[str]]:
    """The legend's labels row by row (matplotlib fills its columns top to bottom)."""
    legend = fig.legends[0]
    texts = [t.get_text() for t in legend.get_texts()]
    rows = len(texts) // legend._ncols
    return [texts[i::rows] for i in range(rows)]


def _scene_axes(fig):
    return [ax for ax in fig.axes if ax.get_label() != viz.COLORBAR_AXES]


@pytest.mark.parametrize("focal_only", [False, True])
def test_plot_scene_png_legend_scale_bar(tmp_path, focal_only):
    traj, prob = _pred()
    if focal_only:
        traj, prob = traj[0], prob[0]
    path = tmp_path / "scene.png"
    fig = viz.plot_scene(_scene(), traj, prob, path, title="test")
    img = imread(path)
    assert img.shape[:2] == (round(fig.get_figheight() * viz.DPI), 800)
    assert img[..., :3].std() > 0  # something was drawn
    # read row by row: the scene's elements, then one entry per forecast with its probability
    assert _legend_rows(fig) == [
        ["focal agent: history, position at T", "focal ground truth",
         "other agents: history, position at T"],
        ["other agents' ground truth", "lane centerlines", " "],
        ["forecast, p = 0.60", "forecast, p = 0.30", "forecast, p = 0.10"]]
    (ax,) = _scene_axes(fig)
    half = (ax.get_xlim()[1] - ax.get_xlim()[0]) / 2  # 30 m: the view is 60 m wide
    assert half == 30.0 and "10 m" in _texts(fig)  # the largest round length <= 60 m / 5
    assert not any(a.get_label() == viz.COLORBAR_AXES for a in fig.axes)  # no attention, no bar
    fig.clear()


def test_legend_names_only_what_the_scene_has():
    scene = _scene()
    scene["agent"].y_valid = torch.zeros(2, F, dtype=torch.bool)  # a test split: no futures
    fig = viz.plot_scene(scene, *[t[0] for t in _pred()])
    labels = [label for row in _legend_rows(fig) for label in row]
    assert "focal ground truth" not in labels and "other agents' ground truth" not in labels
    assert "other agents: history, position at T" in labels


def test_attention_emphasises_lanes_with_one_colour_scale(tmp_path):
    traj, prob = _pred()
    att = {"m2a_e": torch.tensor([0.1, 0.6, 0.0, 0.3]), "m2a_s": torch.tensor([0.25] * 4),
           "m2a_m": torch.tensor([0.0, 0.0, 0.2, 0.8])}
    fig = viz.plot_attention_stages(_scene(), att, tmp_path / "stages.png", traj[0], prob[0])
    img = imread(tmp_path / "stages.png")
    assert img.shape[:2] == (round(fig.get_figheight() * viz.DPI), round(fig.get_figwidth() * viz.DPI))
    bars = [ax for ax in fig.axes if ax.get_label() == viz.COLORBAR_AXES]
    assert len(bars) == 1  # one bar for the three panels: 0 % .. 80 %, the largest share
    assert bars[0].get_ylim() == pytest.approx((0.0, 80.0))
    assert bars[0].get_ylabel() == viz.ATTENTION_LABEL
    panels = _scene_axes(fig)
    assert [ax.get_title() for ax in panels] == [viz.STAGE_TITLES[s] for s in viz.STAGES]
    for ax, stage in zip(panels, viz.STAGES):
        lanes, emphasis = [c for c in ax.collections if isinstance(c, LineCollection)][:2]
        assert len(lanes.get_segments()) == 4  # the light lane graph: every lane node
        shares = att[stage][att[stage] > 0].sort().values
        widths = emphasis.get_linewidths()  # attended lanes only, weakest first: wider with more
        assert len(widths) == len(shares) and list(widths) == sorted(widths)
    m2a_m = [c for c in panels[2].collections if isinstance(c, LineCollection)][1]
    assert m2a_m.get_linewidths()[-1] == pytest.approx(4.5)  # 80 %: the top of the scale
    m2a_s = [c for c in panels[1].collections if isinstance(c, LineCollection)][1]
    # uniform: alike, at (25 / 80)^2 of the quadratic scale
    assert m2a_s.get_linewidths() == pytest.approx([1.0 + 3.5 * (25 / 80) ** 2] * 4)
    with pytest.raises(ValueError, match="lane nodes"):
        viz.plot_scene(_scene(), traj, prob, attention=torch.rand(3))


def test_same_colours_in_scene_and_attention_plots():
    traj, prob = _pred()
    att = {"m2a_e": torch.tensor([0.1, 0.6, 0.0, 0.3]), "m2a_m": torch.tensor([0.0, 0.0, 0.2, 0.8])}
    item = {"data": _scene(), "traj": traj[0], "prob": prob[0], "attention": att}
    figs = viz.plot_scene_outputs(item)
    assert set(figs) == {"scene", "attention"}
    styles = []
    for fig in figs.values():
        for ax in _scene_axes(fig):
            lines = {tuple(matplotlib.colors.to_rgba(line.get_color())) for line in ax.get_lines()}
            styles.append(lines)
        assert "forecast, p = 0.60" in _legend_rows(fig)[-1]
    assert all(s == styles[0] for s in styles)  # agents, truths and forecasts alike everywhere
    assert matplotlib.colors.to_rgba(viz.FOCAL_COLOR) in styles[0]
    # the scene plot emphasises M2A_m's lanes in the colours of the M2A_m panel (one scale)
    (scene_ax,) = _scene_axes(figs["scene"])
    m2a_m_ax = _scene_axes(figs["attention"])[1]
    emphasis = [[c for c in ax.collections if isinstance(c, LineCollection)][1]
                for ax in (scene_ax, m2a_m_ax)]
    np.testing.assert_array_equal(emphasis[0].get_colors(), emphasis[1].get_colors())
    np.testing.assert_array_equal(emphasis[0].get_linewidths(), emphasis[1].get_linewidths())
    assert figs["scene"].axes[-1].get_ylabel() == viz.SCENE_ATTENTION[0][1]


def test_scene_files(tmp_path):
    traj, prob = _pred()
    paths = viz.plot_scene_files([_scene("s1"), _scene("s2")], [traj, traj], [prob, prob],
                                 tmp_path / "out", prefix="val_")
    assert [p.name for p in paths] == ["val_s1.png", "val_s2.png"]
    assert all(p.stat().st_size > 0 for p in paths)


class _FakeModel(torch.nn.Module):
    """Mimics the network output: traj [H, N, K, F, 2], prob [H, N, K], attention per stage."""

    def forward(self, batch):
        n = batch["agent"].num_nodes
        traj, prob = _pred(n)
        lane_to_agent = torch.stack([torch.arange(batch["lane"].num_nodes),
                                     batch["lane"].batch * 2])  # every lane -> its focal agent
        w = torch.rand(lane_to_agent.shape[1], 4)
        mode_ei = torch.stack([lane_to_agent[0], lane_to_agent[1] * K])
        return {"traj": traj[None], "prob": prob[None],
                "attention": {"m2a_e": [(lane_to_agent, w)], "m2a_s": [(lane_to_agent, w)],
                              "m2a_m": [(mode_ei, w)]}}


@pytest.mark.slow
def test_scene_outputs_and_callback(tmp_path):
    from torch_geometric.data import Batch

    batch = Batch.from_data_list([_scene("s1"), _scene("s2", 1.0), _scene("s3")])
    out = _FakeModel()(batch)
    scenes = viz.scene_outputs(batch, out, num_scenes=2)
    assert len(scenes) == 2 and scenes[1]["data"].scenario_id == "s2"
    assert scenes[0]["traj"].shape == (K, F, 2)
    assert set(scenes[0]["attention"]) == {"m2a_e", "m2a_s", "m2a_m"}
    w = out["attention"]["m2a_e"][0][1]
    torch.testing.assert_close(scenes[1]["attention"]["m2a_e"], w[4:8].mean(1))

    pl = pytest.importorskip("lightning.pytorch")

    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.model = _FakeModel()

    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    class Writer:  # records what a SummaryWriter would write
        def __init__(self):
            self.figures = []

        def add_figure(self, tag, figure, global_step=None, close=True):
            self.figures.append((tag, global_step, len(figure.axes)))

    class RecordingTensorBoard(TensorBoardLogger):
        @property
        def experiment(self):
            self.__dict__.setdefault("_writer", Writer())
            return self.__dict__["_writer"]

    tb = RecordingTensorBoard(str(tmp_path / "tb"))

    class Trainer:  # the attributes PlotCallback reads
        sanity_checking, is_global_zero, current_epoch, global_step = False, True, 0, 7
        datamodule, default_root_dir = None, str(tmp_path)
        logger = None
        loggers = [CSVLogger(str(tmp_path / "csv")), tb]  # TensorBoard need not be the first
        val_dataloaders = [[batch]]

    cb = viz.PlotCallback(num_scenes=2)
    assert isinstance(cb, pl.Callback)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # a plotting failure becomes a UserWarning
        cb.on_validation_epoch_end(Trainer(), Module())
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert pngs == ["epoch000_s1.png", "epoch000_s1_attention.png",
                    "epoch000_s2.png", "epoch000_s2_attention.png"]
    # the same figures went to TensorBoard: scene (axes + colour bar), attention (3 + bar)
    assert tb.experiment.figures == [("val_scene/0", 7, 2), ("val_attention/0", 7, 4),
                                     ("val_scene/1", 7, 2), ("val_attention/1", 7, 4)]



def test_callback_and_files_keep_names_from_data_inside_their_folder(tmp_path):
    from torch_geometric.data import Batch

    pl = pytest.importorskip("lightning.pytorch")
    batch = Batch.from_data_list([_scene("../../escaped")])

    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.model = _FakeModel()

    class Trainer:
        sanity_checking, is_global_zero, current_epoch, global_step = False, True, 0, 0
        datamodule, logger, default_root_dir = None, None, str(tmp_path / "run")
        val_dataloaders = [[batch]]

    with pytest.warns(UserWarning, match="not a plain file name"):
        viz.PlotCallback(num_scenes=1).on_validation_epoch_end(Trainer(), Module())
    traj, prob = _pred(1)
    with pytest.raises(ValueError, match="not a plain file name"):
        viz.plot_scene_files([_scene("/tmp/escaped-abs")], [traj], [prob], tmp_path / "files")
    assert not list(tmp_path.rglob("escaped*")) and not list(__import__("pathlib").Path("/tmp").glob("escaped-abs*"))


@pytest.mark.parametrize("every, last, plotted", [
    (1, False, [1, 2, 3, 4, 5, 6, 7, 8]), (3, False, [3, 6]), (0, False, []),
    (0, True, [8]), (3, True, [3, 6, 8])])
def test_plot_callback_epochs(every: int, last: bool, plotted: list[int]) -> None:
    """Issue 27: ``every_n_epochs: 0, last_epoch: true`` plots once, after the last of 8 epochs."""
    from types import SimpleNamespace

    cb = viz.PlotCallback(every_n_epochs=every, last_epoch=last)
    due = [e + 1 for e in range(8) if cb.due(SimpleNamespace(current_epoch=e, max_epochs=8))]
    assert due == plotted
