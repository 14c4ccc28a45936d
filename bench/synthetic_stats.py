"""Statistics of generated scenarios beside the real Argoverse samples, as one table.

Usage: ``python bench/synthetic_stats.py [--scenes 200] [--seed 0]``. The real samples are read
from ``$PROIN_SHARED_DATA`` (default ``<repo>/../shared/data``). Everything is read through the
project readers (``proin_pyg.data.av1`` / ``av2``), generated data included. Also prints the
generation speed (scenes per second, CPU time of this single process).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from proin_pyg.data.av1 import load_city_map, read_av1_csv
from proin_pyg.data.av2 import read_av2_map, read_av2_scenario
from proin_pyg.data.synthetic import generate
from proin_pyg.data.types import LaneMap, Tracks

REPO = Path(__file__).resolve().parents[1]
DT = 0.1


def shared_data() -> Path:
    """Folder of the real samples (``PROIN_SHARED_DATA`` or ``<repo>/../shared/data``)."""
    return Path(os.environ.get("PROIN_SHARED_DATA", REPO.parent / "shared" / "data"))


def lanes_within(lanes: LaneMap, centre: np.ndarray, radius: float = 100.0) -> tuple[int, int]:
    """(lanes with a centerline point, centerline segments with a midpoint) within ``radius`` m."""
    pts = lanes.points
    d = np.linalg.norm(pts - centre, axis=1) <= radius
    row = np.repeat(np.arange(lanes.num_lanes), np.diff(lanes.offsets))
    mid = np.linalg.norm(0.5 * (pts[1:] + pts[:-1]) - centre, axis=1) <= radius
    same = row[1:] == row[:-1]
    return int(np.unique(row[d]).size), int(np.sum(mid & same))


def track_stats(tr: Tracks) -> dict[str, list[float]]:
    """Per-step speeds, per-track stationary flags and the focal turn flag of one scenario."""
    speeds, stationary = [], []
    for p, v in zip(tr.positions, tr.valid):
        ok = v[1:] & v[:-1]
        speeds += list(np.linalg.norm(np.diff(p, axis=0), axis=1)[ok] / DT)
        q = p[v]
        stationary.append(float(np.max(np.linalg.norm(q - q[0], axis=1)) < 1.0))
    f = tr.positions[tr.focal_index][tr.valid[tr.focal_index]]
    h0, h1 = f[5] - f[0], f[-1] - f[-6]
    turn = np.angle(np.exp(1j * (np.arctan2(h1[1], h1[0]) - np.arctan2(h0[1], h0[0]))))
    return {"speed": speeds, "stationary": stationary, "turn": [float(abs(turn) > np.radians(30))],
            "agents": [float(len(tr.track_ids))]}


def summarise(rows: Iterable[tuple[Tracks, tuple[int, int]]]) -> dict[str, float]:
    """Aggregate per-scene statistics into the table row of one data set."""
    keys = ("speed", "stationary", "turn", "agents", "lanes", "segs")
    acc: dict[str, list[float]] = {k: [] for k in keys}
    for tr, (lanes, segs) in rows:
        for k, v in track_stats(tr).items():
            acc[k] += v
        acc["lanes"].append(lanes)
        acc["segs"].append(segs)
    sp = np.array(acc["speed"])
    return {
        "scenes": len(acc["agents"]), "agents": np.mean(acc["agents"]), "lanes100": np.mean(acc["lanes"]),
        "segs100": np.mean(acc["segs"]), "v_mean": sp.mean(), "v_p50": np.percentile(sp, 50),
        "v_p90": np.percentile(sp, 90), "turn": np.mean(acc["turn"]),
        "stationary": np.mean(acc["stationary"]),
    }


def av1_rows(csvs: list[Path], map_dir: Path) -> Iterable[tuple[Tracks, tuple[int, int]]]:
    """(tracks, lane counts) of AV1 CSVs, read with the project reader."""
    for f in csvs:
        tr = read_av1_csv(f)
        city = load_city_map(map_dir, tr.city)
        yield tr, lanes_within(city.lanes, tr.positions[tr.focal_index, tr.num_hist - 1])


def av2_rows(folders: list[Path]) -> Iterable[tuple[Tracks, tuple[int, int]]]:
    """(tracks, lane counts) of AV2 scenario folders, read with the project readers."""
    for d in folders:
        tr = read_av2_scenario(next(d.glob("scenario_*.parquet")))
        lanes, _ = read_av2_map(next(d.glob("log_map_archive_*.json")))
        yield tr, lanes_within(lanes, tr.positions[tr.focal_index, tr.num_hist - 1])


def timed_generate(fmt: str, out: Path, scenes: int, seed: int) -> float:
    """Generate ``scenes`` train scenes; returns scenes per CPU-second (one process)."""
    generate(fmt, out, 1, seed, splits={"train": 1.0})  # warm the city cache, outside the timing
    t = time.process_time()
    generate(fmt, out, scenes, seed, splits={"train": 1.0})
    return scenes / (time.process_time() - t)


def main(argv: list[str] | None = None) -> None:
    """Generate, read everything back and print the table and the generation speed."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    data = shared_data()
    table: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        rate1 = timed_generate("av1", Path(tmp) / "av1", args.scenes, args.seed)
        rate2 = timed_generate("av2", Path(tmp) / "av2", args.scenes, args.seed)
        syn1 = sorted((Path(tmp) / "av1" / "train" / "data").glob("*.csv"))
        table["AV1 synthetic"] = summarise(av1_rows(syn1, Path(tmp) / "av1" / "map_files"))
        syn2 = sorted(p for p in (Path(tmp) / "av2" / "train").iterdir() if p.is_dir())
        table["AV2 synthetic"] = summarise(av2_rows(syn2))
    real1 = sorted((data / "argoverse1").glob("*/data/*.csv"))
    if real1:
        table["AV1 real"] = summarise(av1_rows(real1, data / "argoverse1" / "map_files"))
    real2 = sorted(p for p in (data / "argoverse2").glob("*/*") if p.is_dir())
    real2 = [p for p in real2 if p.parent.name != "test"]
    if real2:
        table["AV2 real"] = summarise(av2_rows(real2))
    cols = ["scenes", "agents", "lanes100", "segs100", "v_mean", "v_p50", "v_p90", "turn", "stationary"]
    print(f"{'':14s}" + "".join(f"{c:>11s}" for c in cols))
    for name in ("AV1 real", "AV1 synthetic", "AV2 real", "AV2 synthetic"):
        if name in table:
            print(f"{name:14s}" + "".join(f"{table[name][c]:11.2f}" for c in cols))
    print("columns: agents = tracks per scene; lanes100 / segs100 = lane segments / centerline segments "
          "within 100 m of the focal agent at T; v_* = per-step speed m/s over all tracks; turn = share of "
          "focal agents with heading change > 30 deg; stationary = share of tracks moving < 1 m overall")
    print(f"generation speed (1 process, CPU time): AV1 {rate1:.0f} scenes/s, AV2 {rate2:.0f} scenes/s")


if __name__ == "__main__":
    main()
