"""The ProIn network: encoders, progressive interaction (M2A_e, A2A, M2A_s, M2A_m), decoders."""
from __future__ import annotations

import inspect
from typing import Any, NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData

from proin_pyg.checks import lane_relation_mismatch
from proin_pyg.worlds import num_scenes, scene_index, scored_agents

from .encoders import AgentEncoder, MapEncoder
from .heads import Decoder, DetachScores, detach_scores_mode, mode_softmax
from .interaction import InteractionBlock, layer_factory, layer_path, repeat_targets
from .joint import JointDecoder, WorldGraph, world_graph
from .kernels import KERNELS, check_kernels, receptive, set_backend  # the one selection point of nn/
from .laneconv import concat_relations, lane_relations

AttentionDict = dict[str, list[tuple[Tensor, Tensor]]]
__all__ = ["KERNELS", "STAGES", "ProIn", "ProInOutput"]
STAGES = ("a2l", "m2a_e", "a2a", "m2a_s", "m2a_m")  #: the interaction stages, in network order


class ProInOutput(NamedTuple):
    """Network output (H = num_heads, N agents in the batch, K modes, F future steps).

    Attributes:
        traj: [H, N, K, F, 2] absolute positions in the scene frame.
        logits: [H, N, K] mode scores before the softmax.
        prob: [H, N, K] softmax over K.
        attention: with ``return_attention``: stage name -> per layer (edge_index [2, E], weights
            [E, hidden]). Stages: ``a2l`` (map-encoder fusion), ``m2a_e``, ``a2a``, ``m2a_s``,
            ``m2a_m`` (decoder 0; ``m2a_m.h`` for decoder h > 0). Disabled stages are absent.
    """

    traj: Tensor
    logits: Tensor
    prob: Tensor
    attention: Optional[AttentionDict] = None


