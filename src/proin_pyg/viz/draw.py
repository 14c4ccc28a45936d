"""Scene drawing (matplotlib, Agg, no pyplot state): lanes, histories, ground truth, predictions and
map-attention overlays in the style of the paper's Fig. 4.

Everything is drawn in the scene frame of ``docs/schema.md`` (focal agent at the origin, heading
along +x), with matplotlib's Agg canvas used directly (``Figure`` + ``FigureCanvasAgg``), so the
global pyplot backend is left alone. Every plot uses one palette (the ``*_COLOR`` / ``*_CMAP``
constants), a legend strip under the panels (agents, truths, each focal forecast with its
probability), a scale bar in metres, and the lane graph drawn lightly; attention colours and widens
the lanes by their share of the focal agent's attention, on one scale with one colour bar per
figure. A scene plot is ``FIG_INCHES`` wide, each Fig. 4 panel ``PANEL_INCHES``, at ``DPI``.

Network outputs become plot inputs in :mod:`proin_pyg.viz.outputs`; the Lightning callback is
:mod:`proin_pyg.viz.callback`.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Colormap, ListedColormap, Normalize, PowerNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar
from torch import Tensor

from proin_pyg.files import atomic_path, output_file, plain_name

FIG_INCHES = 8.0  #: width of one scene panel
DPI = 100
STAGES = ("m2a_e", "m2a_s", "m2a_m")
STAGE_TITLES = {"m2a_e": "M2A$_e$", "m2a_s": "M2A$_s$", "m2a_m": "M2A$_m$ (most probable forecast)"}

# One palette for every plot (scene plots and the attention panels of Fig. 4).
LANE_COLOR = "#c9c9c9"  #: the lane graph, drawn lightly
FOCAL_COLOR = "#d62728"  #: the focal agent's history and position at T
TRUTH_COLOR = "black"  #: ground-truth futures (dashed)
OTHER_COLOR = "#1f77b4"  #: other agents' histories and positions at T
OTHER_TRUTH_COLOR = "#7f7f7f"  #: other agents' futures (dashed)
FORECAST_CMAP = "Greens"  #: focal forecasts, shade by probability
OTHER_FORECAST_COLOR = "#bcbd22"  #: forecasts of other scored agents
ATTENTION_CMAP = "Purples"  #: lanes by attention share
ATTENTION_GAMMA = 2.0  #: the attention colour scale's exponent (1: linear)
#: the part of ``ATTENTION_CMAP`` used: light enough at the top for the dashed truth to show
ATTENTION_CMAP_RANGE = (0.2, 0.8)
MIN_LABELLED_PROB = 0.05  #: forecast endpoints with a smaller probability get no label
PANEL_INCHES = 6.0  #: width of each panel of a multi-panel figure
LEGEND_ROW_INCHES = 0.2  #: height of one legend row (the legend strip is under the panels)
TITLE_INCHES = 0.45  #: height above the panels for the titles
COLORBAR_INCHES = 0.9  #: width of the colour-bar strip right of the panels
ATTENTION_LABEL = "share of the focal agent's attention (%)"
#: multi-agent worlds (:func:`plot_worlds`): one colour per world, by rank of probability
WORLD_COLORS = ("#2ca02c", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#8c564b",
                "#bcbd22", "#1f77b4", "#7f7f7f", "#d62728")
COLORBAR_AXES = "attention colour bar"  #: label of the colour bar's axes


def _np(value: Any) -> np.ndarray:
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def lane_attention(edge_index: Tensor, weights: Tensor, target_index: int, num_lanes: int) -> Tensor:
    """Per-lane attention of one target node.

    Args:
        edge_index: ``[2, E]`` lane (source) -> target edges.
        weights: ``[E, C]`` (or ``[E]``) per-edge, per-channel attention weights.
        target_index: the target node (agent, or mode node ``i*K + k`` for M2A_m).
        num_lanes: L.

    Returns:
        ``[L]``: for each lane, the sum over its edges into ``target_index`` of the mean over
        channels. For ProIn's softmax weights the values sum to 1 over the lanes (a share).
    """
    w = weights.detach().float()
    if w.ndim == 2:
        w = w.mean(dim=1)
    mask = edge_index[1] == target_index
    out = torch.zeros(num_lanes, dtype=w.dtype, device=w.device)
    return out.index_add_(0, edge_index[0][mask].to(w.device), w[mask])


def agent_histories(x: Tensor | np.ndarray, pos: Tensor | np.ndarray) -> np.ndarray:
    """Past positions from displacements: ``x [N, T, 3]`` (dx, dy, valid), ``pos [N, 2]`` ->
    ``[N, T, 2]`` with NaN on invalid steps; position at t = pos - sum of the displacements after t."""
    x, pos = _np(x).astype(np.float64), _np(pos).astype(np.float64)
    disp = x[..., :2]
    after = np.cumsum(disp[:, ::-1], axis=1)[:, ::-1]  # after[t] = sum_{s >= t} disp[s]
    after = np.concatenate([after[:, 1:], np.zeros_like(after[:, :1])], axis=1)  # sum_{s > t}
    hist = pos[:, None, :] - after
    hist[x[..., 2] <= 0] = np.nan
    return hist


def _lane_segments(data: Any) -> np.ndarray:
    """[L, 2, 2] start and end of each lane node's centerline segment."""
    lane = data["lane"]
    pos, delta = _np(lane.pos), _np(lane.x)[:, 0:2]
    return np.stack([pos - delta / 2, pos + delta / 2], axis=1)


