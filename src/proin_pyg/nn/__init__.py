"""The ProIn network (PyTorch Geometric modules)."""
from .encoders import AgentEncoder, MapEncoder
from .heads import Decoder, ModeBranches, ScoreHead, TrajectoryHead
from .interaction import InteractionBlock, InteractionConv, repeat_targets
from .laneconv import LaneConv, LaneConvs, lane_relations, stack_relations
from .proin import KERNELS, ProIn, ProInOutput

__all__ = ["ProIn", "ProInOutput", "InteractionConv", "InteractionBlock", "LaneConv", "LaneConvs", "KERNELS", "repeat_targets", "AgentEncoder",
           "MapEncoder", "Decoder", "ModeBranches", "TrajectoryHead", "ScoreHead", "lane_relations",
           "stack_relations"]
