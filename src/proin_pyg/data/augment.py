"""Train-time augmentation of a scenario graph: :class:`RandomFlip` (mirror about the x-axis) and
:class:`RandomHistoryMask` (hide the first history steps); ordering and seeding in
:mod:`~proin_pyg.data.transforms`.

Both classes keep ``proin_pyg.data.transforms`` as their ``__module__``, where they were defined
before issue 27 (:mod:`~proin_pyg.data.transforms` sets it when it imports them, which the package
always does first): a pickled transform names its class by that path, and a ``pre_transform``'s
pickle is part of its processed folder's hash (:func:`~proin_pyg.data.processing.transform_key`;
``tests/test_datasets.py::test_processed_folder_names_are_those_of_earlier_versions``).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.transforms import BaseTransform

#: Leading geometric columns of ``data['lane'].x`` (Δx, Δy, Cx, Cy); attributes follow.
NUM_LANE_GEOMETRY = 4


def _swap_left_right(name: str) -> str:
    """``turn_left`` -> ``turn_right``, ``right_mark_X`` -> ``left_mark_X``; others unchanged."""
    if "left" in name:
        return name.replace("left", "right")
    if "right" in name:
        return name.replace("right", "left")
    return name


def flip_permutation(lane_feature_names: Sequence[str]) -> list[int]:
    """Column permutation of ``data['lane'].x`` [L, 4 + A] that swaps the left/right attributes.

    A name with a left/right counterpart absent from ``lane_feature_names`` keeps its column.
    """
    names = list(lane_feature_names)
    index = {name: i for i, name in enumerate(names)}
    perm = [index.get(_swap_left_right(name), i) for i, name in enumerate(names)]
    return list(range(NUM_LANE_GEOMETRY)) + [NUM_LANE_GEOMETRY + p for p in perm]


def _negate_y(t: Tensor) -> Tensor:
    """New tensor with the last-dimension column 1 negated (t[..., 1] -> −t[..., 1])."""
    sign = torch.ones(t.shape[-1], dtype=t.dtype)
    sign[1] = -1
    return t * sign


class RandomFlip(BaseTransform):
    """With probability ``p``, mirror the scene about its x-axis (y -> −y).

    Negates every y coordinate (agent ``x`` dy, ``pos``, ``y``; lane ``x`` Δy and Cy, ``pos``; the
    y of any edge ``edge_attr`` [E, 2] already present), swaps the ``left`` / ``right`` lane edge
    types and the attribute columns named ``*left*`` / ``*right*`` (``turn_left`` ↔ ``turn_right``,
    ``left_mark_X`` ↔ ``right_mark_X``), and sets ``rotation`` to ``rotation @ diag(1, −1)`` so that
    ``world = scene @ rotation[0].T + origin`` still holds. Applying the flip twice is the identity.

    A mark keeps its type: AV2 names a double line (``DASH_SOLID_*`` / ``SOLID_DASH_*``) from the
    lane's own side, the first word being the line nearest the lane (one shared line is the right
    neighbour's ``SOLID_DASH`` where it is the lane's ``DASH_SOLID``; a two-way left-turn lane has
    ``DASH_SOLID_YELLOW`` on both sides, dashed towards itself). A mirror keeps every lane on its
    own side of every line, so only the side changes, never ``DASH_SOLID`` ↔ ``SOLID_DASH``.
    """

    def __init__(self, p: float = 0.3, lane_feature_names: Sequence[str] = ()) -> None:
        self.p = float(p)
        self.lane_feature_names = list(lane_feature_names)
        self._perm = torch.tensor(flip_permutation(self.lane_feature_names))

    def forward(self, data: HeteroData) -> HeteroData:
        if self.p <= 0 or (self.p < 1 and float(torch.rand(())) >= self.p):
            return data
        return flip(data, self._perm)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(p={self.p}, lane_feature_names={self.lane_feature_names})"


def flip(data: HeteroData, perm: Tensor | None = None) -> HeteroData:
    """Mirror a (shallow-copied) scene about its x-axis; see :class:`RandomFlip`.

    Args:
        data: the scene; its stores are modified by assignment only (no tensor is written in place).
        perm: column permutation of ``data['lane'].x`` from :func:`flip_permutation`; None keeps
            the attribute columns.
    """
    agent, lane = data["agent"], data["lane"]
    agent.x = agent.x * torch.tensor([1.0, -1.0, 1.0], dtype=agent.x.dtype)
    agent.pos = _negate_y(agent.pos)
    if "y" in agent:
        agent.y = _negate_y(agent.y)
    x = lane.x * _lane_sign(lane.x)
    lane.x = x if perm is None else x[:, perm]
    lane.pos = _negate_y(lane.pos)
    if "rotation" in data:
        data.rotation = data.rotation * torch.tensor([1.0, -1.0], dtype=data.rotation.dtype)
    _swap_lane_edges(data)
    for store in data.edge_stores:
        attr = store.get("edge_attr")
        if isinstance(attr, Tensor) and attr.dim() == 2 and attr.size(1) == 2:
            store.edge_attr = _negate_y(attr)
    return data


def _lane_sign(x: Tensor) -> Tensor:
    """[4 + A] multiplier negating Δy (column 1) and Cy (column 3)."""
    sign = torch.ones(x.size(1), dtype=x.dtype)
    sign[1] = -1
    sign[3] = -1
    return sign


def _swap_lane_edges(data: HeteroData) -> None:
    """Exchange the ('lane', 'left', 'lane') and ('lane', 'right', 'lane') edge stores."""
    left, right = ("lane", "left", "lane"), ("lane", "right", "lane")
    has_left, has_right = left in data.edge_types, right in data.edge_types
    left_items = dict(data[left].items()) if has_left else None
    right_items = dict(data[right].items()) if has_right else None
    for key, items in ((left, right_items), (right, left_items)):
        if items is None:
            if key in data.edge_types:
                del data[key]
            continue
        store = data[key]
        for name in list(store.keys()):
            del store[name]
        for name, value in items.items():
            store[name] = value


class RandomHistoryMask(BaseTransform):
    """With probability ``p``, drop the first ⌊fraction · T⌋ history steps of every agent.

    Those steps get valid flag 0 and displacement 0, and each agent's first remaining valid
    displacement becomes 0 (it would touch a missing step), as the schema requires (ProIn §IV-A:
    p = 0.3, first 30 %). Positions at T are unchanged, so the interaction edges are unaffected
    except through D when T − 1 falls inside the mask (never for fraction < 1 − 1/T).
    """

    def __init__(self, p: float = 0.3, fraction: float = 0.3) -> None:
        self.p = float(p)
        self.fraction = float(fraction)

    def forward(self, data: HeteroData) -> HeteroData:
        if self.p <= 0 or (self.p < 1 and float(torch.rand(())) >= self.p):
            return data
        agent = data["agent"]
        agent.x = mask_history(agent.x, int(self.fraction * agent.x.size(1)))
        return data

    def __repr__(self) -> str:
        return f"{type(self).__name__}(p={self.p}, fraction={self.fraction})"


def mask_history(x: Tensor, num_steps: int) -> Tensor:
    """A copy of agent history ``x`` [N, T, 3] with its first ``num_steps`` steps invalid.

    Returns:
        [N, T, 3]: steps < num_steps zeroed; the first valid step of each agent gets (0, 0, 1).
    """
    if num_steps <= 0:
        return x.clone()
    out = x.clone()
    out[:, :num_steps] = 0
    valid = out[:, :, 2] > 0  # [N, T]
    has_valid = valid.any(dim=1)
    first = valid.to(torch.uint8).argmax(dim=1)
    rows = torch.nonzero(has_valid, as_tuple=True)[0]
    out[rows, first[rows], :2] = 0
    return out
