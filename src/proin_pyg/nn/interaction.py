"""The interaction graph convolution G of ProIn (paper §III-B, eq. 3 and 4) and a stack of them.

For a target node i (features a_i) and its source neighbours j ∈ N(i) (features m_j, relative
position Δd_ij = p_j − p_i):

    g_ij  = φ2(concat[a_i W1, m_j, φ1(Δd_ij)])                                 (eq. 3)
    α_ij  = softmax_{j ∈ N(i)} φ3(g_ij)        separately for each channel
    a_i'  = Σ_{j ∈ N(i)} α_ij ⊙ (g_ij W3) + a_i W2                              (eq. 4)

φ1, φ2, φ3 are two-layer MLPs (Linear -> LayerNorm -> ReLU -> Linear) with ``hidden`` (128)
hidden and output units; W1, W2, W3 are bias-free Linear maps. After G (``post="lanegcn"``, the
default, as LaneGCN's attention blocks):

    out = ReLU(a + Norm(Linear(ReLU(Norm(a')))))     Norm = LayerNorm by default

``post="none"`` returns a' itself. This module is the definition and imports no backend: the fused
subclasses in :mod:`proin_pyg.nn.kernels` override ``forward`` through the hook documented on each
class, and :func:`proin_pyg.nn.kernels.set_backend` swaps them in (docs/performance.md).
"""
from __future__ import annotations

import importlib
import inspect
import warnings
from typing import Any, Callable, Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as recompute_in_backward
from torch_geometric.nn import MessagePassing

from .sums import index_sum, segment_softmax
from .mlp import MLP, make_norm


class RenamedOptionWarning(DeprecationWarning):
    """A layer option passed, set or read under its former name (``checkpoint``, now ``recompute``)."""


# shown once per place (a DeprecationWarning outside __main__ is hidden by default)
warnings.filterwarnings("default", category=RenamedOptionWarning)


def renamed_recompute(recompute: bool, checkpoint: Optional[bool], where: str) -> bool:
    """The ``recompute`` option of ``where``, given as ``recompute`` or under its former name
    ``checkpoint`` (one :class:`RenamedOptionWarning`; both given and different: ValueError)."""
    if checkpoint is None:
        return bool(recompute)
    warnings.warn(f"{where}(checkpoint=...) is renamed recompute=... (the per-edge work recomputed in "
                  "the backward pass)", RenamedOptionWarning, stacklevel=3)
    if recompute and not checkpoint:
        raise ValueError(f"{where}: recompute=True and checkpoint=False (its former name) disagree")
    return bool(checkpoint)


