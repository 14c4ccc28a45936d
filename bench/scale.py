"""Costs at scale: ``python -m bench scale`` (issue 25 item 6).

Generates AV1-format scenes with the project's generator (``proin synth``'s
:func:`~proin_pyg.data.synthetic.generate`, one ``train`` split, seed 0) once, for the largest
size; every size ``n`` is then a tree of links to its first ``n`` CSVs and to its map files
(``<root>/links-<n>``, outside the generation root, which stays as generation wrote it: scene
``i`` of a generation does not depend on how many are generated). Each size is processed with
``--workers`` workers, then reopened, each in a fresh interpreter. Printed per size:

- ``s/scene``: processing wall time / scenes;
- parent CPU/scene: ``resource.getrusage(RUSAGE_SELF)`` user + system of the processing process
  (all its threads: pool task and result handlers included; imports excluded, the city map parse
  the workers inherit included) / scenes, beside the workers' ``RUSAGE_CHILDREN``; and the
  marginal parent CPU per scene between consecutive sizes (the fixed costs cancel);
- the parent's ceiling: scenes/s one parent can take = 1 / marginal parent CPU per scene, and
  the workers that feeds (ceiling / the per-worker rate, workers' CPU per scene);
- open: a reopen of the processed split in a fresh interpreter (no scene is built: the listing,
  the names, one stat per input against ``inputs.json``, the skip ledger), s and s per 10k scenes;
- peak RSS of the processing parent, of a worker, and of the reopening process.

``--full [N]`` adds a reopen of a full-size split (N = 205,942, the AV1 train split): a tree of N
links cycling over the largest size's CSVs and processed scenes, with its ``inputs.json`` written
from theirs (a link's stamp is its target's), so that the open is the one of a processed full
split without processing it. ``--src DIR`` runs the children with another ``src`` (e.g. ``git
archive <commit> src | tar -x -C /tmp/before``, then ``--src /tmp/before/src``): before / after
side by side on one machine.

Usage: python -m bench scale [--sizes 1000,5000,25000] [--workers 2] [--root DIR] [--full [N]]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FULL = 205_942  #: scenes of the AV1 train split


def _cpu(usage: resource.struct_rusage) -> float:
    return usage.ru_utime + usage.ru_stime


def child(mode: str, root: str, workers: int) -> None:
    """In a fresh interpreter: process (``process``) or reopen (``open``) ``root``'s train split;
    prints one JSON line."""
    from proin_pyg.data import Argoverse1Dataset

    before = resource.getrusage(resource.RUSAGE_SELF)
    start = time.perf_counter()
    ds = Argoverse1Dataset(root, "train", num_workers=workers if mode == "process" else 0, log=False)
    wall = time.perf_counter() - start
    self_ = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = {"n": len(ds), "wall": wall, "parent_cpu": _cpu(self_) - _cpu(before),
           "children_cpu": _cpu(kids), "rss_mb": self_.ru_maxrss / 1024,
           "child_rss_mb": kids.ru_maxrss / 1024, "processed_dir": ds.processed_dir}
    if mode == "process":
        out["processed"] = ds.processing_stats.get("processed", 0)
    print(json.dumps(out))


def run_child(mode: str, root: Path, workers: int, src: str | None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (src or str(REPO / "src"), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", mode, str(root), str(workers)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=REPO, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def generated(root: Path, scenes: int, workers: int) -> Path:
    """``root/generated``: ``scenes`` AV1 scenes (one ``train`` split, seed 0), generated once."""
    from proin_pyg.data.synthetic import generate

    gen = root / "generated"
    marker = gen / "GENERATED.json"
    if marker.is_file():
        doc = json.loads(marker.read_text())
        if doc.get("complete") and doc.get("num_scenes") == scenes and doc.get("seed") == 0 \
                and doc.get("splits") == {"train": 1.0}:
            return gen
    start = time.perf_counter()
    print(f"generating {scenes} AV1 scenes in {gen} ({workers} workers) ...", file=sys.stderr, flush=True)
    generate("av1", gen, scenes, seed=0, splits={"train": 1.0}, workers=workers)
    print(f"  {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    return gen


def link_tree(gen: Path, dest: Path, count: int) -> Path:
    """``dest/train/data/<i>.csv`` -> the generated ``<i>.csv`` (i = 1..count), ``dest/map_files``
    -> the generated map files: a fresh tree (no processed folder)."""
    shutil.rmtree(dest, ignore_errors=True)
    data = dest / "train" / "data"
    data.mkdir(parents=True)
    os.symlink(gen / "map_files", dest / "map_files")
    source = gen / "train" / "data"
    for i in range(1, count + 1):
        os.symlink(source / f"{i}.csv", data / f"{i}.csv")
    return dest


def full_tree(gen: Path, processed: Path, dest: Path, count: int) -> Path:
    """A processed split of ``count`` scenes without processing: CSV links cycling over the
    generated ones, scene links to their processed files, ``inputs.json`` from theirs."""
    from proin_pyg.data.processing import ARGS_FILE, INPUTS_FILE
    from proin_pyg.files import atomic_write_bytes

    shutil.rmtree(dest, ignore_errors=True)
    data = dest / "train" / "data"
    data.mkdir(parents=True)
    os.symlink(gen / "map_files", dest / "map_files")
    out = dest / "processed" / processed.name
    out.mkdir(parents=True)
    shutil.copy(processed / ARGS_FILE, out / ARGS_FILE)
    records = json.loads((processed / INPUTS_FILE).read_text())["scenes"]
    sources = sorted(records, key=int)
    source_csv = gen / "train" / "data"
    scenes = {}
    for i in range(count):
        name, src = str(i + 1), sources[i % len(sources)]
        os.symlink(source_csv / f"{src}.csv", data / f"{name}.csv")
        os.symlink(processed / f"{src}.scene", out / f"{name}.scene")
        scenes[name] = records[src]
    atomic_write_bytes(out / INPUTS_FILE, json.dumps({"version": 1, "scenes": scenes},
                                                     separators=(",", ":")).encode())
    return dest


def measure(root: Path, sizes: list[int], workers: int, src: str | None, full: int | None,
            gen_workers: int) -> list[dict]:
    gen = generated(root, max(sizes), gen_workers)
    rows = []
    for n in sizes:
        tree = link_tree(gen, root / f"links-{n}", n)
        proc = run_child("process", tree, workers, src)
        assert proc["n"] == n == proc["processed"], proc
        opened = run_child("open", tree, 0, src)
        rows.append({"n": n, "proc": proc, "open": opened})
        print_row(rows, workers, file=sys.stderr)
        if n != max(sizes):
            shutil.rmtree(tree)
    if full:
        tree = full_tree(gen, Path(rows[-1]["proc"]["processed_dir"]), root / "links-full", full)
        opened = run_child("open", tree, 0, src)
        assert opened["n"] == full, opened
        rows.append({"n": full, "proc": None, "open": opened})
        shutil.rmtree(tree)
    return rows


HEAD = ("| scenes | s/scene (wall, {w} workers) | parent CPU/scene ms (marginal) | workers' CPU/scene ms "
        "| parent ceiling scenes/s (workers it feeds) | open s (per 10k) | peak RSS MB: parent, "
        "worker, open |")


def print_row(rows: list[dict], workers: int, file=sys.stdout) -> None:
    r = rows[-1]
    n, o = r["n"], r["open"]
    if r["proc"] is None:
        print(f"| {n} (links) | | | | | {o['wall']:.2f} ({o['wall'] / n * 1e4:.3f}) "
              f"| , , {o['rss_mb']:.0f} |", file=file, flush=True)
        return
    p = r["proc"]
    par = p["parent_cpu"] / n * 1e3
    prev = next((q for q in reversed(rows[:-1]) if q["proc"] is not None), None)
    marginal = ((p["parent_cpu"] - prev["proc"]["parent_cpu"]) / (n - prev["n"]) * 1e3) if prev else None
    kid = p["children_cpu"] / n * 1e3
    per_scene = marginal if marginal and marginal > 0 else par
    ceiling = 1e3 / per_scene
    feeds = ceiling / (1e3 / kid)
    marg = f" ({marginal:.3f})" if marginal is not None else ""
    print(f"| {n} | {p['wall'] / n:.4f} | {par:.3f}{marg} | {kid:.1f} | {ceiling:.0f} ({feeds:.0f}) "
          f"| {o['wall']:.2f} ({o['wall'] / n * 1e4:.3f}) | {p['rss_mb']:.0f}, {p['child_rss_mb']:.0f}, "
          f"{o['rss_mb']:.0f} |", file=file, flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench scale", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1000,5000,25000", help="scene counts, comma-separated")
    parser.add_argument("--workers", type=int, default=2, help="processing workers")
    parser.add_argument("--gen-workers", type=int, default=2, help="generation workers")
    parser.add_argument("--root", type=Path, default=None,
                        help="where the generated scenes and the link trees go (kept: a rerun "
                             "reuses the generation); default a temporary folder")
    parser.add_argument("--full", type=int, nargs="?", const=FULL, default=None,
                        help=f"also reopen a full-size split of links (default {FULL} scenes)")
    parser.add_argument("--src", default=None, help="the src folder the children import")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        mode, root, workers = args.child
        child(mode, root, int(workers))
        return
    sizes = sorted(int(s) for s in args.sizes.split(","))
    print(HEAD.format(w=args.workers), file=sys.stderr)
    if args.root is not None:
        args.root.mkdir(parents=True, exist_ok=True)
        rows = measure(args.root, sizes, args.workers, args.src, args.full, args.gen_workers)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            rows = measure(Path(tmp), sizes, args.workers, args.src, args.full, args.gen_workers)
    print(f"\nsrc: {args.src or REPO / 'src'}; {os.cpu_count()} CPUs")
    print(HEAD.format(w=args.workers))
    print("|---|---|---|---|---|---|---|")
    for i in range(len(rows)):
        print_row(rows[: i + 1], args.workers)


if __name__ == "__main__":
    main()
