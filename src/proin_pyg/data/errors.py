"""The one exception type for bad input files."""
from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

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

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        # Keeps the two-argument constructor picklable (DataLoader workers pickle exceptions).
        return (type(self), (self.path, self.problem))


def check_complete(path: str | os.PathLike[str], table: "pyarrow.Table", columns: Sequence[str]) -> None:
    """Raise :class:`ScenarioError` when a freshly read table has no rows or nulls in ``columns``."""
    if table.num_rows == 0:
        raise ScenarioError(path, "no rows")
    for name in columns:
        if table.column(name).null_count:
            raise ScenarioError(path, f"missing values in column {name}")