class InteractionConv(MessagePassing):
    """One bipartite interaction layer G (source -> target), e.g. lane->agent or agent->agent.

    Args:
        src_channels: source feature size S (m_j).
        dst_channels: target feature size D (a_i).
        hidden: size of φ1..φ3 and of G's output (128 in the paper).
        edge_dim: size of Δd (2: source position minus target position).
        post: ``"lanegcn"`` (Norm, ReLU, Linear, Norm, residual add of a_i, ReLU) or ``"none"``.
        norm: norm of the post block, ``"layer"``, ``"group"`` or ``"none"``.
        num_groups: groups for ``norm="group"``.
        zero_init: start the post block's residual branch at zero (its last norm's scale, or the
            Linear when ``norm="none"``), so that the layer begins as out = ReLU(a_i).
        recompute: recompute the per-edge work in the backward pass instead of keeping its
            activations (activation checkpointing: same values and gradients, less memory).
        chunk_edges: with ``recompute``, the fused kernels recompute target ranges of about this
            many edges each (the reference recomputes the whole layer at once).
        checkpoint: the former name of ``recompute`` (deprecated: a :class:`RenamedOptionWarning`).

    Backend hook: a subclass that computes eq. 3/4 another way (``FusedInteractionConv`` in
    :mod:`proin_pyg.nn.kernels`) overrides :meth:`forward` only. It may read the parameters
    ``w1``, ``w2``, ``w3`` (bias-free Linear), ``phi1``, ``phi2``, ``phi3``
    (:class:`~proin_pyg.nn.mlp.MLP`: ``lin1``, ``norm``, ``lin2``, :meth:`~proin_pyg.nn.mlp.MLP.hidden`;
    ``phi3.lin2`` has no bias) and the settings ``src_channels``, ``dst_channels``, ``hidden``,
    ``recompute``, ``chunk_edges``; it computes a' and hands it to :meth:`finish`. These names are
    the contract; nothing else of this class is (the attribute ``checkpoint`` still reads and sets
    ``recompute``, with a :class:`RenamedOptionWarning`).
    """

    def __init__(self, src_channels: int, dst_channels: int, hidden: int = 128, edge_dim: int = 2,
                 post: str = "lanegcn", norm: str = "layer", num_groups: int = 1,
                 zero_init: bool = False, recompute: bool = False,
                 chunk_edges: int = 32768, checkpoint: Optional[bool] = None) -> None:
        super().__init__(aggr="sum", node_dim=0)
        if post not in ("lanegcn", "none"):
            raise ValueError(f"unknown post block {post!r} (use 'lanegcn' or 'none')")
        self.src_channels, self.dst_channels, self.hidden = src_channels, dst_channels, hidden
        self.recompute = renamed_recompute(recompute, checkpoint, type(self).__name__)
        self.chunk_edges = int(chunk_edges)
        self.w1 = nn.Linear(dst_channels, hidden, bias=False)
        self.w2 = nn.Linear(dst_channels, hidden, bias=False)
        self.w3 = nn.Linear(hidden, hidden, bias=False)
        self.phi1 = MLP(edge_dim, hidden, hidden)
        self.phi2 = MLP(2 * hidden + src_channels, hidden, hidden)
        # φ3's last Linear has no bias: a bias adds the same constant to every logit of a channel,
        # which the softmax over j cancels (its gradient is zero in exact arithmetic)
        self.phi3 = MLP(hidden, hidden, hidden, out_bias=False)
        self.post = post
        if post == "lanegcn":
            self.post_norm = make_norm(norm, hidden, num_groups)
            self.post_lin = nn.Linear(hidden, dst_channels, bias=False)
            self.post_lin_norm = make_norm(norm, dst_channels, num_groups)
        self.zero_init = zero_init
        self._alpha: Optional[Tensor] = None  # α of the running forward, read by attend()
        self._keep_alpha = False
        self._zero_residual()

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """
        Args:
            x_src: [Ns, S] source features m.
            x_dst: [Nd, D] target features a.
            edge_index: long [2, E], row 0 source j, row 1 target i.
            edge_attr: [E, edge_dim] Δd = source position - target position.
            return_attention: also return the softmax weights α.

        Returns:
            [Nd, D] (post="lanegcn") or [Nd, hidden] (post="none"); with ``return_attention`` also
            α [E, hidden] (input edge order), which sums to 1 over the edges of each target.
        """
        out, alpha = self.attend(x_src, x_dst, edge_index, edge_attr)
        out = self.finish(out, x_dst)
        return (out, alpha) if return_attention else out

    def attend(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor
               ) -> tuple[Tensor, Tensor]:
        """eq. 3/4 without the post block: (a' [Nd, hidden], α [E, hidden])."""
        args = (edge_index, x_src, self.w1(x_dst), edge_attr, (x_src.size(0), x_dst.size(0)))
        self._keep_alpha = True  # only this call keeps α: a recomputation in backward does not
        try:
            if self.recompute and torch.is_grad_enabled():
                agg = recompute_in_backward(self._propagate, *args, use_reentrant=False)
            else:
                agg = self._propagate(*args)
        finally:
            self._keep_alpha = False
        alpha, self._alpha = self._alpha, None
        return agg + self.w2(x_dst), alpha

    @property
    def checkpoint(self) -> bool:
        """The former name of ``recompute`` (deprecated: a :class:`RenamedOptionWarning`)."""
        warnings.warn("InteractionConv.checkpoint is renamed recompute", RenamedOptionWarning, stacklevel=2)
        return self.recompute

    @checkpoint.setter
    def checkpoint(self, value: bool) -> None:
        warnings.warn("InteractionConv.checkpoint is renamed recompute", RenamedOptionWarning, stacklevel=2)
        self.recompute = bool(value)

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a whole layer pickled before the rename holds ``checkpoint`` in its __dict__
        if "recompute" not in state:
            state["recompute"] = bool(state.pop("checkpoint", False))
        super().__setstate__(state)

    def _propagate(self, edge_index: Tensor, m: Tensor, aw: Tensor, edge_attr: Tensor,
                   size: tuple[int, int]) -> Tensor:
        return self.propagate(edge_index, m=m, aw=aw, edge_attr=edge_attr, size=size)

    def message(self, m_j: Tensor, aw_i: Tensor, edge_attr: Tensor, index: Tensor,
                ptr: Optional[Tensor], size_i: Optional[int]) -> Tensor:
        """α_ij ⊙ (g_ij W3) [E, hidden], with aw_i = a_i W1 and m_j per edge."""
        g = self.phi2(torch.cat([aw_i, m_j, self.phi1(edge_attr)], dim=-1))  # eq. 3
        alpha = segment_softmax(self.phi3(g), index, size_i)  # per target i and channel
        if self._keep_alpha:
            self._alpha = alpha
        return alpha * self.w3(g)

    def aggregate(self, inputs: Tensor, index: Tensor, ptr: Optional[Tensor] = None,
                  dim_size: Optional[int] = None) -> Tensor:
        """The sum over each target's messages as ``index_add_`` (:func:`~proin_pyg.nn.sums.index_sum`:
        exports as ONNX ScatterND); [E, C] -> [dim_size, C]."""
        return index_sum(inputs, index, dim_size)

    def finish(self, out: Tensor, x_dst: Tensor) -> Tensor:
        """The post block on a' [Nd, hidden] (identity for post="none"): [Nd, D] or [Nd, hidden].
        Part of the backend hook (class docstring)."""
        if self.post == "lanegcn":
            out = self.post_lin_norm(self.post_lin(F.relu(self.post_norm(out))))
            out = F.relu(out + x_dst)
        return out

    def _zero_residual(self) -> None:
        if not (self.zero_init and self.post == "lanegcn"):
            return
        last = self.post_lin_norm if hasattr(self.post_lin_norm, "weight") else self.post_lin
        nn.init.zeros_(last.weight)

    def reset_parameters(self) -> None:
        super().reset_parameters()
        for m in self.modules():
            if m is not self and hasattr(m, "reset_parameters"):
                m.reset_parameters()
        self._zero_residual()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # noqa: ANN001
        # saved checkpoint files from before φ3's last Linear lost its bias: that bias never
        # changed an output (see __init__), so it is dropped
        state_dict.pop(prefix + "phi3.lin2.bias", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def repeat_targets(edge_index: Tensor, edge_attr: Tensor, copies: int) -> tuple[Tensor, Tensor]:
    """Every edge j -> i repeated as j -> i·copies + c for c = 0..copies−1 (edge-major: the copies
    of an edge are consecutive), with the same attributes. E.g. lane->agent edges to lane->mode
    edges (mode i·K + k of agent i sees agent i's lanes).

    Shapes: [2, E], [E, A] -> [2, E·copies], [E·copies, A].
    """
    if copies == 1:
        return edge_index, edge_attr
    c = torch.arange(copies, device=edge_index.device)
    dst = (edge_index[1, :, None] * copies + c).reshape(-1)
    return (torch.stack([edge_index[0].repeat_interleave(copies), dst]),
            edge_attr.repeat_interleave(copies, dim=0))


#: the options :class:`InteractionBlock` offers to its layer factory, passed as keywords to the
#: factory's parameters of these names (all of them to one that takes ``**kwargs``)
LAYER_OPTIONS = ("edge_dim", "norm", "num_groups", "zero_init", "recompute", "chunk_edges")


def layer_options(conv: Callable[..., nn.Module], options: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``options`` that the factory ``conv`` accepts as keywords. A factory that
    names the former ``checkpoint`` and not ``recompute`` gets ``recompute`` as ``checkpoint`` (a
    :class:`RenamedOptionWarning`)."""
    try:
        params = inspect.signature(conv).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin): pass them all
        return dict(options)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(options)
    keyword = {k for k, p in params.items() if p.kind is not inspect.Parameter.POSITIONAL_ONLY}
    if "recompute" in options and "checkpoint" in keyword and "recompute" not in keyword:
        warnings.warn(f"the layer factory {getattr(conv, '__qualname__', conv)!r} takes checkpoint=, now "
                      "named recompute=; it is passed as checkpoint=", RenamedOptionWarning, stacklevel=3)
        options = {("checkpoint" if k == "recompute" else k): v for k, v in options.items()}
    return {k: v for k, v in options.items() if k in keyword}


def layer_factory(spec: Union[str, Callable[..., nn.Module], None]) -> Callable[..., nn.Module]:
    """The layer factory named by ``spec``: :class:`InteractionConv` for ``None``, the
    ``torch.nn.Module`` class at a class path (``"package.module.Name"``; nothing else at a path is
    called), or ``spec`` itself when it is callable (code, not a file). A checkpoint's class path is
    checked against :data:`proin_pyg.registry.LAYERS` before it gets here."""
    if spec is None:
        return InteractionConv
    if callable(spec):
        return spec
    module, _, name = str(spec).rpartition(".")
    if not module:
        raise ValueError(f"interaction layer {spec!r}: expected a class path 'package.module.Name'")
    try:
        found = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"interaction layer {spec!r} cannot be imported: {err}") from err
    if not (isinstance(found, type) and issubclass(found, nn.Module)):  # before anything calls it
        raise ValueError(f"interaction layer {spec!r} is not a torch.nn.Module class")
    return found


def layer_path(spec: Union[str, Callable[..., nn.Module], None]) -> Optional[str]:
    """``spec`` as :func:`layer_factory` reads it back from a checkpoint: ``None``, a class path."""
    if spec is None or isinstance(spec, str):
        return spec
    return f"{spec.__module__}.{spec.__qualname__}"


class InteractionBlock(nn.Module):
    """``num_layers`` stacked interaction layers (by default :class:`InteractionConv`) updating the
    target features.

    Shapes: x_src [Ns, S], x_dst [Nd, D], edge_index [2, E], edge_attr [E, 2] -> [Nd, D] and, with
    ``return_attention``, a list of ``num_layers`` weight tensors. With ``copies`` = K > 1 the
    target rows are K per target of ``edge_index`` (x_dst [Nd·K, D], row i·K + k), and each row
    attends over its target's neighbours (:func:`repeat_targets`; the weights are then
    [E·K, hidden], in that function's edge order).

    Args:
        conv: the layer factory, called once per layer as
            ``conv(src_channels, dst_channels, hidden, **options)`` with those of the options
            :data:`LAYER_OPTIONS` (``edge_dim``, ``norm``, ``num_groups``, ``zero_init``,
            ``recompute``, ``chunk_edges``) that it names as parameters (all of them if it takes
            ``**kwargs``; one naming the former ``checkpoint`` gets ``recompute`` under that name);
            ``None`` is :class:`InteractionConv`; a class path string is imported
            (:func:`layer_factory`). The layer maps
            ``(x_src, x_dst, edge_index, edge_attr, return_attention=False)`` to [Nd, D], or with
            ``return_attention`` to ([Nd, D], weights [E, *]) (docs/extending.md).
        checkpoint: the former name of ``recompute`` (deprecated: a :class:`RenamedOptionWarning`).
    """

    def __init__(self, num_layers: int, src_channels: int, dst_channels: int, hidden: int = 128,
                 edge_dim: int = 2, norm: str = "layer", num_groups: int = 1,
                 zero_init: bool = False, recompute: bool = False,
                 chunk_edges: int = 32768,
                 conv: Union[str, Callable[..., nn.Module], None] = None,
                 checkpoint: Optional[bool] = None) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError("num_layers must be >= 1")
        recompute = renamed_recompute(recompute, checkpoint, type(self).__name__)
        conv = layer_factory(conv)
        options = layer_options(conv, dict(edge_dim=edge_dim, norm=norm, num_groups=num_groups,
                                           zero_init=zero_init, recompute=recompute,
                                           chunk_edges=chunk_edges))
        self.layers = nn.ModuleList(conv(src_channels, dst_channels, hidden, **options)
                                    for _ in range(num_layers))

    def forward(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False, copies: int = 1) -> tuple[Tensor, list[Tensor]]:
        edge_index, edge_attr = repeat_targets(edge_index, edge_attr, copies)
        weights: list[Tensor] = []
        for layer in self.layers:
            if return_attention:
                x_dst, alpha = layer(x_src, x_dst, edge_index, edge_attr, True)
                weights.append(alpha.detach())
            else:
                x_dst = layer(x_src, x_dst, edge_index, edge_attr)
        return x_dst, weights
