"""Memory of a forked loader worker while the trainer trains (``proin_pyg.memory.release_free_heap``).

    python bench/worker_memory.py [--steps 24] [--batch 16] [--hidden 64] [--warmup 3] [--rounds 1]

A DataLoader worker is a fork of the trainer: it shares the trainer's heap, freed activations
included. When the trainer writes those pages again (the next step's activations), the kernel
copies each one for the trainer and the worker is left holding the old copy, so a worker soon
owns a private copy of the trainer's whole heap. The data module's loaders trim the free heap at
worker start (``EpochWorkerInit``). Arms, each in a fresh process, one after the other (``--rounds``
times, alternating, for the speed column on a noisy machine):

- ``trim``: as the data module's loaders run (``EpochWorkerInit`` calls ``release_free_heap``);
- ``no trim``: the same with ``release_free_heap`` replaced by a no-op.

Each arm trains the AV1-size network (forward + backward + Adam, CPU) on random AV1-size scenes:
``--warmup`` steps in the trainer (the epochs before, which leave freed activations in its heap),
then ``--steps`` served by one worker (the next epoch's fresh worker). It prints the worker's
proportional and private resident memory after the last step, the trainer's peak resident set and
the training steps/s (median over the steps after the first). Memory is read from
``/proc/PID/smaps_rollup`` (Linux).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ARMS = ("trim", "no trim")
HERE = Path(__file__).resolve().parent


def smaps_mb(pid: int) -> dict[str, float]:
    """Pss and Private_Dirty (MB) of process ``pid``."""
    out = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("Pss", "Private_Dirty"):
            out[key] = int(rest.split()[0]) / 1024
    return out


def child(arm: str, steps: int, batch_size: int, hidden: int, warmup: int) -> dict[str, float]:
    import torch
    from torch.utils.data import DataLoader, Dataset

    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE.parent / "tests"))
    import proin_pyg.data.datamodule as datamodule
    from graphs import random_scene
    from model import AV1_NET, AV1_SCENE, peak_rss_mb, train_step
    from proin_pyg.data.collate import collate_scenes
    from proin_pyg.nn import ProIn

    from proin_pyg.memory import release_free_heap

    hooks = () if arm == "no trim" else (release_free_heap,)  # as the command line hands it in

    class Cycled(Dataset):
        def __init__(self, scenes: list, length: int) -> None:
            self.scenes, self.length = scenes, length

        def __len__(self) -> int:
            return self.length

        def __getitem__(self, i: int):  # noqa: ANN204 - a scene
            return self.scenes[i % len(self.scenes)]

    torch.manual_seed(0)
    scenes = [random_scene(**{**AV1_SCENE, "seed": s}) for s in range(2 * batch_size)]
    loader = DataLoader(Cycled(scenes, steps * batch_size), batch_size=batch_size, collate_fn=collate_scenes,
                        num_workers=1, worker_init_fn=datamodule.EpochWorkerInit(lambda: (0, 0), hooks))
    model = ProIn(**{**AV1_NET, "hidden": hidden})
    opt = torch.optim.Adam(model.parameters(), 1e-3)

    def step(batch) -> float:  # noqa: ANN001 - a collated batch
        t0 = time.perf_counter()
        train_step(model, opt, batch)
        return time.perf_counter() - t0

    first = collate_scenes(scenes[:batch_size])
    for _ in range(warmup):  # the epochs before: the trainer's heap holds freed activations when workers fork
        step(first)
    iterator = iter(loader)
    worker = iterator._workers[0].pid
    times = []
    for batch in iterator:
        times.append(step(batch))
        memory = smaps_mb(worker)  # read while the worker is alive (it exits after the last batch)
    return {"worker_pss": memory["Pss"], "worker_private": memory["Private_Dirty"],
            "trainer_peak_rss": peak_rss_mb(), "steps_per_s": 1.0 / statistics.median(times[1:])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--warmup", type=int, default=3, help="training steps before the loader's worker forks")
    ap.add_argument("--rounds", type=int, default=1, help="run the arms this many times, alternating")
    ap.add_argument("--child", choices=ARMS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.steps, args.batch, args.hidden, args.warmup)))
        return 0
    print(f"AV1-size scenes, batch {args.batch}, hidden {args.hidden}, {args.warmup} steps in the trainer, "
          f"then {args.steps} steps served by one worker\n")
    print("| arm | worker PSS MB | worker private MB | trainer peak RSS MB | steps/s |")
    print("|---|---|---|---|---|")
    for arm in [a for _ in range(args.rounds) for a in ARMS]:
        cmd = [sys.executable, __file__, "--child", arm, "--steps", str(args.steps), "--batch", str(args.batch),
               "--hidden", str(args.hidden), "--warmup", str(args.warmup)]
        r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
        print(f"| {arm} | {r['worker_pss']:.0f} | {r['worker_private']:.0f} | {r['trainer_peak_rss']:.0f} | "
              f"{r['steps_per_s']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
