"""Peak memory per training step: fixed batch size vs a token budget (issue 23 item 8).

    python bench/batch_memory.py [--root data/bench/argoverse1-3k] [--map-dir DIR] [--scenes 256]
                                 [--batch 32] [--steps 12] [--hidden 64] [--max-nodes N]

The first ``--scenes`` CSVs of ``ROOT/train`` are processed once (into ``--processed-root``, a
temporary folder by default: nothing is written under the data root). Then two arms, each in a
fresh process, train the AV1 network (forward + backward + Adam, CPU, ``ScenarioDataModule`` train
loader with its augmentation) for ``--steps`` steps:

- ``fixed``: ``batch_size`` scenes per batch;
- ``budget``: ``data.init_args.max_nodes`` (default: the mean node count of a fixed batch, so both
  arms train on about as many nodes per step) with at most ``batch_size`` scenes.

Before each step the process's peak resident set is reset (``/proc/self/clear_refs``, Linux), so
the peak read after it (``VmHWM``) is that step's own. It prints, per arm, the scenes and nodes per
batch and the peak RSS per step (median, max), in MB.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
ARMS = ("fixed", "budget")


def step_peak_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status (Linux only)")


def reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS


def data_module(args: argparse.Namespace, max_nodes: int | None):  # noqa: ANN201
    from proin_pyg.data import ScenarioDataModule

    return ScenarioDataModule(dataset_class="av1", root=args.root, map_dir=args.map_dir,
                              batch_size=args.batch, num_workers=0, train_subset=args.scenes,
                              val_split=None, test_split=None, processed_root=args.processed_root,
                              max_nodes=max_nodes)


def child(args: argparse.Namespace) -> dict:
    import torch

    sys.path.insert(0, str(HERE))
    from model import AV1_NET, train_step
    from proin_pyg.nn import ProIn

    torch.manual_seed(0)
    dm = data_module(args, args.max_nodes if args.child == "budget" else None)
    dm.setup("fit")
    model = ProIn(**{**AV1_NET, "hidden": args.hidden})
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    peaks, scenes, nodes = [], [], []
    for i, batch in enumerate(dm.train_dataloader()):
        if i == args.steps:
            break
        reset_peak()
        train_step(model, opt, batch)
        peaks.append(step_peak_mb())
        scenes.append(batch.num_graphs)
        nodes.append(batch["lane"].num_nodes + 7 * batch["agent"].num_nodes)
    return {"peaks": peaks, "scenes": scenes, "nodes": nodes}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(REPO / "data" / "bench" / "argoverse1-3k"))
    ap.add_argument("--map-dir", default=str(REPO.parent / "shared" / "data" / "argoverse1" / "map_files"))
    ap.add_argument("--processed-root", default=None)
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--max-nodes", type=int, default=None)
    ap.add_argument("--child", choices=ARMS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return 0
    with tempfile.TemporaryDirectory(prefix="proin-batch-memory-") as tmp:
        args.processed_root = args.processed_root or tmp
        dm = data_module(args, None)
        dm.setup("fit")  # processed once, here
        sizes = dm.dataset("train").sizes()
        per_scene = sizes[:, 1] + 7 * sizes[:, 0]  # lane nodes + agents with their 6 mode nodes
        args.max_nodes = args.max_nodes or int(per_scene.mean() * args.batch)
        print(f"{len(sizes)} AV1 scenes of {args.root}/train (nodes per scene: mean "
              f"{per_scene.mean():.0f}, max {per_scene.max()}), hidden {args.hidden}, "
              f"{args.steps} steps per arm, batch_size {args.batch}, budget max_nodes "
              f"{args.max_nodes}\n")
        print("| arm | scenes per batch (min-max) | nodes per batch (max) | peak RSS per step MB: median | max |")
        print("|---|---|---|---|---|")
        for arm in ARMS:
            cmd = [sys.executable, __file__, "--child", arm, "--root", args.root, "--map-dir",
                   args.map_dir, "--processed-root", args.processed_root, "--scenes", str(args.scenes),
                   "--batch", str(args.batch), "--steps", str(args.steps), "--hidden", str(args.hidden),
                   "--max-nodes", str(args.max_nodes)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            r = json.loads(out.splitlines()[-1])
            label = f"fixed batch_size {args.batch}" if arm == "fixed" else f"budget max_nodes {args.max_nodes}"
            print(f"| {label} | {min(r['scenes'])}-{max(r['scenes'])} | {max(r['nodes'])} | "
                  f"{statistics.median(r['peaks']):.0f} | {max(r['peaks']):.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