def _draw_lanes(ax: Axes, data: Any) -> None:
    ax.add_collection(LineCollection(_lane_segments(data), colors=LANE_COLOR, linewidths=0.8,
                                     zorder=1))


def _attention_norm(attentions: Sequence[Any]) -> Normalize:
    """One colour scale for the given [L] shares, in per cent of the target's attention: from 0
    to the largest share, quadratic (``PowerNorm``, gamma ``ATTENTION_GAMMA``), so that the lanes
    attended most stand out and a uniform attention still reads as uniform."""
    peak = max((float(_np(a).max()) for a in attentions if _np(a).size), default=0.0)
    return PowerNorm(ATTENTION_GAMMA, 0.0, 100.0 * peak if peak > 0 else 1.0)


def _draw_attention(ax: Axes, data: Any, attention: Any, norm: Normalize) -> None:
    """Lanes coloured (``ATTENTION_CMAP``) and widened by their share of the attention."""
    segs = _lane_segments(data)
    a = 100.0 * _np(attention).astype(np.float64).reshape(-1)
    if a.shape[0] != segs.shape[0]:
        raise ValueError(f"attention has {a.shape[0]} values for {segs.shape[0]} lane nodes")
    keep = a > 0
    order = np.argsort(a[keep])  # the strongest drawn last, on top
    rel = np.clip(norm(a[keep][order]), 0.0, 1.0)
    cmap = colormaps[ATTENTION_CMAP]
    lo, hi = ATTENTION_CMAP_RANGE
    ax.add_collection(LineCollection(segs[keep][order], colors=cmap(lo + (hi - lo) * rel),
                                     linewidths=1.0 + 3.5 * rel, capstyle="round", zorder=2))


def _focal_index(data: Any) -> int:
    is_focal = _np(data["agent"].is_focal).astype(bool)
    return int(np.flatnonzero(is_focal)[0]) if is_focal.any() else 0


def _draw_agents(ax: Axes, data: Any, focal: int) -> list[np.ndarray]:
    """Histories, positions at T and ground truth; returns the focal points (for the view)."""
    agent = data["agent"]
    hist = agent_histories(agent.x, agent.pos)
    pos = _np(agent.pos)
    others = [i for i in range(hist.shape[0]) if i != focal]
    for i in others:
        ax.plot(hist[i, :, 0], hist[i, :, 1], color=OTHER_COLOR, lw=1.0, zorder=3)
    if others:
        ax.plot(pos[others, 0], pos[others, 1], "o", ms=3.5, color=OTHER_COLOR, zorder=5)
    ax.plot(hist[focal, :, 0], hist[focal, :, 1], color=FOCAL_COLOR, lw=2.2, zorder=4)
    ax.plot(*pos[focal], "o", ms=7, color=FOCAL_COLOR, mec="white", mew=0.8, zorder=9)
    pts = [hist[focal][~np.isnan(hist[focal, :, 0])]]
    if "y" in agent and "y_valid" in agent:
        y, valid = _np(agent.y), _np(agent.y_valid).astype(bool)
        for i in range(y.shape[0]):
            if valid[i].any():
                gt = np.where(valid[i][:, None], y[i], np.nan)
                is_f = i == focal
                ax.plot(gt[:, 0], gt[:, 1], color=TRUTH_COLOR if is_f else OTHER_TRUTH_COLOR,
                        lw=1.8 if is_f else 0.8, ls="--", zorder=8 if is_f else 3)
                if is_f:
                    pts.append(y[i][valid[i]])
    return pts


