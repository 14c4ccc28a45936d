"""Scene plots: lanes, histories, ground truth, predictions and map-attention overlays in the style
of the paper's Fig. 4, and the Lightning ``PlotCallback``.

* :mod:`proin_pyg.viz.draw`: the drawing (palette, :func:`plot_scene`, :func:`plot_attention_stages`,
  :func:`plot_scene_files`, the multi-agent :func:`plot_worlds`, ...), matplotlib's Agg canvas only;
* :mod:`proin_pyg.viz.outputs`: a network's outputs as plot inputs (:func:`scene_outputs`,
  :func:`plot_scene_outputs`, :func:`network_outputs`, :func:`log_figures`);
* :mod:`proin_pyg.viz.callback`: :class:`PlotCallback`, imported on first access so that importing
  this package does not import Lightning.

Every name of the former ``proin_pyg/viz.py`` is importable from here (configs name
``proin_pyg.viz.PlotCallback``).
"""
from __future__ import annotations

from typing import Any

from proin_pyg.viz.draw import (ATTENTION_CMAP, ATTENTION_CMAP_RANGE, ATTENTION_GAMMA, ATTENTION_LABEL,
                                COLORBAR_AXES, COLORBAR_INCHES, DPI, FIG_INCHES, FOCAL_COLOR, FORECAST_CMAP,
                                LANE_COLOR, LEGEND_ROW_INCHES, MIN_LABELLED_PROB, OTHER_COLOR,
                                OTHER_FORECAST_COLOR, OTHER_TRUTH_COLOR, PANEL_INCHES, STAGE_TITLES, STAGES,
                                TITLE_INCHES, TRUTH_COLOR, agent_histories, draw_scene, lane_attention,
                                plot_attention_stages, plot_scene, plot_scene_files, plot_worlds,
                                world_order)
from proin_pyg.viz.outputs import (SCENE_ATTENTION, log_figures, network_outputs, plot_scene_outputs,
                                   scene_outputs)

__all__ = [
    "ATTENTION_CMAP", "ATTENTION_CMAP_RANGE", "ATTENTION_GAMMA", "ATTENTION_LABEL", "COLORBAR_AXES",
    "COLORBAR_INCHES", "DPI", "FIG_INCHES", "FOCAL_COLOR", "FORECAST_CMAP", "LANE_COLOR",
    "LEGEND_ROW_INCHES", "MIN_LABELLED_PROB", "OTHER_COLOR", "OTHER_FORECAST_COLOR", "OTHER_TRUTH_COLOR",
    "PANEL_INCHES", "STAGE_TITLES", "STAGES", "TITLE_INCHES", "TRUTH_COLOR", "agent_histories",
    "draw_scene", "lane_attention", "plot_attention_stages", "plot_scene", "plot_scene_files",
    "plot_worlds", "world_order",
    "SCENE_ATTENTION", "log_figures", "network_outputs", "plot_scene_outputs", "scene_outputs",
    "PlotCallback",
]


def __getattr__(name: str) -> Any:
    """``PlotCallback`` from :mod:`proin_pyg.viz.callback` on first access (it imports Lightning)."""
    if name == "PlotCallback":
        from proin_pyg.viz.callback import PlotCallback

        globals()[name] = PlotCallback
        return PlotCallback
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
