"""Benchmark the ProIn network on CPU: training throughput, inference latency, parameter count.

    python bench/model.py [--threads 2] [--iters 5] [--real]

Scenes come from tests/graphs.random_scene sized like real scenes (AV1: 17 agents, 1,100 lane
nodes; AV2: 40 agents, 500 lane nodes), or from the data package with ``--real`` (optional).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch_geometric.data import Batch, HeteroData
from torch_geometric.loader import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from graphs import random_scene  # noqa: E402

from proin_pyg.nn import ProIn  # noqa: E402

PRESETS: dict[str, tuple[dict, dict]] = {
    # name: (ProIn kwargs, random_scene kwargs)
    "AV1 full": (dict(hist_steps=20, future_steps=30, lane_attr_dim=4, dilations=[1, 2, 4]),
                 dict(num_agents=17, num_lanes=1100, hist=20, fut=30, lane_attr_dim=4,
                      dilations=(1, 2, 4))),
    "AV2 full": (dict(hist_steps=50, future_steps=60, lane_attr_dim=34, dilations=[1, 2, 4, 8],
                      num_agent_types=10, m2a_layers=2),
                 dict(num_agents=40, num_lanes=500, hist=50, fut=60, lane_attr_dim=34,
                      dilations=(1, 2, 4, 8), num_agent_types=10)),
    "AV1 one-stage": (dict(hist_steps=20, future_steps=30, lane_attr_dim=4, dilations=[1, 2, 4],
                           use_m2a_s=False, use_m2a_m=False),
                      dict(num_agents=17, num_lanes=1100, hist=20, fut=30, lane_attr_dim=4,
                           dilations=(1, 2, 4))),
}


def scenes(kw: dict, count: int, real: bool) -> list[HeteroData]:
    if real:
        raise SystemExit("--real: the data package does not provide datasets yet")
    sizes = [(max(1, kw["num_agents"] + d), max(10, kw["num_lanes"] + 10 * d))
             for d in (-4, -2, 0, 2, 4)]  # a little size variation around the typical scene
    out = []
    for s in range(count):
        a, lanes = sizes[s % len(sizes)]
        out.append(random_scene(**{**kw, "num_agents": a, "num_lanes": lanes, "seed": s}))
    return out


def bench_train(model: ProIn, batch: HeteroData, iters: int) -> float:
    """Scenes per second of forward + backward + Adam step."""
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    model.train()
    times = []
    for it in range(iters + 1):
        t0 = time.perf_counter()
        out = model(batch)
        valid = batch["agent"].y_valid[None, :, None, :, None]
        loss = ((out.traj - batch["agent"].y[None, :, None]).abs() * valid).mean() + out.logits.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it:  # first iteration is warm-up
            times.append(time.perf_counter() - t0)
    return batch.num_graphs / statistics.median(times)


@torch.no_grad()
def bench_infer(model: ProIn, data: list[HeteroData], batch: HeteroData, iters: int
                ) -> tuple[float, float, float]:
    """(batch-1 p50 ms, batch-1 p90 ms, batch-32 median ms)."""
    model.eval()
    single = []
    for i in range(max(iters * 4, 20) + 2):
        t0 = time.perf_counter()
        model(data[i % len(data)])
        if i >= 2:
            single.append((time.perf_counter() - t0) * 1e3)
    q = statistics.quantiles(single, n=10)
    full = []
    for i in range(iters + 1):
        t0 = time.perf_counter()
        model(batch)
        if i:
            full.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(single), q[8], statistics.median(full)


def edge_summary(batch: HeteroData) -> str:
    n = batch.num_graphs
    e = {k[1] if k[0] == "lane" and k[2] == "lane" else f"{k[0][0]}2{k[2][0]}": v.size(1)
         for k, v in batch.edge_index_dict.items()}
    return (f"per scene: {batch['agent'].num_nodes / n:.0f} agents, {batch['lane'].num_nodes / n:.0f} "
            f"lanes, l2a {e.get('l2a', 0) / n:.0f}, a2a {e.get('a2a', 0) / n:.0f}, "
            f"a2l {e.get('a2l', 0) / n:.0f}, l2m {e.get('l2m', 0) / n:.0f} edges")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--only", default=None, help="run one preset (substring match)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for name, (model_kw, scene_kw) in PRESETS.items():
        if args.only and args.only not in name:
            continue
        torch.manual_seed(0)
        model = ProIn(**model_kw)
        data = scenes(scene_kw, args.batch, args.real)
        batch = next(iter(DataLoader(data, batch_size=args.batch)))
        print(f"{name}: {edge_summary(batch)}", flush=True)
        train = bench_train(model, batch, args.iters)
        p50, p90, b32 = bench_infer(model, data, batch, args.iters)
        params = sum(p.numel() for p in model.parameters())
        rows.append((name, train, p50, p90, b32, params))
    print(f"\ntorch {torch.__version__}, {args.threads} threads, batch {args.batch}")
    print(f"| preset | train scenes/s | b1 p50 ms | b1 p90 ms | b{args.batch} ms | params |")
    print("|---|---|---|---|---|---|")
    for name, train, p50, p90, b32, params in rows:
        print(f"| {name} | {train:.1f} | {p50:.1f} | {p90:.1f} | {b32:.0f} | {params / 1e6:.2f} M |")


if __name__ == "__main__":
    main()
