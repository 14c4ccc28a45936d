"""The network backends: the reference layers and their fused twins, chosen in one place.

``Execution(kernels=...).apply`` and :meth:`ProIn.set_kernels <proin_pyg.nn.ProIn.set_kernels>` call
:func:`set_backend`, which picks the implementation of every layer:

- ``"reference"``: the layers as defined (:mod:`proin_pyg.nn.interaction`,
  :mod:`proin_pyg.nn.laneconv`), plain PyG ``MessagePassing.propagate`` and
  a softmax with ``index_add_`` sums (:mod:`proin_pyg.nn.sums`); no host synchronisation, any
  device, ``torch.compile``-able and ONNX-exportable (docs/export.md).
- ``"fused"``: the subclasses of this package, :class:`FusedInteractionConv`,
  :class:`FusedInteractionBlock`, :class:`FusedLaneConv` and :class:`FusedLaneConvs` (folded
  weights, target-sorted edges, CSR products; first-order autograd only), faster on a CPU
  (bench/README.md, "Network backends").
- ``"auto"`` (default): the same subclasses, each running ``fused`` where its input lives on a CPU
  and the reference ``forward`` elsewhere (:func:`use_fused`; on CUDA the fused kernels' sorting
  and CSR building cost host synchronisations, and PyG's scatter kernels are the ones tuned for
  GPUs).

Each twin overrides ``forward`` only and reads its reference layer through the hook that layer
documents. A module whose class has no registered twin (:data:`FUSED`, :func:`register_fused`)
stays reference under every backend. Both give the same outputs and gradients to float32 rounding
(tests/test_kernels.py) and hold the same ``state_dict``. docs/performance.md lists each trick.

This package is imported, within :mod:`proin_pyg.nn`, by :mod:`proin_pyg.nn.proin` only (the one
selection point; tests/test_imports.py); the reference layers import nothing from it.
"""
from __future__ import annotations

from typing import TypeVar

from torch import nn

from .base import FUSED, KERNELS, check_kernels, reference_class, register_fused, use_fused
from .interaction import FusedInteractionBlock, FusedInteractionConv, interaction, interaction_block
from .laneconv import FusedLaneConv, FusedLaneConvs, lane_conv, lane_convs
from . import receptive  # noqa: E402 - the needed-lanes map encoder of fused inference

__all__ = ["FUSED", "KERNELS", "FusedInteractionBlock", "FusedInteractionConv", "FusedLaneConv",
           "FusedLaneConvs", "backend_of", "check_kernels", "interaction", "interaction_block",
           "lane_conv", "lane_convs", "receptive", "reference_class", "register_fused", "set_backend",
           "set_kernels", "use_fused"]

for _twin in (FusedInteractionConv, FusedInteractionBlock, FusedLaneConv, FusedLaneConvs):
    register_fused(_twin)

M = TypeVar("M", bound=nn.Module)


def set_backend(module: M, backend: str) -> M:
    """Run every layer of ``module`` (itself included) on ``backend`` (:data:`KERNELS`), in place.

    A layer whose reference class has a registered fused twin that supports it becomes that twin
    (``__class__`` swapped, its ``backend`` set to ``"fused"`` or ``"auto"``) under ``fused`` and
    ``auto``, and its reference class again under ``reference``; the parameters, buffers and
    ``state_dict`` keys stay as they are. Every other module is left alone. Returns ``module``.
    """
    check_kernels(backend)
    for m in module.modules():
        ref = reference_class(m)
        twin = FUSED.get(ref) if backend != "reference" else None
        if twin is not None and not getattr(twin, "supports", lambda _: True)(m):
            twin = None
        target = ref if twin is None else twin
        if type(m) is not target:
            m.__class__ = target
        if twin is None:
            m.__dict__.pop("backend", None)
        else:
            m.backend = backend
    return module


def backend_of(module: nn.Module) -> str:
    """``"reference"`` for a module running its reference class, else its twin's ``backend``."""
    return "reference" if reference_class(module) is type(module) else module.backend


#: the former name of :func:`set_backend`
set_kernels = set_backend