def bound_init_args(init: Any, values: dict[str, Any]) -> dict[str, Any]:
    """The arguments of the constructor ``init`` as bound in its frame (``values`` = its
    ``locals()``), one per parameter of its signature, as plain values for a checkpoint: sequences
    as lists, ``detach_scores`` as its mode, ``interaction_layer`` as a class path."""
    out: dict[str, Any] = {}
    for name in list(inspect.signature(init).parameters)[1:]:  # [0] is self
        value = values[name]
        if name == "detach_scores":
            value = detach_scores_mode(value)
        elif name == "interaction_layer":
            value = layer_path(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[name] = value
    return out


def _edges(data: HeteroData, key: tuple[str, str, str], src_pos: Tensor, dst_pos: Tensor
           ) -> tuple[Tensor, Tensor]:
    """(edge_index [2, E], edge_attr [E, 2]) of an edge type; empty when the type is missing.

    A missing ``edge_attr`` is computed as source position - target position.
    """
    if key not in data.edge_types:
        return (torch.empty(2, 0, dtype=torch.long, device=src_pos.device),
                src_pos.new_empty(0, 2))
    store = data[key]
    ei = store.edge_index
    attr = store.get("edge_attr")
    if attr is None:
        attr = src_pos[ei[0]] - dst_pos[ei[1]]
    return ei, attr


class ProIn(nn.Module):
    """ProIn: progressive map-agent interaction for motion forecasting.

    Pipeline: AgentEncoder; MapEncoder (input MLPs, agent->lane fusion, LaneConv); M2A_e
    (lane->agent) -> A2A (agent->agent) -> M2A_s (lane->agent) -> K residual branches -> M2A_m
    (lane->mode) -> K trajectory MLPs -> score head. With ``num_heads > 1`` the decoder (branches,
    M2A_m, trajectories, scores) is replicated on the shared trunk (self-ensemble).

    Args:
        hist_steps: T (AV1 20, AV2 50).
        future_steps: F (AV1 30, AV2 60).
        num_modes: K.
        hidden: feature size of every module (128).
        lane_attr_dim: number of lane attribute columns A (AV1 4, AV2 34).
        num_agent_types: agent type vocabulary size for the type embedding; 0 disables it (AV1).
        dilations: pre/suc dilations of LaneConv ((1, 2, 4); AV2 (1, 2, 4, 8)).
        m2a_layers: InteractionConv layers in each map-agent stage (M2A_e, M2A_s, M2A_m).
        a2a_layers: layers of A2A.
        a2m_layers: layers of the agent->lane fusion in the map encoder (0 disables it).
        laneconv_layers: LaneConv layers (3).
        use_m2a_e, use_a2a, use_m2a_s, use_m2a_m: Table I ablation switches; a disabled stage has
            no parameters and is skipped (one-stage: ``use_m2a_s=use_m2a_m=False``).
        num_heads: decoders in the self-ensemble (H).
        return_attention: put the attention weights into the output by default.
        type_dim: size of the agent type embedding.
        zero_init_residual: start the residual branch of every layer of M2A_e, A2A, M2A_s and
            M2A_m at zero (see :class:`~proin_pyg.nn.interaction.InteractionConv`), so each stage
            begins as the identity (not in the paper; docs/choices.md).
        detach_scores: which inputs of the score head pass eq:cls's gradients back: ``none`` (the
            default: to the trajectory heads and the trunk), ``offsets`` (the trajectory offsets
            detached, the mode features attached: LaneGCN's reading) or ``all`` (only the score MLP
            is trained by eq:cls); the booleans of older configs read as ``all`` / ``none``.
        interaction_layer: the layer G of every interaction stage (``a2l``, ``m2a_e``, ``a2a``,
            ``m2a_s``, ``m2a_m``): a class path (``"package.module.Name"``) or a class, built by
            :class:`~proin_pyg.nn.interaction.InteractionBlock` (its ``conv`` argument);
            ``None`` (default) is the paper's :class:`~proin_pyg.nn.interaction.InteractionConv`.
            Stored in ``init_args`` as a class path (docs/extending.md). A layer class without a
            fused twin runs its own ``forward`` under every ``kernels``.
        joint_worlds: the joint (multi-world) decoder: mode k of every agent of a scene is world k
            (a mode-mode interaction among the mode-k nodes after M2A_m, one score per scene and
            world pooled over the scored agents; :mod:`proin_pyg.nn.joint`). Off: the single-agent
            decoder, unchanged. Needs ``num_heads=1``.
        world_layers: layers of that mode-mode interaction (with ``joint_worlds``).

    How the network runs (the layer backend, activation checkpointing) is no constructor argument:
    it is built on the default backend (``auto``) and :class:`proin_pyg.execution.Execution`
    ``.apply(network)`` changes it afterwards (docs/performance.md). :attr:`init_args` holds the
    constructor's arguments as bound (from the signature), for checkpoints.
    """

    def __init__(self, hist_steps: int = 20, future_steps: int = 30, num_modes: int = 6,
                 hidden: int = 128, lane_attr_dim: int = 4, num_agent_types: int = 0,
                 dilations: Sequence[int] = (1, 2, 4), m2a_layers: int = 1, a2a_layers: int = 1,
                 a2m_layers: int = 1, laneconv_layers: int = 3, use_m2a_e: bool = True,
                 use_a2a: bool = True, use_m2a_s: bool = True, use_m2a_m: bool = True,
                 num_heads: int = 1, return_attention: bool = False, type_dim: int = 16,
                 zero_init_residual: bool = False,
                 detach_scores: Union[DetachScores, bool] = "none",
                 interaction_layer: Union[str, type, None] = None,
                 joint_worlds: bool = False, world_layers: int = 1) -> None:
        super().__init__()
        conv = layer_factory(interaction_layer)
        #: the constructor arguments, stored in checkpoints so a network can be rebuilt from one
        self.init_args: dict[str, Any] = bound_init_args(ProIn.__init__, locals())
        self.num_modes, self.future_steps, self.num_heads = num_modes, future_steps, num_heads
        self.num_agent_types = num_agent_types
        self.return_attention = return_attention
        self.relations = lane_relations(list(dilations))
        self.agent_encoder = AgentEncoder(hist_steps, hidden, num_agent_types, type_dim)
        self.map_encoder = MapEncoder(hidden, lane_attr_dim, len(self.relations), hidden,
                                      laneconv_layers, a2m_layers, conv)

        def stage(layers: int) -> InteractionBlock:
            return InteractionBlock(layers, hidden, hidden, hidden, zero_init=zero_init_residual, conv=conv)
        self.m2a_e = stage(m2a_layers) if use_m2a_e else None
        self.a2a = stage(a2a_layers) if use_a2a else None
        self.m2a_s = stage(m2a_layers) if use_m2a_s else None
        self.joint_worlds = bool(joint_worlds)
        if self.joint_worlds and num_heads > 1:  # the self-ensemble's k-means clusters per agent
            raise ValueError("joint_worlds needs num_heads=1: the self-ensemble clusters each agent's "
                             "modes on its own, which breaks the worlds shared by a scene's agents")
        decoder_args = (hidden, num_modes, future_steps, m2a_layers if use_m2a_m else 0,
                        zero_init_residual, detach_scores, conv)
        self.decoders = nn.ModuleList(
            (JointDecoder(*decoder_args, world_layers=world_layers) if joint_worlds
             else Decoder(*decoder_args))
            for _ in range(num_heads))
        #: the layer backend (set by :meth:`set_kernels` / ``Execution.apply``)
        self.kernels = "auto"
        set_backend(self, self.kernels)

    def stage_blocks(self) -> dict[str, list[nn.Module]]:
        """Interaction stage name (:data:`STAGES`) -> its blocks (absent or disabled: none), for
        ``Execution.apply`` (which stages are checkpointed)."""
        blocks = {"a2l": [self.map_encoder.fusion], "m2a_e": [self.m2a_e], "a2a": [self.a2a],
                  "m2a_s": [self.m2a_s], "m2a_m": [dec.m2a_m for dec in self.decoders]}
        return {name: [b for b in found if b is not None] for name, found in blocks.items()}

    def set_kernels(self, kernels: str) -> None:
        """Switch every layer to ``kernels`` (:func:`proin_pyg.nn.kernels.set_backend`: the
        parameters and ``state_dict`` stay as they are)."""
        check_kernels(kernels)
        self.kernels = kernels
        set_backend(self, kernels)
        if getattr(self, "execution", None) is not None:  # the options Execution.apply left
            self.execution.kernels = kernels

    def forward(self, data: HeteroData, return_attention: Optional[bool] = None) -> ProInOutput:
        """
        Args:
            data: a scenario graph or a batch of them (docs/schema.md); not modified.
            return_attention: override the constructor's flag.

        Returns:
            :class:`ProInOutput` with traj [H, N, K, F, 2], logits/prob [H, N, K].
        """
        agent, lane = data["agent"], data["lane"]
        num_agents, k = agent.num_nodes, self.num_modes
        apos, lpos = agent.pos, lane.pos
        # mode i*K + k belongs to agent i (agent-major); do not trust batched mode.agent_index
        if "mode" in data.node_types and data["mode"].num_nodes not in (None, num_agents * k):
            raise ValueError(f"{data['mode'].num_nodes} mode nodes, expected {num_agents} x {k}")
        mismatch = lane_relation_mismatch(data.edge_types, self.relations)  # metadata only: no sync
        if mismatch:
            raise ValueError(mismatch)
        lane_ei = [data["lane", rel, "lane"].edge_index if ("lane", rel, "lane") in data.edge_types
                   else torch.empty(2, 0, dtype=torch.long, device=apos.device) for rel in self.relations]
        l2m = None
        if ("lane", "to", "mode") in data.edge_types:  # materialised by AddModeNodes(lane_mode_edges=True)
            l2m = _edges(data, ("lane", "to", "mode"), lpos, apos.repeat_interleave(k, 0))
        return self.forward_tensors(
            agent.x, apos, agent.type if self.num_agent_types > 0 else None, lane.x, lpos,
            *_edges(data, ("agent", "to", "lane"), apos, lpos),
            *_edges(data, ("lane", "to", "agent"), lpos, apos),
            *_edges(data, ("agent", "to", "agent"), apos, apos),
            lane_ei, l2m, return_attention, self._world_graph(data) if self.joint_worlds else None)

    # ---- the tensor entry point (issue 25): everything of forward after reading the HeteroData
    def forward_tensors(self, agent_x: Tensor, agent_pos: Tensor, agent_type: Optional[Tensor],
                        lane_x: Tensor, lane_pos: Tensor, a2l_index: Tensor, a2l_attr: Tensor,
                        l2a_index: Tensor, l2a_attr: Tensor, a2a_index: Tensor, a2a_attr: Tensor,
                        lane_edges: Sequence[Tensor], l2m: Optional[tuple[Tensor, Tensor]] = None,
                        return_attention: Optional[bool] = None,
                        world: Optional[WorldGraph] = None) -> ProInOutput:
        """The network on plain tensors (``forward`` reads them from a ``HeteroData`` and calls
        this; :mod:`proin_pyg.export` exports it).

        Args:
            agent_x: [N, T, 3]; agent_pos: [N, 2]; agent_type: long [N] (ignored, may be ``None``,
                when ``num_agent_types == 0``).
            lane_x: [L, 4 + A]; lane_pos: [L, 2].
            a2l_index, a2l_attr: agent -> lane edges long [2, E], [E, 2] (source - target
                position); l2a_*: lane -> agent; a2a_*: agent -> agent (same layout).
            lane_edges: one long [2, E_r] per relation of ``self.relations``, in that order
                ([2, 0] for an absent relation).
            l2m: lane -> mode edges ([2, E], [E, 2]; mode i*K + k of agent i), or ``None``: every
                mode of agent i attends over agent i's lane -> agent edges.
            return_attention: override the constructor's flag.
            world: the joint decoder's mode-mode edges and scenes (:func:`proin_pyg.nn.joint.world_graph`;
                needed with ``joint_worlds``, which the ONNX export does not cover yet).

        Returns:
            :class:`ProInOutput` with traj [H, N, K, F, 2], logits/prob [H, N, K].
        """
        want_att = self.return_attention if return_attention is None else return_attention
        k, apos = self.num_modes, agent_pos
        if self.joint_worlds and world is None:
            raise ValueError("joint_worlds: forward_tensors needs the world graph (world=...)")
        att: AttentionDict = {}

        def record(name: str, ei: Tensor, weights: Optional[list[Tensor]]) -> None:
            if want_att and weights:
                att[name] = [(ei, w) for w in weights]

        a = self.agent_encoder(agent_x, agent_type if self.num_agent_types > 0 else None)
        lane_index, lane_type = concat_relations(lane_edges)
        lane_index, lane_type = lane_index.to(apos.device), lane_type.to(apos.device)
        pruned = None
        if receptive.applies(self.map_encoder.convs, lane_x, want_att):  # fused inference
            pruned = receptive.needed_lanes_map_encoder(self.map_encoder, lane_x, a, a2l_index, a2l_attr,
                                                        lane_index, lane_type, l2a_index, l2m)
        if pruned is not None:  # only the lanes the output reads (nn/kernels/receptive.py)
            m, l2a_index, l2m = pruned
        else:
            m, w = self.map_encoder(lane_x, a, a2l_index, a2l_attr, lane_index, lane_type, want_att)
            record("a2l", a2l_index, w)

        if self.m2a_e is not None:
            a, w = self.m2a_e(m, a, l2a_index, l2a_attr, want_att)
            record("m2a_e", l2a_index, w)
        if self.a2a is not None:
            a, w = self.a2a(a, a, a2a_index, a2a_attr, want_att)
            record("a2a", a2a_index, w)
        if self.m2a_s is not None:
            a, w = self.m2a_s(m, a, l2a_index, l2a_attr, want_att)
            record("m2a_s", l2a_index, w)

        if l2m is not None:
            copies = 1
        else:  # every mode of agent i attends over agent i's lanes
            l2m, copies = (l2a_index, l2a_attr), k
        l2m_index = repeat_targets(*l2m, copies)[0] if want_att else l2m[0]
        trajs, logits = [], []
        extra = {"world": world} if self.joint_worlds else {}
        for h, dec in enumerate(self.decoders):
            traj, logit, w = dec(a, apos, m, *l2m, want_att, copies, **extra)
            record("m2a_m" if h == 0 else f"m2a_m.{h}", l2m_index, w)
            trajs.append(traj)
            logits.append(logit)
        traj_t, logit_t = torch.stack(trajs), torch.stack(logits)
        return ProInOutput(traj_t, logit_t, mode_softmax(logit_t), att if want_att else None)

    def _world_graph(self, data: HeteroData) -> WorldGraph:
        """The joint decoder's mode-mode edges (the agent->agent ones, per mode) and scenes."""
        agent = data["agent"]
        a2a = _edges(data, ("agent", "to", "agent"), agent.pos, agent.pos)
        return world_graph(*a2a, scene_index(agent), scored_agents(agent), num_scenes(data), self.num_modes)
