"""Real Argoverse samples processed once per test session (the ``av1_processed`` /
``av2_processed`` fixtures of conftest.py).

A :class:`ProcessedRoot` is a tmp root whose split folders link to the shared samples; the processed
files go under it (``root/processed``), written the first time a split is opened with the default
processing options and read from there by every later :meth:`ProcessedRoot.dataset` call of the
session, whatever its ``transform`` or ``subset``. Tests that check processing itself (its options,
resuming, corruption, skips, pools) keep building their own roots.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from proin_pyg.data import ScenarioDataset


@dataclass(frozen=True)
class ProcessedRoot:
    """A root of linked real samples, processed on first use of each split.

    Attributes:
        cls: the dataset class (``Argoverse1Dataset`` / ``Argoverse2Dataset``).
        root: the tmp root; ``root/<split>`` links to the shared split folder.
        splits: the split names it holds (AV1: ``forecasting_sample``, ``train``; AV2: ``train``,
            ``val``, ``test``).
        kwargs: further arguments of every dataset (AV1: ``map_dir``, the shared maps).
    """

    cls: type[ScenarioDataset]
    root: Path
    splits: tuple[str, ...]
    kwargs: dict[str, Any] = field(default_factory=dict)

    def dataset(self, split: str, **kwargs: Any) -> ScenarioDataset:
        """``cls(root, split, log=False, **kwargs)``: the processed files of the session, read back
        (processed now if this is the split's first use). ``kwargs`` must leave the processing
        options at their defaults (``transform``, ``subset``: any)."""
        if split not in self.splits:
            raise ValueError(f"{self.root} holds the splits {self.splits}, not {split!r}")
        return self.cls(self.root, split, **{"log": False, **self.kwargs, **kwargs})


def linked_root(root: Path, shared: Path, splits: tuple[str, ...], data_folder: bool) -> Path:
    """``root/<split>`` (``root/<split>/data`` with ``data_folder``, AV1's layout) linked to the
    same folder of ``shared``."""
    for split in splits:
        link = root / split / "data" if data_folder else root / split
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(shared / split / "data" if data_folder else shared / split)
    return root
