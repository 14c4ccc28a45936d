"""Data pipeline benchmark on the real Argoverse samples (../shared/data).

Prints one table: for AV1 (the 17 sequences of forecasting_sample + train, with the map files
there) and AV2 (the 22 train + val scenarios), processing rate per process with 1 and 2 worker
processes, peak RSS per worker, bytes per processed scene, and the processed-scene loading rate
through the DataLoader of ScenarioDataModule (load + InteractionGraph + collate_scenes, batch 32,
in-process = one worker). The scene sets are repeated (``--repeat``) for stable timings.

Processing columns: ``e2e`` = scenes / wall / workers (pool start and map parsing included);
``steady`` = 1 / median per-scene time (build + save, once the map is cached); with 1 worker the
fastest of 3 fresh runs (all three are printed), with 2 workers one run. Loading: the best and the
median of ``--epochs`` passes, scenes/s.

Usage: python bench/data.py [--repeat 20] [--data ../shared/data]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def make_av1_root(data: Path, dest: Path, repeat: int) -> Path:
    """``dest/train/data/*.csv``: the 17 real sequences ``repeat`` times (symlinks)."""
    out = dest / "train" / "data"
    out.mkdir(parents=True)
    src = data / "argoverse1"
    files = sorted(src.glob("forecasting_sample/data/*.csv")) + sorted(src.glob("train/data/*.csv"))
    for r in range(repeat):
        for i, f in enumerate(files):
            os.symlink(f, out / f"{r * 1000 + i + 1}.csv")
    return dest


def make_av2_root(data: Path, dest: Path, repeat: int) -> Path:
    """``dest/train/<id>/``: the 22 real train + val scenarios ``repeat`` times, each copy under
    its own scenario id (the last three characters of the id replaced by the copy number; the
    parquet rewritten with that id, the map JSON a symlink), as the official layout requires."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from proin_pyg.files import atomic_write_with

    out = dest / "train"
    out.mkdir(parents=True)
    folders = sorted((data / "argoverse2" / "train").iterdir()) + \
        sorted((data / "argoverse2" / "val").iterdir())
    for f in folders:
        table = pq.read_table(f / f"scenario_{f.name}.parquet")
        column = table.schema.get_field_index("scenario_id")
        (map_json,) = f.glob("log_map_archive_*.json")
        for r in range(repeat):
            sid = f"{f.name[:-3]}{r:03d}"
            folder = out / sid
            folder.mkdir()
            ids = pa.array([sid] * table.num_rows, type=table.schema.field(column).type)
            copy = table.set_column(column, "scenario_id", ids)
            atomic_write_with(folder / f"scenario_{sid}.parquet",
                              lambda tmp, copy=copy: pq.write_table(copy, tmp))
            os.symlink(map_json, folder / map_json.name)
    return dest


def child_process(kind: str, root: str, workers: int, map_dir: str | None) -> None:
    """Run in a fresh interpreter: process the root, print stats as JSON."""
    from proin_pyg.data import Argoverse1Dataset, Argoverse2Dataset

    start = time.perf_counter()
    if kind == "av1":
        ds = Argoverse1Dataset(root, "train", map_dir=map_dir, num_workers=workers, log=False)
    else:
        ds = Argoverse2Dataset(root, "train", num_workers=workers, log=False)
    wall = time.perf_counter() - start
    stats = ds.processing_stats
    rss_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if workers == 0:
        rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    sizes = [os.path.getsize(p) for p in ds.processed_paths]
    print(json.dumps({"n": stats["processed"], "wall": wall, "median": statistics.median(stats["task_s"]),
                      "rss_mb": rss_kb / 1024, "bytes_mean": sum(sizes) / len(sizes),
                      "bytes_max": max(sizes), "processed_dir": ds.processed_dir}))


def run_processing(kind: str, root: Path, workers: int, map_dir: Path | None) -> dict:
    processed = root / "processed"
    shutil.rmtree(processed, ignore_errors=True)
    cmd = [sys.executable, __file__, "--child", kind, str(root), str(workers), str(map_dir or "")]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def loading_rate(kind: str, root: Path, map_dir: Path | None, epochs: int) -> tuple[float, float]:
    """(best, median) over ``epochs`` passes of the scenes/s of DataLoader iteration with
    InteractionGraph and collate_scenes (as ScenarioDataModule), batch 32, 0 workers.

    The best pass is the rate the code allows (timeit's rule: interference from other work on the
    machine only ever slows a pass down); the median shows the spread."""
    import torch
    from torch.utils.data import DataLoader

    from proin_pyg.data import Argoverse1Dataset, Argoverse2Dataset, InteractionGraph, collate_scenes

    torch.set_num_threads(1)  # as in a DataLoader worker
    if kind == "av1":
        ds = Argoverse1Dataset(root, "train", map_dir=map_dir, transform=InteractionGraph(), log=False)
    else:
        ds = Argoverse2Dataset(root, "train", transform=InteractionGraph(), log=False)
    loader = DataLoader(ds, batch_size=32, shuffle=True, num_workers=0, collate_fn=collate_scenes)
    for _ in loader:  # warm-up (page cache, allocator)
        pass
    rates = []
    for _ in range(epochs):
        n, start = 0, time.perf_counter()
        for batch in loader:
            n += batch.num_graphs
        rates.append(n / (time.perf_counter() - start))
    return max(rates), statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--repeat", type=int, default=20, help="copies of each scene set")
    parser.add_argument("--epochs", type=int, default=5, help="loading passes over the set")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        kind, root, workers, map_dir = args.child
        child_process(kind, root, int(workers), map_dir or None)
        return
    print_table(collect(args.data, args.repeat, args.epochs))


def collect(data: Path, repeat: int, epochs: int, passes: int = 3) -> list[dict]:
    """One row per dataset (av1, av2) with processing, memory, size and loading figures."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("av1", "av2"):
            make = make_av1_root if kind == "av1" else make_av2_root
            root = make(data, Path(tmp) / kind, repeat)
            map_dir = data / "argoverse1" / "map_files" if kind == "av1" else None
            row: dict = {"dataset": kind}
            for workers in (1, 2):
                # 1 worker: the fastest of ``passes`` fresh runs (as for loading, other work on the
                # machine only ever slows a run down); 2 workers: one run
                runs = [run_processing(kind, root, workers, map_dir) for _ in range(passes if workers == 1 else 1)]
                stats = min(runs, key=lambda st: st["wall"])
                row[f"e2e{workers}"] = stats["n"] / stats["wall"] / workers
                row[f"e2e{workers}_all"] = [st["n"] / st["wall"] / workers for st in runs]
                row[f"steady{workers}"] = 1.0 / stats["median"]
                row[f"rss{workers}"] = max(st["rss_mb"] for st in runs)
                row.update(n=stats["n"], bytes_mean=stats["bytes_mean"], bytes_max=stats["bytes_max"])
            row["load_best"], row["load_median"] = loading_rate(kind, root, map_dir, epochs)
            rows.append(row)
    return rows


def print_table(rows: list[dict]) -> None:
    head = ("data  scenes | proc/s per process: 1 worker e2e/steady | 2 workers e2e/steady | "
            "peak RSS/worker MB (1w, 2w) | bytes/scene mean (max) | load scenes/s/worker best (median)")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['dataset']:4s} {r['n']:7d} | {r['e2e1']:8.1f} / {r['steady1']:7.1f}"
              f"{'':17s}| {r['e2e2']:7.1f} / {r['steady2']:7.1f}{'':6s}| "
              f"{r['rss1']:8.0f}, {r['rss2']:6.0f}{'':13s}| {r['bytes_mean']:9.0f} ({r['bytes_max']:6d})"
              f"{'':7s}| {r['load_best']:7.0f} ({r['load_median']:5.0f})")
    for r in rows:
        print(f"{r['dataset']}: 1-worker e2e of each run: {', '.join(f'{x:.1f}' for x in r['e2e1_all'])}")
    print("reference: LaneGCN 11.5 scenes/s, QCNet (AV2) 27.2 scenes/s processing; "
          "targets >= 115 (AV1) / >= 136 (AV2) per process, loading >= 1000 per worker")


if __name__ == "__main__":
    main()
