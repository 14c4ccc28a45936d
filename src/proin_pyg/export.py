"""ONNX export of a ProIn network (``proin export``; docs/export.md).

The exported graph is :meth:`ProIn.forward_tensors <proin_pyg.nn.ProIn.forward_tensors>` with the
reference layers: plain tensors in (:func:`input_names`, :func:`onnx_inputs`), ``traj``
[H, N, K, F, 2] and ``prob`` [H, N, K] out, exactly what ``ProIn.forward`` returns. Node and edge
counts are dynamic. Scene building (raw files -> :class:`~proin_pyg.data.scene.ScenarioGraph`,
``InteractionGraph``, batching) and the self-ensemble's k-means merge stay in Python.

onnx, onnxruntime and onnxscript are optional (``pip install -e ".[export]"``): this module imports
them only inside the functions that need them (:data:`INSTALL_HINT`).
"""
from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Optional

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData

#: what ``proin export`` prints when the optional packages are missing
INSTALL_HINT = ('proin export needs onnx, onnxruntime and onnxscript: pip install -e ".[export]" '
                "(or pip install onnx onnxruntime onnxscript)")
#: the edge inputs: name prefix -> edge type of the scene graph
EDGES: dict[str, tuple[str, str, str]] = {"a2l": ("agent", "to", "lane"), "l2a": ("lane", "to", "agent"),
                                          "a2a": ("agent", "to", "agent")}
OUTPUTS = ("traj", "prob")
#: onnxruntime's CPU ScatterND with ``reduction="add"`` splits its updates over the intra-op threads
#: without guarding repeated indices (microsoft/onnxruntime#18048): with more than one thread a sum
#: can lose updates (seen once: 0.06 m on 6 AV2 scenes). Run the exported model with one.
ORT_THREADS = 1
#: the frame of ``traj``: what model.json says of it
OUTPUT_FRAME = ("scene frame of each scenario (docs/schema.md): origin at the focal agent's position at "
                "the last observed step, x along its heading; absolute positions in metres; city frame: "
                "world = traj @ rotation[0].T + origin (ScenarioGraph.origin, rotation)")


def input_names(relations: Sequence[str]) -> list[str]:
    """The exported model's inputs, in order, for lane ``relations`` (``ProIn.relations``)."""
    edges = [f"{p}_{part}" for p in EDGES for part in ("index", "attr")]
    return ["agent_x", "agent_pos", "agent_type", "lane_x", "lane_pos", *edges,
            *(f"lane_{rel}" for rel in relations)]


def _relations_of(batch: HeteroData) -> list[str]:
    """Lane relations of a batch's dilations (pre_d / suc_d of every d it holds, left, right)."""
    from proin_pyg.nn.laneconv import lane_relations

    dilations = sorted({int(rel.split("_")[1]) for src, rel, dst in batch.edge_types
                        if src == dst == "lane" and rel.split("_")[0] in ("pre", "suc")})
    return lane_relations(dilations)


def onnx_inputs(batch: HeteroData, relations: Optional[Sequence[str]] = None) -> dict[str, Tensor]:
    """The exported model's inputs of a scene graph or batch, by name, in :func:`input_names` order.

    Args:
        batch: scenes built as for ``ProIn.forward`` (docs/schema.md). Lane -> mode edges, where
            materialised, are not read: the exported model's modes attend over their agent's
            lane -> agent edges, the same edges.
        relations: the network's lane relations (``model.relations``); default: those of the
            batch's dilations. A relation the batch lacks is an empty long [2, 0].

    Returns:
        ``agent_x`` [N, T, 3], ``agent_pos`` [N, 2], ``agent_type`` long [N] (zeros when the
        batch has none), ``lane_x`` [L, 4 + A], ``lane_pos`` [L, 2], ``<e>_index`` long [2, E]
        and ``<e>_attr`` [E, 2] (source - target position) for e in a2l, l2a, a2a, and
        ``lane_<relation>`` long [2, E_r].
    """
    relations = list(relations) if relations is not None else _relations_of(batch)
    agent, lane = batch["agent"], batch["lane"]
    pos = {"agent": agent.pos, "lane": lane.pos}
    agent_type = agent.get("type")
    if agent_type is None:
        agent_type = torch.zeros(agent.pos.size(0), dtype=torch.long, device=agent.pos.device)
    out = {"agent_x": agent.x, "agent_pos": agent.pos, "agent_type": agent_type.long(),
           "lane_x": lane.x, "lane_pos": lane.pos}
    for prefix, key in EDGES.items():
        if key in batch.edge_types:
            ei = batch[key].edge_index
            attr = batch[key].get("edge_attr")
            if attr is None:
                attr = pos[key[0]][ei[0]] - pos[key[2]][ei[1]]
        else:
            ei, attr = torch.empty(2, 0, dtype=torch.long), agent.pos.new_empty(0, 2)
        out[f"{prefix}_index"], out[f"{prefix}_attr"] = ei, attr
    for rel in relations:
        key = ("lane", rel, "lane")
        out[f"lane_{rel}"] = (batch[key].edge_index if key in batch.edge_types
                              else torch.empty(2, 0, dtype=torch.long))
    return out


