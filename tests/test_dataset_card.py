"""The dataset card: the tables of docs/schema.md (Measured sizes) are those of the shared samples,
and ``print(ds)`` / ``print(ds[0])`` say what a PyG user needs to know."""
from __future__ import annotations

from pathlib import Path

import pytest
from torch_geometric.data.summary import Summary

from processed import ProcessedRoot
from proin_pyg.data import InteractionGraph


SCHEMA = Path(__file__).resolve().parents[1] / "docs" / "schema.md"


def stats_table(cls: type) -> dict[str, dict[str, str]]:
    """{split: {row name: value}} of the table of ``cls`` in docs/schema.md (Measured sizes)."""
    section = SCHEMA.read_text().split(f"### {cls.__name__}\n", 1)[1].split("\n#", 1)[0]
    lines = [[cell.strip() for cell in line.strip().strip("|").split("|")]
             for line in section.splitlines() if line.startswith("|") and not line.startswith("|---")]
    header, body = lines[0], lines[1:]
    table: dict[str, dict[str, str]] = {split: {} for split in header[1:]}
    for name, *values in body:
        for split, value in zip(header[1:], values, strict=True):
            table[split][name] = value
    return table


def rows(summary: Summary) -> dict[str, str]:
    out = {"scenes": str(summary.num_graphs)}
    for node_type, stats in summary.num_nodes_per_type.items():
        out[f"{node_type} nodes"] = f"{stats.mean:.1f}"
    for (src, rel, dst), stats in summary.num_edges_per_type.items():
        out[f"({src}, {rel}, {dst})"] = f"{stats.mean:.1f}"
    return out


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:std")  # PyG's std of a one-scene split
@pytest.mark.parametrize("which", ["av1", "av2"])
def test_stats_tables_are_those_of_the_shared_samples(which: str, request: pytest.FixtureRequest) -> None:
    processed: ProcessedRoot = request.getfixturevalue(f"{which}_processed")  # conftest
    table = stats_table(processed.cls)
    assert len(table) >= 2
    for split, documented in table.items():
        ds = processed.dataset(split, transform=InteractionGraph())
        assert documented == rows(Summary.from_dataset(ds)), split


def test_dataset_repr(av2_processed: ProcessedRoot) -> None:
    ds = av2_processed.dataset("val", transform=InteractionGraph())
    assert repr(ds) == ("Argoverse2Dataset(6, split='val', T=50, F=60, dilations=(1, 2, 4, 8), "
                        f"transform={ds.transform!r})")
    text = str(ds[0])
    assert text.startswith("ScenarioGraph(") and "mode" not in text
    assert f"x=[{ds[0]['agent'].num_nodes}, 50, 3]" in text  # the history's shape at a glance
    ds.transform = None
    assert repr(ds) == "Argoverse2Dataset(6, split='val', T=50, F=60, dilations=(1, 2, 4, 8))"
