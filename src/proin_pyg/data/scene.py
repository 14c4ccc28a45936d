"""Where the scene builders live (docs/schema.md), under the names they had here before issue 27.

- :mod:`~proin_pyg.data.scene_builder`: the shared part (:class:`ScenarioGraph`,
  :class:`SceneLimits`, the frame, agents, lane crop and :func:`build_scene`);
- :mod:`~proin_pyg.data.av1` / :mod:`~proin_pyg.data.av2`: each dataset's builder next to its
  readers (:func:`build_av1_scene`, :func:`build_av2_scene`) and its vocabularies.

The package only re-exports from it (``proin_pyg.data``); it keeps ``proin_pyg.data.scene.<name>`` working for
saved code and configs.
"""
from __future__ import annotations

from . import av1, av2
from .av1 import build_av1_scene
from .av2 import av2_scenario_files, build_av2_scene
from .scene_builder import (MIN_HEADING_DISP, LaneQuery, LaneSource, ScenarioGraph, SceneLimits,
                            build_scene, scene_frame)
from .types import Lane, LaneMap, Tracks

AV1_AGENT_TYPES = list(av1.AGENT_TYPES)
AV2_AGENT_TYPES = list(av2.OBJECT_TYPES)
AV1_LANE_FEATURES = list(av1.LANE_FEATURES)
AV2_LANE_FEATURES = list(av2.LANE_FEATURES)

__all__ = ["AV1_AGENT_TYPES", "AV1_LANE_FEATURES", "AV2_AGENT_TYPES", "AV2_LANE_FEATURES",
           "MIN_HEADING_DISP", "Lane", "LaneMap", "LaneQuery", "LaneSource", "ScenarioGraph",
           "SceneLimits", "Tracks", "av2_scenario_files", "build_av1_scene", "build_av2_scene",
           "build_scene", "scene_frame"]
