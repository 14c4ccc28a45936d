"""Non-finite inputs: which float tensors of a batch hold NaN or inf (one host sync), and a copy of
the batch with them zeroed (no host sync), so that a bad batch can be skipped without leaving one
DDP rank out of the backward pass (:meth:`proin_pyg.module.ProInModule.training_step`)."""
from __future__ import annotations

import copy

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

__all__ = ["non_finite_inputs", "sanitize_inputs"]


def non_finite_inputs(batch: HeteroData) -> list[str]:
    """Names (``'agent.x'``, ``'lane.pos'``, ...) of floating-point tensors holding NaN or inf.

    Only float tensors are inspected; ``y`` is checked where ``y_valid`` marks it observed. One
    host synchronisation per batch (all flags are read together).
    """
    names: list[str] = []
    flags: list[torch.Tensor] = []
    for store in batch.node_stores + batch.edge_stores:
        key = store._key if isinstance(store._key, str) else "__".join(store._key)
        for name, value in store.items():
            if not (isinstance(value, torch.Tensor) and value.is_floating_point()):
                continue
            bad = ~torch.isfinite(value)
            if name == "y" and "y_valid" in store:
                valid = store["y_valid"]
                bad = bad & valid.view(valid.shape + (1,) * (value.dim() - valid.dim()))
            names.append(f"{key}.{name}")
            flags.append(bad.any())
    if not flags:
        return []
    return [n for n, b in zip(names, torch.stack(flags).tolist()) if b]


def sanitize_inputs(batch: HeteroData) -> tuple[HeteroData, Tensor, list[str]]:
    """The batch with every non-finite float value replaced by 0, without a host sync.

    The same tensors as :func:`non_finite_inputs` are inspected. ``batch`` is not changed: the
    result is a shallow copy whose stores hold the cleaned tensors.

    Returns:
        (clean batch, bool [M] on the batch's device: tensor ``names[m]`` held a non-finite
        value, names [M] such as ``'agent.x'``).
    """
    clean = copy.copy(batch)
    flags: list[Tensor] = []
    names: list[str] = []
    for store in clean.node_stores + clean.edge_stores:
        key = store._key if isinstance(store._key, str) else "__".join(store._key)
        for name, value in list(store.items()):
            if not (isinstance(value, torch.Tensor) and value.is_floating_point()):
                continue
            finite = torch.isfinite(value)
            checked = finite
            if name == "y" and "y_valid" in store:
                checked = finite | ~store["y_valid"].unsqueeze(-1)
            flags.append(~checked.all())
            names.append(f"{key}.{name}")
            store[name] = torch.where(finite, value, torch.zeros((), dtype=value.dtype, device=value.device))
    device = flags[0].device if flags else torch.device("cpu")
    return clean, torch.stack(flags) if flags else torch.zeros(0, dtype=torch.bool, device=device), names
