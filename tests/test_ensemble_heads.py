"""bench/ensemble_heads.py: every hydra head alone, their k-means ensemble and the oracle."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch_geometric.loader import DataLoader

from graphs import random_scene
from proin_pyg import ensemble_report as heads
from proin_pyg.metrics import displacement_errors
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

REPO = Path(__file__).resolve().parents[1]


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


def _rows(heads_fde: list[float], endpoint: float, trajectory: float) -> dict[str, dict[str, float]]:
    """One checkpoint's rows with every metric set to the row's minFDE (enough to check the arithmetic)."""
    rows = {f"head {h}": fde for h, fde in enumerate(heads_fde)}
    rows |= {"k-means (endpoint)": endpoint, "k-means (trajectory)": trajectory, "oracle over 12": 1.0}
    return {row: {key: value for key in heads.KEYS} for row, value in rows.items()}


@pytest.mark.slow
def test_summary_over_checkpoints_pairs_the_clusterings() -> None:
    per_ckpt = [_rows([3.0, 2.0], 2.9, 2.8), _rows([2.6, 2.8], 2.7, 2.5), _rows([2.2, 2.4], 2.4, 2.25)]
    text = heads.format_summary(per_ckpt)
    lines = text.splitlines()
    # best head per checkpoint: 2.0, 2.6, 2.2 -> mean 2.267, sample std 0.306
    best = next(x for x in lines if x.startswith("| best head |"))
    assert best.split(" | ")[1] == "2.267 ± 0.306"
    mean_heads = next(x for x in lines if x.startswith("| mean of the heads |"))
    assert mean_heads.split(" | ")[1] == "2.500 ± 0.200"  # 2.5, 2.7, 2.3
    # trajectory - endpoint: -0.1, -0.2, -0.15 -> mean -0.15, std 0.05, t(2) half 4.303 * 0.05 / sqrt 3 = 0.124
    paired = next(x for x in lines if x.startswith("| minFDE | 3 |"))
    assert "-0.150 ± 0.050 | [-0.274, -0.026] | ≥ 0.163 | better" in paired
    assert paired.endswith("-0.100, -0.200, -0.150 |")
    # the same rows with one checkpoint's clusterings swapped: the interval holds 0
    per_ckpt[2] = _rows([2.2, 2.4], 2.25, 2.4)
    swapped = next(x for x in heads.format_summary(per_ckpt).splitlines() if x.startswith("| minFDE | 3 |"))
    assert "| undetermined at this power |" in swapped


def test_json_is_written_whole(tmp_path: Path) -> None:
    out = tmp_path / "heads.json"
    payload = {"a.ckpt": _rows([2.0], 2.1, 2.2)}
    heads._write_json(out, payload)
    import json

    assert json.loads(out.read_text()) == payload
    assert [p.name for p in tmp_path.iterdir()] == ["heads.json"]
