"""Costs flat in the split's size (issue 25, item 6): ``raw_path`` is a lookup, not a scan; the
parent's batched result handling writes the same processed folder; a reopen lists each folder once.
No timed assertions: the costs are counted (calls, listings), the timings are bench/README.md's."""
from __future__ import annotations

import os
from pathlib import Path

from processed import ProcessedRoot
from proin_pyg.data import Argoverse1Dataset


def _scan(ds, idx: int) -> str:
    """``raw_path`` as it was: the first raw input whose name is scene ``idx``'s."""
    name = ds.scenario_ids[idx]
    return next(raw for raw in ds._raw if type(ds)._name(raw) == name)


def _count_names(monkeypatch, cls) -> list[str]:
    calls: list[str] = []
    original = cls._name

    def counted(raw: str) -> str:
        calls.append(raw)
        return original(raw)

    monkeypatch.setattr(cls, "_name", staticmethod(counted))
    return calls


def test_raw_path_is_a_lookup_built_once(generated_root: Path, tmp_path: Path, monkeypatch) -> None:
    ds = Argoverse1Dataset(generated_root, "train", processed_root=tmp_path, log=False)
    assert len(ds) == 32
    expected = [_scan(ds, i) for i in range(len(ds))]
    names = _count_names(monkeypatch, Argoverse1Dataset)
    listings: list[str] = []
    real_listdir, real_scandir = os.listdir, os.scandir
    monkeypatch.setattr(os, "listdir", lambda *a: (listings.append(a), real_listdir(*a))[1])
    monkeypatch.setattr(os, "scandir", lambda *a: (listings.append(a), real_scandir(*a))[1])
    for _ in range(3):  # every call after the first is a dict lookup
        assert [ds.raw_path(i) for i in range(len(ds))] == expected
    assert names == [] and listings == []  # the names come from the open, no folder is read
    assert ds._raw_index is ds._raw_index and len(ds._raw_index) == len(ds._raw)
    assert ds.raw_path(-1) == expected[-1]
    assert [Path(p).stem for p in expected] == ds.scenario_ids


def test_opening_names_each_input_once(generated_root: Path, tmp_path: Path, monkeypatch) -> None:
    Argoverse1Dataset(generated_root, "train", processed_root=tmp_path, log=False)
    names = _count_names(monkeypatch, Argoverse1Dataset)
    ds = Argoverse1Dataset(generated_root, "train", processed_root=tmp_path, log=False)
    assert len(names) == len(ds._raw)  # once per input, not once per use


def test_raw_path_av2_and_subsets(av2_processed: ProcessedRoot) -> None:
    ds = av2_processed.dataset("train")
    assert [ds.raw_path(i) for i in range(len(ds))] == [_scan(ds, i) for i in range(len(ds))]
    sub = ds[1:]  # a PyG subset keeps indexing the dataset's own scenes
    assert sub.raw_path(0) == ds.raw_path(0)