def _forecast_colors(prob: np.ndarray) -> np.ndarray:
    """[K, 4] RGBA of the focal forecasts: darker green for a more probable one."""
    peak = prob.max() if prob.size and prob.max() > 0 else 1.0
    return colormaps[FORECAST_CMAP](0.35 + 0.6 * np.clip(prob / peak, 0.0, 1.0))


def _draw_predictions(ax: Axes, traj: np.ndarray, prob: np.ndarray, focal: bool) -> None:
    """``traj [K, F, 2]``, ``prob [K]``; the focal agent's endpoints labelled with probabilities."""
    colors = _forecast_colors(prob) if focal else [OTHER_FORECAST_COLOR] * traj.shape[0]
    for k in np.argsort(prob):  # the most probable drawn last, on top
        ax.plot(traj[k, :, 0], traj[k, :, 1], color=colors[k], lw=1.6 if focal else 0.8, zorder=6)
        ax.plot(traj[k, -1, 0], traj[k, -1, 1], "o", color=colors[k], ms=4.5 if focal else 2.5,
                mec="white", mew=0.5, zorder=7)
        if focal and prob[k] >= MIN_LABELLED_PROB:
            ax.annotate(f"{prob[k]:.2f}", traj[k, -1], xytext=(4, 3), textcoords="offset points",
                        fontsize=8, color="#1b5e20", zorder=10)


def _frame(ax: Any, pts: np.ndarray, extent: Optional[float], margin: float) -> float:
    """Square, equal-aspect axes without ticks around ``pts`` [P, 2] (half width ``extent``, or the
    points' half span + ``margin``, at least 30 m); returns the half width."""
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    half = extent if extent is not None else max(30.0, float((hi - lo).max()) / 2 + margin)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return half


def _scale_bar(ax: Axes, half: float) -> None:
    """A bar of a round length (about a fifth of the view) in the lower right corner."""
    target = 2 * half / 5
    size = max((s for s in (1, 2, 5, 10, 20, 25, 50, 100, 200) if s <= target), default=1)
    ax.add_artist(AnchoredSizeBar(ax.transData, size, f"{size} m", "lower right", pad=0.6,
                                  frameon=False, size_vertical=half / 150, color="0.2",
                                  fontproperties={"size": 9}))


def draw_scene(ax: Axes, data: Any, traj: Any = None, prob: Any = None, attention: Any = None,
               agents: str = "scored", extent: Optional[float] = None,
               attention_norm: Optional[Normalize] = None) -> None:
    """Draw one scene on ``ax`` (see :func:`plot_scene` for the arguments; ``attention_norm``:
    the colour scale of the attention, in per cent, shared by the panels of one figure)."""
    focal = _focal_index(data)
    _draw_lanes(ax, data)
    if attention is not None:
        _draw_attention(ax, data, attention, attention_norm or _attention_norm([attention]))
    pts = _draw_agents(ax, data, focal)
    if traj is not None:
        t, p, rows, focal_row = _forecast_rows(data, traj, prob, agents, focal)
        for i in rows:
            _draw_predictions(ax, t[i], p[i], focal=i == focal_row)
        pts.append(t[focal_row].reshape(-1, 2))
    half = _frame(ax, np.concatenate([q for q in pts if q.size] or [np.zeros((1, 2))], axis=0),
                  extent, 15.0)
    _scale_bar(ax, half)


