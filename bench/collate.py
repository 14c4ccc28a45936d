"""Batching benchmark: ``collate_scenes`` against PyG's ``Batch.from_data_list`` on the same scenes.

The 17 real AV1 sequences (forecasting_sample + train, with the map files of ../shared/data) are
processed once into a temporary root and loaded with ``InteractionGraph`` (as the data module
loads them), then cycled to batches of ``--batch`` scenes. Both collations run on the same batch,
alternating call by call in one process on one thread, ``--calls`` times each; printed: the fastest
and the median call of each, in ms, and the ratio of the fastest calls (the rate the code allows:
interference from other work only ever slows a call down).

Usage: python bench/collate.py [--batch 32] [--calls 50] [--data ../shared/data]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO / "bench"))


def scenes(data: Path, root: Path) -> list:
    """The real AV1 sequences as the data module loads them (processed, InteractionGraph)."""
    from data import make_av1_root
    from proin_pyg.data import Argoverse1Dataset, InteractionGraph

    make_av1_root(data, root, 1)
    ds = Argoverse1Dataset(root, "train", map_dir=data / "argoverse1" / "map_files",
                           transform=InteractionGraph(), log=False)
    return [ds[i] for i in range(len(ds))]


def time_calls(batch: list, calls: int) -> dict[str, list[float]]:
    """Seconds per call of each collation, alternating call by call."""
    from torch_geometric.data import Batch

    from proin_pyg.data import collate_scenes

    ways = {"collate_scenes": collate_scenes, "Batch.from_data_list": Batch.from_data_list}
    for f in ways.values():  # warm-up
        f(batch)
    times: dict[str, list[float]] = {k: [] for k in ways}
    for _ in range(calls):
        for name, f in ways.items():
            start = time.perf_counter()
            f(batch)
            times[name].append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--batch", type=int, default=32, help="scenes per batch")
    parser.add_argument("--calls", type=int, default=50, help="calls of each collation")
    parser.add_argument("--data", type=Path, default=Path(os.environ.get(
        "PROIN_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)  # as in a DataLoader worker
    with tempfile.TemporaryDirectory() as tmp:
        graphs = scenes(args.data, Path(tmp) / "av1")
    batch = [graphs[i % len(graphs)] for i in range(args.batch)]
    times = time_calls(batch, args.calls)
    print(f"AV1, {args.batch} scenes per batch ({len(graphs)} real sequences cycled), {args.calls} calls each")
    print("| collation | fastest ms | median ms |")
    print("|---|---|---|")
    for name, t in times.items():
        print(f"| {name} | {1e3 * min(t):.2f} | {1e3 * statistics.median(t):.2f} |")
    ratio = min(times["Batch.from_data_list"]) / min(times["collate_scenes"])
    print(f"collate_scenes: {ratio:.1f}x faster (fastest calls)")


if __name__ == "__main__":
    main()
