"""Batch-1 latency per runtime, side by side, and where the time goes (issue 25, item 4).

    python -m bench --only latency [--iters 40] [--threads 1,2]
    python bench/latency.py [--iters 40] [--threads 1,2] [--no-compile] [--no-onnx] [--keep-freed-memory]

One real AV1 scene and one real AV2 scene ($PROIN_SHARED_DATA), hidden 128, batch 1, under
``torch.inference_mode``. Rows (one process, the same weights): torch eager with the reference
layers, the fused backend, ``torch.compile`` (inductor) of the reference model, onnxruntime on the
exported reference model (``proin_pyg.export``; always 1 intra-op thread, ``export.ORT_THREADS``).
The runtimes are called round-robin, one call each per iteration, so load drift hits all rows alike;
p50 / p90 over ``--iters`` iterations after 3 warm-up rounds, at each ``torch.set_num_threads``.

The profile: per-stage wall time (forward hooks on ProIn's stages) of the reference and fused eager
paths: CPU time of the calling thread at 1 torch thread (so other jobs on the machine count
little), median over the iterations.
"""
from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable

import torch
from torch import nn
from torch_geometric.data import HeteroData

sys.path.insert(0, str(Path(__file__).resolve().parent))
import model as model_bench  # noqa: E402

SHARED = Path(os.environ.get("PROIN_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
LANEGCN_MS = "50-54"  #: LaneGCN's batch-1 figure on such a machine (issue 7's constant)
PRESETS = {"AV1": model_bench.AV1_NET, "AV2": model_bench.AV2_NET}

#: profile rows: (label, module paths under ProIn whose forward time it sums)
STAGE_ROWS = (
    ("history encoder (LSTM)", ("agent_encoder",)),
    ("lane input MLPs", ("map_encoder.centre", "map_encoder.shape", "map_encoder.attr")),
    ("A2L fusion", ("map_encoder.fusion",)),
    ("lane convs (3 LaneConv)", ("map_encoder.convs",)),
    ("M2A_e", ("m2a_e",)),
    ("A2A", ("a2a",)),
    ("M2A_s", ("m2a_s",)),
    ("mode split (K branches)", ("decoders.0.branches",)),
    ("M2A_m", ("decoders.0.m2a_m",)),
    ("heads (trajectory + score)", ("decoders.0.traj", "decoders.0.score")),
)


def one_scene(preset: str) -> HeteroData:
    """The first real scene of the preset's sample set."""
    if preset == "AV1":
        return model_bench.real_av1_scenes(SHARED / "argoverse1", 1)[0]
    return model_bench.real_av2_scenes(SHARED / "argoverse2", 1)[0]


def runtimes(net: dict, scene: HeteroData, compile_: bool, onnx: bool, tmp: Path
             ) -> dict[str, Callable[[], object]]:
    """Name -> a zero-argument call of that runtime on ``scene`` (all share the same weights)."""
    torch.manual_seed(0)
    ref = model_bench.build(net, "reference").eval()
    fused = model_bench.build(net, "fused").eval()
    fused.load_state_dict(ref.state_dict())
    out: dict[str, Callable[[], object]] = {"eager reference": lambda: ref(scene),
                                            "eager fused": lambda: fused(scene)}
    if compile_:
        compiled = torch.compile(copy.deepcopy(ref), dynamic=False)
        out["torch.compile (reference)"] = lambda: compiled(scene)
    if onnx:
        try:
            from proin_pyg import export
        except ImportError:
            return out
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            print("onnxruntime not installed: no onnxruntime row (pip install -e '.[export]')")
            return out
        path = tmp / f"{id(scene)}.onnx"
        export.export_onnx(copy.deepcopy(ref), scene, path)
        sess = export.ort_session(path)
        names = {i.name for i in sess.get_inputs()}
        feeds = {k: v.numpy() for k, v in export.onnx_inputs(scene, ref.relations).items() if k in names}
        out["onnxruntime (reference, 1 thread)"] = lambda: sess.run(list(export.OUTPUTS), feeds)
    return out


def interleaved(calls: dict[str, Callable[[], object]], iters: int, warmup: int = 3
                ) -> dict[str, tuple[list[float], list[float]]]:
    """(wall ms, process CPU ms) of each call, round-robin: every iteration calls each runtime
    once. The CPU time counts every thread of this process (with 2 threads, their spinning too)."""
    times: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in calls}
    with torch.inference_mode():
        for it in range(iters + warmup):
            for name, call in calls.items():
                t0, c0 = time.perf_counter(), time.process_time()
                call()
                if it >= warmup:
                    times[name][0].append((time.perf_counter() - t0) * 1e3)
                    times[name][1].append((time.process_time() - c0) * 1e3)
    return times


def p50_p90(ms: list[float]) -> tuple[float, float]:
    return statistics.median(ms), statistics.quantiles(ms, n=10)[8]


class StageTimer:
    """Forward pre/post hooks on ProIn's stage modules: wall ms per :data:`STAGE_ROWS` row."""

    def __init__(self, net: nn.Module, clock: Callable[[], float] = time.thread_time) -> None:
        self.ms: dict[str, float] = defaultdict(float)
        self.clock = clock
        self.handles = []
        mods = dict(net.named_modules())
        for label, paths in STAGE_ROWS:
            for path in paths:
                if mods.get(path) is not None:
                    self._hook(mods[path], label)

    def _hook(self, mod: nn.Module, label: str) -> None:
        start: list[float] = []

        def pre(*_: object) -> None:
            start.append(self.clock())

        def post(*_: object) -> None:
            self.ms[label] += (self.clock() - start.pop()) * 1e3

        self.handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def profile(nets: dict[str, nn.Module], scene: HeteroData, iters: int) -> dict[str, dict[str, float]]:
    """Backend -> stage label -> median CPU ms of this thread (plus "total" and "rest": edge
    concat, glue, softmax). Run at 1 torch thread, CPU time is what the stage costs, whatever else
    the machine runs."""
    out = {}
    with torch.inference_mode():
        for name, net in nets.items():
            per: dict[str, list[float]] = defaultdict(list)
            timer = StageTimer(net)
            for it in range(iters + 2):
                timer.ms.clear()
                t0 = timer.clock()
                net(scene)
                total = (timer.clock() - t0) * 1e3
                if it >= 2:
                    for label, _ in STAGE_ROWS:
                        per[label].append(timer.ms.get(label, 0.0))
                    per["total"].append(total)
                    per["rest"].append(total - sum(timer.ms.values()))
            timer.remove()
            out[name] = {k: statistics.median(v) for k, v in per.items()}
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iters", type=int, default=40)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="glibc keeps freed blocks for reuse (proin_pyg.memory.keep_freed_memory): big "
                         "per-edge tensors are not page-faulted in again on every call")
    args = ap.parse_args(argv)
    if args.keep_freed_memory:
        from proin_pyg.memory import keep_freed_memory
        print(f"keep_freed_memory: {'applied' if keep_freed_memory() else 'not applied (not glibc, or set by the user)'}")
    threads = [int(t) for t in args.threads.split(",")]
    rows = []
    profiles = {}
    with tempfile.TemporaryDirectory() as tmp:
        for preset, net in PRESETS.items():
            scene = one_scene(preset)
            torch.set_num_threads(threads[0])
            calls = runtimes(net, scene, not args.no_compile, not args.no_onnx, Path(tmp))
            size = (f"{scene['agent'].num_nodes} agents, {scene['lane'].num_nodes} lanes, "
                    f"{scene['lane', 'to', 'agent'].edge_index.size(1)} l2a edges")
            for t in threads:
                torch.set_num_threads(t)
                print(f"{preset}: {t} threads, {len(calls)} runtimes interleaved ...", flush=True)
                for name, (ms, cpu) in interleaved(calls, args.iters).items():
                    rows.append((preset, size, t, name, *p50_p90(ms), statistics.median(cpu)))
            torch.manual_seed(0)
            nets = {"reference": model_bench.build(net, "reference").eval()}
            nets["fused"] = model_bench.build(net, "fused").eval()
            nets["fused"].load_state_dict(nets["reference"].state_dict())
            torch.set_num_threads(1)
            print(f"{preset}: profile ...", flush=True)
            profiles[preset] = profile(nets, scene, args.iters)
    print(f"\nBatch-1 latency, hidden 128, one real scene each, runtimes interleaved per iteration, "
          f"{args.iters} iterations; torch {torch.__version__}; onnxruntime always 1 intra-op thread")
    print("| scene | torch threads | runtime | p50 ms | p90 ms | eager reference p50 / p50 "
          "| CPU ms p50 (process) | LaneGCN ms |")
    print("|---|---|---|---|---|---|---|---|")
    base = {(r[0], r[2]): r[4] for r in rows if r[3] == "eager reference"}
    for preset, size, t, name, p50, p90, cpu in rows:
        lanegcn = LANEGCN_MS if preset == "AV1" else ""
        print(f"| {preset} ({size}) | {t} | {name} | {p50:.1f} | {p90:.1f} | "
              f"{base[(preset, t)] / p50:.2f}x | {cpu:.1f} | {lanegcn} |")
    print("\nWhere the time goes (forward hooks; median CPU ms of the calling thread per stage, "
          "1 torch thread, eager, torch.inference_mode)")
    cols = [(p, b) for p in profiles for b in profiles[p]]
    print("| stage | " + " | ".join(f"{p} {b}" for p, b in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for label in [lab for lab, _ in STAGE_ROWS] + ["rest", "total"]:
        print(f"| {label} | " + " | ".join(f"{profiles[p][b][label]:.2f}" for p, b in cols) + " |")


if __name__ == "__main__":
    main()