def _forecast_rows(data: Any, traj: Any, prob: Any, agents: str, focal: int
                   ) -> tuple[np.ndarray, np.ndarray, list[int], int]:
    """(traj [n, K, F, 2], prob [n, K], the rows to draw, the focal row)."""
    t = _np(traj).astype(np.float64)
    p = np.ones(t.shape[:-2]) / t.shape[-3] if prob is None else _np(prob).astype(np.float64)
    if t.ndim == 3:  # the focal agent's [K, F, 2]
        return t[None], p[None], [0], 0
    scored = _np(data["agent"].is_scored).astype(bool) if "is_scored" in data["agent"] \
        else np.zeros(t.shape[0], dtype=bool)
    sel = {"focal": [focal], "scored": sorted(set(np.flatnonzero(scored).tolist()) | {focal}),
           "all": list(range(t.shape[0]))}
    if agents not in sel:
        raise ValueError(f"agents must be 'focal', 'scored' or 'all', got {agents!r}")
    return t, p, sel[agents], focal


def _scene_elements(data: Any) -> tuple[bool, bool, bool]:
    """(focal truth drawn, other agents drawn, others' truth drawn): what the legend names."""
    agent = data["agent"]
    focal = _focal_index(data)
    valid = _np(agent.y_valid).astype(bool).any(axis=1) if "y_valid" in agent \
        else np.zeros(agent.num_nodes, dtype=bool)
    others = np.arange(valid.shape[0]) != focal
    return bool(valid[focal]), bool(others.any()), bool((valid & others).any())


def _legend_rows(data: Any, prob: Any, others_forecast: bool, columns: int) -> list[list[Line2D]]:
    """Legend rows of ``columns`` proxy artists: the scene's elements (those it has), then one
    entry per focal forecast with its probability (most probable first)."""
    truth, others, others_truth = _scene_elements(data)
    entries = [(True, Line2D([], [], color=FOCAL_COLOR, lw=2.2, marker="o", ms=6,
                             label="focal agent: history, position at T")),
               (truth, Line2D([], [], color=TRUTH_COLOR, lw=1.8, ls="--",
                              label="focal ground truth")),
               (others, Line2D([], [], color=OTHER_COLOR, lw=1.0, marker="o", ms=3.5,
                               label="other agents: history, position at T")),
               (others_truth, Line2D([], [], color=OTHER_TRUTH_COLOR, lw=0.8, ls="--",
                                     label="other agents' ground truth")),
               (True, Line2D([], [], color=LANE_COLOR, lw=0.8, label="lane centerlines"))]
    fixed = [handle for shown, handle in entries if shown]
    if others_forecast:
        fixed.append(Line2D([], [], color=OTHER_FORECAST_COLOR, lw=0.8,
                            label="forecasts of other scored agents"))
    forecasts = []
    if prob is not None:
        p = _np(prob).astype(np.float64).reshape(-1)
        colors = _forecast_colors(p)
        forecasts = [Line2D([], [], color=colors[k], lw=1.6, marker="o", ms=4.5,
                            label=f"forecast, p = {p[k]:.2f}") for k in np.argsort(-p, kind="stable")]
    rows = [group[i:i + columns] for group in (fixed, forecasts) for i in range(0, len(group), columns)]
    blank = Line2D([], [], alpha=0.0, label=" ")
    return [row + [blank] * (columns - len(row)) for row in rows]


def _legend_handles(rows: list[list[Line2D]]) -> list[Line2D]:
    """The handles in the order that makes matplotlib's column-major legend read row by row."""
    return [row[j] for j in range(len(rows[0])) for row in rows] if rows else []