class TensorProIn(nn.Module):
    """``model.forward_tensors`` on the inputs of :func:`input_names`, returning (traj, prob).

    Shapes: the inputs of :func:`onnx_inputs`, positionally -> traj [H, N, K, F, 2], prob [H, N, K].
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.num_relations = len(model.relations)

    def forward(self, agent_x: Tensor, agent_pos: Tensor, agent_type: Tensor, lane_x: Tensor,
                lane_pos: Tensor, a2l_index: Tensor, a2l_attr: Tensor, l2a_index: Tensor,
                l2a_attr: Tensor, a2a_index: Tensor, a2a_attr: Tensor, *lane_edges: Tensor
                ) -> tuple[Tensor, Tensor]:
        out = self.model.forward_tensors(agent_x, agent_pos, agent_type, lane_x, lane_pos,
                                         a2l_index, a2l_attr, l2a_index, l2a_attr, a2a_index,
                                         a2a_attr, list(lane_edges), None, False)
        return out.traj, out.prob


def _distinct_sizes(inputs: dict[str, Tensor]) -> dict[str, Tensor]:
    """A copy whose dynamic sizes (N, L, every E) are pairwise distinct and ≥ 2 (equal example
    sizes would be traced as one symbol): edges are dropped from the end of the larger lists."""
    out = dict(inputs)
    taken = {out["agent_x"].size(0), out["lane_x"].size(0)}
    if len(taken) < 2:
        raise ValueError("the example batch needs a lane count different from its agent count")
    for name, value in inputs.items():
        if not name.endswith("_attr") and value.dim() == 2 and value.size(0) == 2 and name != "agent_pos" \
                and name != "lane_pos":
            e = value.size(1)
            while e in taken and e > 2:
                e -= 1
            if e < 2 or e in taken:
                raise ValueError("the example batch needs ≥ 2 edges of every kind "
                                 f"({name}: {value.size(1)})")
            taken.add(e)
            out[name] = value[:, :e]
            attr = name.replace("_index", "_attr")
            if attr != name and attr in out:
                out[attr] = inputs[attr][:e]
    return out


def _index_reduce_onnx(self: Any, dim: int, index: Any, source: Any, reduce: str,
                       include_self: bool = True) -> Any:
    """ONNX of ``aten.index_reduce`` as the layers use it (:func:`~proin_pyg.nn.sums.index_max`):
    one ``ScatterND`` with a row index, ``reduction="max"`` / ``"min"`` (opset 18)."""
    from onnxscript import opset18 as op

    if dim != 0 or reduce not in ("amax", "amin") or not include_self:
        raise NotImplementedError(f"index_reduce(dim={dim}, reduce={reduce!r}, include_self={include_self}): "
                                  "only dim=0, amax/amin, include_self=True export")
    return op.ScatterND(self, op.Unsqueeze(index, [1]), source, reduction=reduce[1:])


def translations() -> dict[Any, Any]:
    """``torch.onnx.export``'s ``custom_translation_table`` for the layers: the softmax maximum's
    ``index_reduce`` (:func:`~proin_pyg.nn.sums.index_max`) as ScatterND max, which neither
    PyTorch nor onnxscript translate."""
    return {torch.ops.aten.index_reduce.default: _index_reduce_onnx}


def dynamic_axes(relations: Sequence[str]) -> dict[str, dict[int, str]]:
    """Input name -> {axis: symbol}: N agents, L lanes, E_<edges> per edge input."""
    axes: dict[str, dict[int, str]] = {"agent_x": {0: "N"}, "agent_pos": {0: "N"}, "agent_type": {0: "N"},
                                       "lane_x": {0: "L"}, "lane_pos": {0: "L"}}
    for prefix in EDGES:
        axes[f"{prefix}_index"] = {1: f"E_{prefix}"}
        axes[f"{prefix}_attr"] = {0: f"E_{prefix}"}
    for rel in relations:
        axes[f"lane_{rel}"] = {1: f"E_{rel}"}
    return axes


def export_onnx(model: nn.Module, example: HeteroData, path: str | Path, opset: int = 18) -> dict[str, Any]:
    """Write ``model`` (a :class:`~proin_pyg.nn.ProIn`, switched to the reference layers, in
    eval mode) as ONNX to ``path`` and return its description (:func:`describe`).

    ``example`` is a batch with at least 2 agents, 2 lanes and 2 edges of every kind; the sizes
    are symbolic in the file (:func:`dynamic_axes`).
    """
    from torch.export import Dim

    from proin_pyg.nn.kernels import set_backend

    set_backend(model, "reference").eval()
    names = input_names(model.relations)
    inputs = _distinct_sizes(onnx_inputs(example, model.relations))
    axes = dynamic_axes(model.relations)
    dims: dict[str, Any] = {}
    shapes = tuple({axis: dims.setdefault(sym, Dim(sym)) for axis, sym in axes[n].items()} for n in names)
    wrapper = TensorProIn(model).eval()
    args = tuple(inputs[n] for n in names)
    fixed, rest = shapes[:11], shapes[11:]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on PyTorch internals
        torch.onnx.export(wrapper, args, str(path), input_names=names, output_names=list(OUTPUTS),
                          opset_version=opset, dynamo=True, dynamic_shapes=(*fixed, rest),
                          external_data=False, verbose=False, custom_translation_table=translations())
    return describe(model, opset)


def describe(model: nn.Module, opset: int) -> dict[str, Any]:
    """model.json: inputs (name, order, dtype, symbolic shape), relation order, T, F, K, H, the
    outputs and their frame, the opset and the project version."""
    from proin_pyg import __version__

    args = dict(getattr(model, "init_args", {}))
    t, f, k, h = args.get("hist_steps"), args.get("future_steps"), model.num_modes, model.num_heads
    a = args.get("lane_attr_dim")
    shapes = {"agent_x": ["N", t, 3], "agent_pos": ["N", 2], "agent_type": ["N"],
              "lane_x": ["L", 4 + a], "lane_pos": ["L", 2]}
    for prefix in EDGES:
        shapes[f"{prefix}_index"], shapes[f"{prefix}_attr"] = [2, f"E_{prefix}"], [f"E_{prefix}", 2]
    for rel in model.relations:
        shapes[f"lane_{rel}"] = [2, f"E_{rel}"]
    long = {"agent_type", *(n for n in shapes if n.endswith("_index") or n.startswith("lane_")
                            and n not in ("lane_x", "lane_pos"))}
    inputs = [{"name": n, "dtype": "int64" if n in long else "float32", "shape": shapes[n]}
              for n in input_names(model.relations)]
    return {"format": "proin_pyg onnx", "project_version": __version__, "opset": opset,
            "inputs": inputs, "relations": list(model.relations),
            "outputs": [{"name": "traj", "dtype": "float32", "shape": [h, "N", k, f, 2]},
                        {"name": "prob", "dtype": "float32", "shape": [h, "N", k]}],
            "output_frame": OUTPUT_FRAME, "T": t, "F": f, "K": k, "H": h,
            "uses_agent_type": bool(args.get("num_agent_types", 0)),
            "onnxruntime_intra_op_threads": ORT_THREADS,
            "network": {key: value for key, value in args.items()}}


def write_description(description: Mapping[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(description, indent=2) + "\n")


def run_onnx(session: Any, batch: HeteroData, relations: Sequence[str]) -> tuple[Tensor, Tensor]:
    """(traj, prob) of an onnxruntime ``session`` on ``batch``."""
    feeds = {name: value.cpu().numpy() for name, value in onnx_inputs(batch, relations).items()}
    wanted = {i.name for i in session.get_inputs()}
    traj, prob = session.run(list(OUTPUTS), {k: v for k, v in feeds.items() if k in wanted})
    return torch.from_numpy(traj), torch.from_numpy(prob)


def ort_session(path: str | Path) -> Any:
    """An onnxruntime CPU session of ``path`` with :data:`ORT_THREADS` intra-op threads."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = ORT_THREADS
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def compare(path: str | Path, model: nn.Module, batches: Mapping[str, HeteroData]
            ) -> dict[str, dict[str, float]]:
    """onnxruntime on the file at ``path`` against ``model`` (torch) on each named batch:
    name -> {agents, traj (max |Δ| in m), prob (max |Δ|)}."""
    session = ort_session(path)
    out = {}
    for name, batch in batches.items():
        with torch.no_grad():
            ref = model(batch)
        traj, prob = run_onnx(session, batch, model.relations)
        if traj.shape != ref.traj.shape or prob.shape != ref.prob.shape:
            raise ValueError(f"{name}: onnxruntime shapes {tuple(traj.shape)}, {tuple(prob.shape)}; "
                             f"torch {tuple(ref.traj.shape)}, {tuple(ref.prob.shape)}")
        out[name] = {"agents": int(batch["agent"].num_nodes),
                     "traj": float((traj - ref.traj).abs().max()) if traj.numel() else 0.0,
                     "prob": float((prob - ref.prob).abs().max()) if prob.numel() else 0.0}
    return out
