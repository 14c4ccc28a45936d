"""bench/ensemble_heads.py: every hydra head alone, their k-means ensemble and the oracle."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch
from torch_geometric.loader import DataLoader

from graphs import random_scene
from proin_pyg.metrics import displacement_errors
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_ensemble_heads", REPO / "bench" / "ensemble_heads.py")
heads = sys.modules.setdefault("bench_ensemble_heads", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(heads)


def _min_fde(traj: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Plain min over all forecasts of the final-position error: [B, M, F, 2], [B, F, 2] -> [B]."""
    return displacement_errors(traj, y)[1].min(dim=1).values


def test_heads_ensemble_and_oracle_match_direct_computation() -> None:
    torch.manual_seed(0)
    net = ProIn(hist_steps=20, future_steps=30, num_modes=6, hidden=16, lane_attr_dim=4, num_heads=2)
    module = ProInModule(net).eval()
    scenes = [random_scene(5, 40, seed=s) for s in range(6)]
    loader = DataLoader(scenes, batch_size=3)
    results = heads.evaluate(module, loader)

    per_head: dict[int, list[torch.Tensor]] = {0: [], 1: []}
    oracle, ensemble = [], []
    with torch.no_grad():
        for batch in loader:
            out = net(batch)
            focal, agent = batch["agent"].is_focal, batch["agent"]
            valid = agent.y_valid[focal].all(dim=1)
            y = agent.y[focal][valid]
            for h in (0, 1):
                per_head[h].append(_min_fde(out.traj[h][focal][valid], y))
            both = torch.cat([out.traj[0], out.traj[1]], dim=1)  # [N, 12, F, 2]
            oracle.append(_min_fde(both[focal][valid], y))
            traj, _ = module.predict_modes(batch)  # what `test` scores
            ensemble.append(_min_fde(traj[focal][valid], y))
    assert sum(len(v) for v in per_head[0]) > 0
    for h in (0, 1):
        assert results[f"head {h}"]["minFDE"] == pytest.approx(float(torch.cat(per_head[h]).mean()), rel=1e-5)
    assert results["oracle over 12"]["minFDE"] == pytest.approx(float(torch.cat(oracle).mean()), rel=1e-5)
    assert results["k-means (endpoint)"]["minFDE"] == pytest.approx(float(torch.cat(ensemble).mean()), rel=1e-5)
    assert results["oracle over 12"]["minFDE"] <= min(results[r]["minFDE"] for r in results) + 1e-6

    text = heads.format_rows(results)
    mean = (results["head 0"]["minFDE"] + results["head 1"]["minFDE"]) / 2
    row = next(line for line in text.splitlines() if line.startswith("| mean of the heads |"))
    assert row.split(" | ")[2] == f"{mean:.3f}"


def test_module_clusters_the_features_it_is_configured_with() -> None:
    from proin_pyg.ensemble import kmeans_ensemble

    torch.manual_seed(1)
    net = ProIn(hist_steps=20, future_steps=30, num_modes=6, hidden=16, lane_attr_dim=4, num_heads=3).eval()
    batch = next(iter(DataLoader([random_scene(5, 40, seed=s) for s in range(2)], batch_size=2)))
    with torch.no_grad():
        out = net(batch)
    flat_t = out.traj.permute(1, 0, 2, 3, 4).flatten(1, 2)  # [N, 18, F, 2], head-major per agent
    flat_p = out.prob.permute(1, 0, 2).flatten(1)
    for features in ("endpoint", "trajectory"):
        traj, prob = ProInModule(net, ensemble_features=features).eval().predict_modes(batch)
        want_t, want_p = kmeans_ensemble(flat_t, flat_p, 6, features=features)
        torch.testing.assert_close(traj, want_t)
        torch.testing.assert_close(prob, want_p)
    with pytest.raises(ValueError, match="ensemble_features"):
        ProInModule(net, ensemble_features="states")