def _figure(panels: int, attention: bool, legend_rows: int
            ) -> tuple[Figure, list[Axes], Optional[Axes]]:
    """A figure of ``panels`` square scene axes, a legend strip of ``legend_rows`` below and,
    with ``attention``, a colour-bar axes on the right (returned third)."""
    panel = FIG_INCHES if panels == 1 else PANEL_INCHES
    legend = 0.25 + LEGEND_ROW_INCHES * legend_rows
    width = panel * panels + (COLORBAR_INCHES if attention else 0.0)
    height = panel + TITLE_INCHES + legend
    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = [fig.add_axes(((j * panel + 0.1) / width, legend / height, (panel - 0.2) / width,
                          (panel - 0.2) / height)) for j in range(panels)]
    cax = None
    if attention:
        cax = fig.add_axes(((panels * panel + 0.1) / width, (legend + 0.6) / height,
                            0.18 / width, (panel - 1.4) / height), label=COLORBAR_AXES)
    return fig, axes, cax


def _finish(fig: Figure, rows: list[list[Line2D]], cax: Optional[Axes],
            norm: Optional[Normalize], label: str = ATTENTION_LABEL) -> None:
    """Legend strip under the panels (read row by row); colour bar of the attention."""
    fig.legend(handles=_legend_handles(rows), loc="lower center", ncol=len(rows[0]) if rows else 1,
               fontsize=8.5, frameon=False, bbox_to_anchor=(0.5, 0.005), columnspacing=1.2,
               handlelength=2.2)
    if cax is not None and norm is not None:
        bar = fig.colorbar(ScalarMappable(norm=norm, cmap=_attention_cmap()), cax=cax)
        # a quadratic scale crowds the small values: no ticks in its lowest tenth but 0
        ticks = [t for t in MaxNLocator(6).tick_values(norm.vmin, norm.vmax)
                 if norm.vmin <= t <= norm.vmax and (t == norm.vmin or norm(t) >= 0.1)]
        bar.set_ticks(ticks)
        bar.set_label(label, fontsize=9)
        bar.ax.tick_params(labelsize=8)


def _layout(data: Any, traj: Any, prob: Any, agents: str, panels: int, attention: bool
            ) -> tuple[Figure, list[Axes], Optional[Axes], list[list[Line2D]]]:
    """The figure with room for its legend: (figure, panel axes, colour-bar axes, legend rows)."""
    rows = _legend_rows(data, _focal_prob(data, traj, prob), _others_forecast(data, traj, agents),
                        3 if panels == 1 else 6)
    fig, axes, cax = _figure(panels, attention, len(rows))
    return fig, axes, cax, rows


def _attention_cmap() -> Colormap:
    """``ATTENTION_CMAP`` over ``ATTENTION_CMAP_RANGE``, as :func:`_draw_attention` maps the shares."""
    base = colormaps[ATTENTION_CMAP]
    return ListedColormap(base(np.linspace(*ATTENTION_CMAP_RANGE, 256)))


def _scenario_id(data: Any) -> Optional[str]:
    sid = getattr(data, "scenario_id", None)
    if isinstance(sid, (list, tuple)):
        sid = sid[0] if sid else None
    return None if sid is None else str(sid)


def _default_title(data: Any) -> str:
    sid = _scenario_id(data)
    city = getattr(data, "city", None)
    city = city[0] if isinstance(city, (list, tuple)) and city else city
    text = f"scenario {sid}" if sid is not None else ""
    return f"{text} ({city})" if city else text


def _save(fig: Figure, path: Optional[str | os.PathLike]) -> None:
    if path is not None:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=DPI, format="png")


def _others_forecast(data: Any, traj: Any, agents: str) -> bool:
    if traj is None or _np(traj).ndim == 3 or agents == "focal":
        return False
    scored = _np(data["agent"].is_scored).astype(bool) if "is_scored" in data["agent"] else None
    return agents == "all" or (scored is not None and int(scored.sum()) > 1)


def _focal_prob(data: Any, traj: Any, prob: Any) -> Any:
    if prob is None:
        return None if traj is None else np.full(_np(traj).shape[-3], 1.0 / _np(traj).shape[-3])
    p = _np(prob)
    return p if p.ndim == 1 else p[_focal_index(data)]


