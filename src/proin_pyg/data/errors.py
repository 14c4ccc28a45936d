"""The one exception type for bad input files."""
from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pyarrow


class ScenarioError(ValueError):
    """A scenario, map or lane list that cannot be turned into a correct scene graph.

    The message always names the offending file and the problem: ``"<path>: <problem>"``.

    Args:
        path: the file (or directory) the bad input came from.
        problem: what is wrong with it.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path) if path else "<unknown source>"
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    #: What the problem lies in: ``"input"`` (the scenario's own file) or ``"map"`` (a map file,
    #: whose fix or replacement may make the scenario processable).
    kind = "input"

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        # Keeps the two-argument constructor picklable (DataLoader workers pickle exceptions).
        return (type(self), (self.path, self.problem))


class MapError(ScenarioError):
    """A map file (AV1 city map, AV2 map JSON) that cannot be read; ``path`` names the map file."""

    kind = "map"


class LimitError(ScenarioError):
    """A scene beyond a size cap (:class:`~proin_pyg.data.scene.SceneLimits`); retried when the
    caps change."""

    kind = "limit"


FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_float32_range(path: str | os.PathLike[str], values: np.ndarray, what: str) -> None:
    """Raise :class:`ScenarioError` when finite ``values`` lie outside the float32 range.

    Scene tensors are float32: a larger finite value would become +-inf there.
    """
    if values.size and float(np.abs(values).max(initial=0.0)) > FLOAT32_MAX:
        raise ScenarioError(path, f"{what} outside the float32 range (|value| > {FLOAT32_MAX:.3g})")


def check_complete(path: str | os.PathLike[str], table: "pyarrow.Table", columns: Sequence[str]) -> None:
    """Raise :class:`ScenarioError` when a freshly read table has no rows or nulls in ``columns``."""
    if table.num_rows == 0:
        raise ScenarioError(path, "no rows")
    for name in columns:
        if table.column(name).null_count:
            raise ScenarioError(path, f"missing values in column {name}")
