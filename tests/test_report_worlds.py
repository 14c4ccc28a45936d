"""The multi-agent columns of test_per_scenario.csv (issue 24, item 3), by hand."""
from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from torch_geometric.data import HeteroData

from proin_pyg.report import columns, write_csv
from proin_pyg.report_worlds import WorldReport, count_columns, merge_rows, world_columns


def _traj(xs: list[list[float]], steps: int = 3) -> torch.Tensor:
    """[N, K, F, 2]: agent i in world k at (xs[i][k], 0) at every step."""
    x = torch.tensor(xs, dtype=torch.float64)
    return torch.stack([x, torch.zeros_like(x)], -1)[:, :, None].expand(-1, -1, steps, -1).clone()


def test_world_rows_by_hand_and_merged_into_the_focal_csv(tmp_path: Path) -> None:
    # scene s0, two scored agents, ground truth at the origin; world 0: agents at x = 1 and 1.5
    # (FDE 1 and 1.5, 0.5 m apart: both collide), world 1: x = 3 and 0 (mean FDE 1.5)
    batch = HeteroData()
    batch.scenario_id, batch.city = ["s0", "s1"], ["c0", "c1"]
    traj = torch.cat([_traj([[1.0, 3.0], [1.5, 0.0]]), _traj([[5.0, 0.0]])])
    prob = torch.tensor([[0.6, 0.4], [0.5, 0.5]], dtype=torch.float64)
    y, valid = torch.zeros(3, 3, 2, dtype=torch.float64), torch.ones(3, 3, dtype=torch.bool)
    report = WorldReport()
    report.update(batch, traj, prob, y, valid, torch.tensor([0, 0, 1]))
    rows = report.rows()
    got = dict(zip(["scenario_id", "city", *world_columns()], rows[0]))
    assert got["scored_agents"] == 2
    assert got["avgMinFDE_6"] == pytest.approx(1.25) and got["avgMinADE_6"] == pytest.approx(1.25)
    assert got["avgBrierMinFDE_6"] == pytest.approx(1.25 + 0.4 ** 2)
    assert got["avgBrierMinFDE_1"] == pytest.approx(1.25)  # one world kept: renormalised to 1
    assert (got["agents_missed_6"], got["agents_colliding_6"]) == (0, 2)
    # s1: one agent, best world 1 (x = 0); with k = 1 the first of the tied worlds (x = 5) is kept
    s1 = dict(zip(["scenario_id", "city", *world_columns()], rows[1]))
    assert s1["avgMinFDE_6"] == 0.0 and s1["avgMinFDE_1"] == pytest.approx(5.0)
    assert (s1["agents_missed_1"], s1["agents_colliding_1"]) == (1, 0)

    focal = [["s0", "c0", *([0.5] * (len(columns()) - 3)), 0.0]]  # s1 has no focal row
    merged = merge_rows(focal, rows)
    path = write_csv(merged, tmp_path / "t.csv", world_columns(), count_columns())
    with open(path) as handle:
        table = list(csv.DictReader(handle))
    assert list(table[0]) == columns() + world_columns()
    assert [r["scenario_id"] for r in table] == ["s0", "s1"]
    assert table[0]["minFDE_6"] == "0.500000" and table[0]["agents_colliding_6"] == "2"
    assert table[0]["avgMinFDE_6"] == "1.250000" and table[0]["scored_agents"] == "2"
    assert table[1]["minFDE_6"] == "" and table[1]["miss_6"] == "" and table[1]["agents_missed_1"] == "1"