def plot_scene(data: Any, traj: Any = None, prob: Any = None,
               path: Optional[str | os.PathLike] = None, attention: Any = None,
               title: Optional[str] = None, agents: str = "scored",
               extent: Optional[float] = None, attention_label: str = ATTENTION_LABEL,
               attention_norm: Optional[Normalize] = None) -> Figure:
    """Plot one scene; returns the ``Figure`` and writes a PNG if ``path`` is given.

    The lane graph is drawn lightly; with ``attention`` the lanes are coloured and widened by
    their share of it (colour bar on the right). A legend under the scene names every element,
    with each focal forecast's probability; a scale bar gives metres. 800 x 945 px
    (``FIG_INCHES`` wide at ``DPI``; 90 px more with attention).

    Args:
        data: a single-scene ``HeteroData`` per ``docs/schema.md``.
        traj: ``[N, K, F, 2]`` (all agents) or ``[K, F, 2]`` (focal only), scene frame.
        prob: ``[N, K]`` or ``[K]``; the forecasts' shade follows it (uniform if None).
        path: PNG file to write.
        attention: optional ``[L]`` attention of the focal agent over the lane nodes (a share:
            ProIn's weights sum to 1 over the lanes).
        title: axes title (default: the scenario id and city).
        agents: with ``[N, K, F, 2]``: draw predictions of ``'focal'``, ``'scored'`` or ``'all'``.
        extent: half-width of the view in metres (default: fit the focal agent, at least 30 m).
        attention_label: the colour bar's label.
        attention_norm: the attention's colour scale in per cent (default: 0 to its largest
            share); :func:`plot_scene_outputs` passes that of the attention panels, so that a
            lane has the same colour in both plots.
    """
    fig, (ax,), cax, rows = _layout(data, traj, prob, agents, 1, attention is not None)
    if attention is not None and attention_norm is None:
        attention_norm = _attention_norm([attention])
    draw_scene(ax, data, traj, prob, attention, agents, extent, attention_norm)
    ax.set_title(_default_title(data) if title is None else title, fontsize=11)
    _finish(fig, rows, cax, attention_norm, attention_label)
    _save(fig, path)
    return fig


def plot_attention_stages(data: Any, attention_by_stage: Mapping[str, Any],
                          path: Optional[str | os.PathLike] = None, traj: Any = None,
                          prob: Any = None, extent: Optional[float] = None,
                          title: Optional[str] = None) -> Figure:
    """Fig. 4: one panel per stage (``m2a_e``, ``m2a_s``, ``m2a_m`` order, then any others), each
    the scene with that stage's ``[L]`` lane attention of the focal agent (M2A_m: of its most
    probable mode). One colour scale for all panels (per cent of the target's attention), the
    same palette and legend as :func:`plot_scene`; 6 x 6 inch panels at 100 dpi."""
    names = [s for s in STAGES if s in attention_by_stage]
    names += [s for s in attention_by_stage if s not in STAGES]
    fig, axes, cax, rows = _layout(data, traj, prob, "focal", max(1, len(names)), True)
    norm = _attention_norm([attention_by_stage[n] for n in names])
    for ax, name in zip(axes, names):
        draw_scene(ax, data, traj, prob, attention_by_stage[name], "focal", extent, norm)
        ax.set_title(STAGE_TITLES.get(name, name), fontsize=12)
    fig.suptitle(_default_title(data) if title is None else title, fontsize=11,
                 y=1 - 0.12 / fig.get_figheight())
    _finish(fig, rows, cax, norm)
    _save(fig, path)
    return fig


def plot_scene_files(scenes: Sequence[Any], trajs: Sequence[Any], probs: Sequence[Any],
                     out_dir: str | os.PathLike, prefix: str = "",
                     attentions: Optional[Sequence[Any]] = None,
                     titles: Optional[Sequence[str]] = None) -> list[Path]:
    """Write ``<out_dir>/<prefix><scenario_id or index>.png`` per scene; returns the paths."""
    out = Path(out_dir)
    paths = []
    for i, data in enumerate(scenes):
        sid = _scenario_id(data)
        name = sid if sid is not None else str(i)
        path = output_file(out, prefix + plain_name(name), ".png")
        fig = plot_scene(data, trajs[i], probs[i], path,
                         attention=None if attentions is None else attentions[i],
                         title=None if titles is None else titles[i])
        fig.clear()
        paths.append(path)
    return paths


