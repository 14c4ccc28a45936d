"""What the backends share: their names, the ``auto`` device rule, the registry of fused twins.

A fused twin is a subclass of a reference layer that overrides ``forward`` only (the reference
layer documents what it may read: its "backend hook"). :func:`register_fused` records it under its
one base class; :func:`proin_pyg.nn.kernels.set_backend` then swaps it in by ``__class__``,
keeping every parameter and buffer, and a module whose class has no twin keeps its class.
"""
from __future__ import annotations

from torch import Tensor, nn

KERNELS = ("auto", "reference", "fused")

#: reference layer class -> its fused twin (exact classes: a subclass of a reference layer has no
#: twin until one is registered for it)
FUSED: dict[type, type] = {}


def check_kernels(kernels: str) -> str:
    if kernels not in KERNELS:
        raise ValueError(f"unknown kernels {kernels!r}; choose from {KERNELS}")
    return kernels


def use_fused(kernels: str, x: Tensor) -> bool:
    """Whether a layer set to ``kernels`` runs the fused kernels on input ``x``: ``auto`` runs them
    where ``x`` lives on a CPU (decided per call: the device is known only then)."""
    if kernels == "auto":
        return x.device.type == "cpu"
    return kernels == "fused"


def register_fused(twin: type) -> type:
    """Record ``twin`` as the fused implementation of its single base class (usable as a class
    decorator). The twin overrides ``forward`` only, holds a ``backend`` attribute (``"fused"`` or
    ``"auto"``, set by ``set_backend``) and may define ``supports(module) -> bool`` (a classmethod)
    to refuse a module it cannot run (the module then stays reference)."""
    if len(twin.__bases__) != 1 or not issubclass(twin, nn.Module):
        raise TypeError(f"{twin.__name__}: a fused twin subclasses exactly one reference module class")
    FUSED[twin.__bases__[0]] = twin
    return twin


def reference_class(module: nn.Module) -> type:
    """The reference class of ``module``: its class, or the base of a registered fused twin."""
    cls = type(module)
    base = cls.__bases__[0] if len(cls.__bases__) == 1 else None
    return base if base is not None and FUSED.get(base) is cls else cls