def world_order(prob: Any) -> np.ndarray:
    """long [K]: the worlds by descending probability, ties in index order (the metrics' order)."""
    return np.argsort(-_np(prob).astype(np.float64).reshape(-1), kind="stable")


def _world_legend_rows(data: Any, prob: np.ndarray, order: np.ndarray, columns: int) -> list[list[Line2D]]:
    """The scene's elements, then one entry per world (most probable first) named with its
    rank, index and probability."""
    rows = _legend_rows(data, None, False, columns)
    worlds = [Line2D([], [], color=WORLD_COLORS[r % len(WORLD_COLORS)], lw=1.6, marker="o", ms=4.5,
                     label=f"world {r + 1} (mode {k}), p = {prob[k]:.2f}") for r, k in enumerate(order)]
    blank = Line2D([], [], alpha=0.0, label=" ")
    rows += [worlds[i:i + columns] + [blank] * max(0, columns - len(worlds[i:i + columns]))
             for i in range(0, len(worlds), columns)]
    return rows


def plot_worlds(data: Any, traj: Any, prob: Any, path: Optional[str | os.PathLike] = None,
                title: Optional[str] = None, extent: Optional[float] = None) -> Figure:
    """Plot the K worlds of a multi-agent forecast; returns the ``Figure`` (PNG at ``path``).

    World k is mode k of every scored agent (SCORED_TRACK and FOCAL_TRACK, ``is_scored``, and the
    focal agent): all their trajectories of world k are drawn in one colour, ``WORLD_COLORS[r]``
    for the world of rank r by probability (:func:`world_order`; the most probable drawn on
    top), over the lanes, the histories and the ground truth (dashed). The legend names each
    world with its rank, mode index and probability. Same size and palette as :func:`plot_scene`.

    Args:
        data: a single-scene ``HeteroData`` per ``docs/schema.md``.
        traj: ``[N, K, F, 2]`` scene-frame forecasts of the scene's agents.
        prob: ``[K]`` world probabilities (e.g. :func:`proin_pyg.worlds.world_probabilities`).
        extent: half-width of the view in metres (default: fit every scored agent, >= 30 m).
    """
    t = _np(traj).astype(np.float64)
    p = _np(prob).astype(np.float64).reshape(-1)
    if t.ndim != 4 or p.shape != (t.shape[1],):
        raise ValueError(f"plot_worlds needs traj [N, K, F, 2] and prob [K], got {t.shape} and {p.shape}")
    order = world_order(p)
    rows = _world_legend_rows(data, p, order, 3)
    fig, (ax,), _ = _figure(1, False, len(rows))
    focal = _focal_index(data)
    agent = data["agent"]
    scored = _np(agent.is_scored).astype(bool) if "is_scored" in agent else np.zeros(t.shape[0], bool)
    scored = scored.copy()
    scored[focal] = True
    _draw_lanes(ax, data)
    pts = _draw_agents(ax, data, focal)
    for r in reversed(range(len(order))):  # the most probable drawn last, on top
        color = WORLD_COLORS[r % len(WORLD_COLORS)]
        for i in np.flatnonzero(scored):
            w = t[i, order[r]]
            ax.plot(w[:, 0], w[:, 1], color=color, lw=1.4 if r == 0 else 1.0,
                    zorder=6 + 0.01 * (len(order) - r))
            ax.plot(w[-1, 0], w[-1, 1], "o", color=color, ms=3.5, mec="white", mew=0.5, zorder=7)
    pts.append(t[scored].reshape(-1, 2))
    hist = agent_histories(agent.x, agent.pos)[scored].reshape(-1, 2)
    pts.append(hist[~np.isnan(hist[:, 0])])
    if "y" in agent and "y_valid" in agent:
        pts.append(_np(agent.y)[scored][_np(agent.y_valid).astype(bool)[scored]])
    half = _frame(ax, np.concatenate([q[np.isfinite(q).all(axis=1)] for q in pts if q.size]
                                     or [np.zeros((1, 2))]), extent, 10.0)
    _scale_bar(ax, half)
    ax.set_title(_default_title(data) if title is None else title, fontsize=11)
    _finish(fig, rows, None, None)
    _save(fig, path)
    return fig
