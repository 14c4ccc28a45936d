"""Benchmark the ProIn network on CPU: training throughput, inference latency, parameter count.

    python bench/model.py [--threads 2] [--iters 5] [--real] [--kernels reference,fused,auto] [--compile]

Scenes come from tests/graphs.random_scene sized like real scenes (AV1: 17 agents, 1,100 lane
nodes; AV2: 40 agents, 500 lane nodes), or, with ``--real [DIR]``, the real AV1 sample CSVs under
DIR/argoverse1 and AV2 train + val scenarios under DIR/argoverse2 (default ../shared/data), built
by proin_pyg.data. Each preset runs once per ``--kernels`` backend (``Execution(kernels=...)``). On
CPU each (preset, backend) trains in a fresh child process (its own peak RSS and allocator
settings); inference runs in this one. ``--compile`` also times ``torch.compile`` (inductor) of the
reference model for batch-1 inference: the compile itself and the compiled p50.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from torch_geometric.data import HeteroData
from torch_geometric.loader import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from graphs import random_scene  # noqa: E402

from proin_pyg.execution import Execution  # noqa: E402
from proin_pyg.files import atomic_write_with  # noqa: E402
from proin_pyg.memory import keep_freed_memory, malloc_env  # noqa: E402
from proin_pyg.nn import ProIn  # noqa: E402
from proin_pyg.nn.proin import STAGES  # noqa: E402

AV1_NET = dict(hist_steps=20, future_steps=30, lane_attr_dim=4, dilations=[1, 2, 4])
AV1_SCENE = dict(num_agents=17, num_lanes=1100, hist=20, fut=30, lane_attr_dim=4, dilations=(1, 2, 4))
AV2_NET = dict(hist_steps=50, future_steps=60, lane_attr_dim=34, dilations=[1, 2, 4, 8], num_agent_types=10,
               m2a_layers=2)
AV2_SCENE = dict(num_agents=40, num_lanes=500, hist=50, fut=60, lane_attr_dim=34, dilations=(1, 2, 4, 8),
                 num_agent_types=10)


def build(net: dict, kernels: str) -> ProIn:
    """The preset's network (``net``: ProIn's arguments, plus ``checkpoint_stages``, an execution
    option) run on ``kernels``."""
    net = dict(net)
    run = Execution(kernels=kernels, checkpoint_stages=net.pop("checkpoint_stages", []))
    return run.apply(ProIn(**net))


def lean_env(mmap_threshold_mb: int) -> dict[str, str]:
    """glibc tunables of the lean presets (read at process start, so set for the child only):
    blocks from ``mmap_threshold_mb`` MB up are mmapped, so freed memory leaves the resident set
    at once, and get transparent huge pages, so faulting them in again costs a quarter as much."""
    return {"GLIBC_TUNABLES": f"glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold={mmap_threshold_mb << 20}"}


@dataclass(frozen=True)
class Preset:
    net: dict  # ProIn kwargs
    scene: dict  # random_scene kwargs (sizes of the random scenes; real scenes follow hist)
    amp: bool = False  # bfloat16 autocast, as Lightning's precision="bf16-mixed"
    env: dict = field(default_factory=dict)  # environment of the training child
    matmul: str = "highest"  # torch.set_float32_matmul_precision (proin_pyg.precision)
    malloc: str = ""  # "jemalloc" / "tcmalloc": preloaded in the child (proin_pyg.memory.malloc_env)


RECOMPUTE = {**AV1_NET, "checkpoint_stages": list(STAGES)}  # checkpoint_stages: an Execution option
PRESETS: dict[str, Preset] = {
    "AV1 full": Preset(AV1_NET, AV1_SCENE),
    "AV2 full": Preset(AV2_NET, AV2_SCENE),
    "AV2 full, lean": Preset({**AV2_NET, "checkpoint_stages": list(STAGES)}, AV2_SCENE, malloc="jemalloc"),
    "AV1 full, jemalloc": Preset(AV1_NET, AV1_SCENE, malloc="jemalloc"),
    "AV1 full, recompute": Preset(RECOMPUTE, AV1_SCENE),
    "AV1 full, lean": Preset(RECOMPUTE, AV1_SCENE, malloc="jemalloc"),
    "AV1 full, lean, glibc": Preset(RECOMPUTE, AV1_SCENE, env=lean_env(1)),
    "AV1 full, bf16 matmul": Preset(AV1_NET, AV1_SCENE, matmul="medium"),
    "AV1 full, bf16 matmul, lean": Preset(RECOMPUTE, AV1_SCENE, matmul="medium", malloc="jemalloc"),
    "AV1 full, bf16": Preset(AV1_NET, AV1_SCENE, amp=True),
    "AV1 full, bf16 lean": Preset(RECOMPUTE, AV1_SCENE, amp=True, malloc="jemalloc"),
    "AV1 one-stage": Preset({**AV1_NET, "use_m2a_s": False, "use_m2a_m": False}, AV1_SCENE),
}


def real_av1_scenes(root: Path, count: int) -> list[HeteroData]:
    """AV1 sample CSVs under ``root`` built by the data package, cycled to ``count`` scenes."""
    from proin_pyg.data.scene import build_av1_scene
    from proin_pyg.data.transforms import InteractionGraph

    files = sorted(root.glob("*/*.csv")) + sorted(root.glob("*/data/*.csv"))
    if not files:
        raise SystemExit(f"--real: no AV1 CSVs under {root}")
    transform = InteractionGraph()
    built = [transform(build_av1_scene(f, root / "map_files")) for f in files[:count]]
    return [built[i % len(built)] for i in range(count)]


def real_av2_scenes(root: Path, count: int) -> list[HeteroData]:
    """The real AV2 train + val scenarios under ``root``, cycled to ``count`` scenes."""
    from proin_pyg.data.scene import build_av2_scene
    from proin_pyg.data.transforms import InteractionGraph

    folders = sorted(p for split in ("train", "val") for p in (root / split).iterdir() if p.is_dir())
    if not folders:
        raise SystemExit(f"--real: no AV2 scenarios under {root}")
    transform = InteractionGraph()
    built = [transform(build_av2_scene(f)) for f in folders[:count]]
    return [built[i % len(built)] for i in range(count)]


def scenes(kw: dict, count: int, real: Path | None) -> list[HeteroData]:
    if real is not None and kw["hist"] == 20:
        return real_av1_scenes(real / "argoverse1", count)
    if real is not None and kw["hist"] == 50:
        return real_av2_scenes(real / "argoverse2", count)
    sizes = [(max(1, kw["num_agents"] + d), max(10, kw["num_lanes"] + 10 * d))
             for d in (-4, -2, 0, 2, 4)]  # a little size variation around the typical scene
    out = []
    for s in range(count):
        a, lanes = sizes[s % len(sizes)]
        out.append(random_scene(**{**kw, "num_agents": a, "num_lanes": lanes, "seed": s}))
    return out


def _now() -> float:
    """Wall clock after the device has finished its queued work."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter()


def _autocast(amp: bool, device: torch.device):  # noqa: ANN202 - a context manager
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp)


def bench_train(model: ProIn, batch: HeteroData, iters: int, amp: bool = False) -> tuple[float, float]:
    """Scenes per second of forward + backward + Adam step: (median, best iteration)."""
    opt = torch.optim.Adam(model.parameters(), 1e-3, foreach=True)
    model.train()
    times = []
    for it in range(iters + 1):
        t0 = _now()
        train_step(model, opt, batch, amp)
        if it:  # first iteration is warm-up
            times.append(_now() - t0)
    return batch.num_graphs / statistics.median(times), batch.num_graphs / min(times)


def train_step(model: ProIn, opt: torch.optim.Optimizer, batch: HeteroData, amp: bool = False) -> None:
    """One forward + backward + optimiser step on an L1 trajectory loss plus the mean logit."""
    with _autocast(amp, batch["agent"].x.device):
        out = model(batch)
    valid = batch["agent"].y_valid[None, :, None, :, None]
    loss = ((out.traj - batch["agent"].y[None, :, None]).abs() * valid).mean() + out.logits.mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


@torch.inference_mode()  # as `lightning predict` / `test` and `proin forecast` run the network
def bench_infer(model: ProIn, data: list[HeteroData], batch: HeteroData, iters: int, amp: bool = False
                ) -> tuple[float, float, float, float]:
    """(batch-1 p50 ms, batch-1 p90 ms, batch-1 best ms, batch-32 median ms); batch 1 runs every
    scene at least twice (after two warm-up calls)."""
    model.eval()
    single = []
    for i in range(max(iters * 4, 2 * len(data)) + 2):
        t0 = _now()
        with _autocast(amp, batch["agent"].x.device):
            model(data[i % len(data)])
        if i >= 2:
            single.append((_now() - t0) * 1e3)
    q = statistics.quantiles(single, n=10)
    full = []
    for i in range(iters + 1):
        t0 = _now()
        with _autocast(amp, batch["agent"].x.device):
            model(batch)
        if i:
            full.append((_now() - t0) * 1e3)
    return statistics.median(single), q[8], min(single), statistics.median(full)


def edge_summary(batch: HeteroData) -> str:
    n = batch.num_graphs
    e = {k[1] if k[0] == "lane" and k[2] == "lane" else f"{k[0][0]}2{k[2][0]}": v.size(1)
         for k, v in batch.edge_index_dict.items()}
    return (f"per scene: {batch['agent'].num_nodes / n:.0f} agents, {batch['lane'].num_nodes / n:.0f} "
            f"lanes, l2a {e.get('l2a', 0) / n:.0f}, a2a {e.get('a2a', 0) / n:.0f}, "
            f"a2l {e.get('a2l', 0) / n:.0f}, l2m {e.get('l2m', 6 * e.get('l2a', 0)) / n:.0f} edges"
            f"{'' if 'l2m' in e else ' (built in the model)'}")


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM). Unlike ``ru_maxrss``, it is not inherited from the
    parent across fork + exec, so a child started by a big parent reports its own peak."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def train_in_child(name: str, data: list[HeteroData], iters: int, threads: int, mallopt_mb: int,
                   amp: bool, kernels: str = "auto") -> tuple[float, float, float]:
    """Training (median scenes/s, best scenes/s, peak RSS MB) of a fresh process that loads the
    scenes saved by this one (as a training process loads processed scenes: no raw files or maps
    in its memory) and runs ``iters`` + 1 steps, with the preset's allocator environment.

    Raises:
        FileNotFoundError: the preset's allocator library is not installed.
    """
    preset = PRESETS[name]
    env = {**preset.env, **(malloc_env(preset.malloc) if preset.malloc else {})}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenes.pt"
        atomic_write_with(path, lambda tmp_path: torch.save(data, tmp_path))
        cmd = [sys.executable, __file__, "--child", name, "--scenes", str(path), "--iters", str(iters),
               "--threads", str(threads), "--mallopt-mb", "0" if env else str(mallopt_mb),
               "--kernels", kernels]
        cmd += ["--amp"] if amp or preset.amp else []
        out = subprocess.run(cmd, check=True, capture_output=True, text=True, env={**os.environ, **env})
    row = json.loads(out.stdout.strip().splitlines()[-1])
    return row["train"], row["train_best"], row["rss"]


def bench_compile(model: ProIn, data: list[HeteroData]) -> tuple[float, float]:
    """torch.compile (inductor, dynamic shapes) of ``model`` for batch-1 inference: (seconds of the
    first call, i.e. the compile, and the compiled p50 ms over every scene twice)."""
    model.eval()
    compiled = torch.compile(model, dynamic=True)
    with torch.inference_mode():
        t0 = _now()
        compiled(data[0])
        first = _now() - t0
        times = []
        for i in range(2 * len(data)):
            t0 = _now()
            compiled(data[i % len(data)])
            times.append((_now() - t0) * 1e3)
    return first, statistics.median(times)


def collect(threads: int = 2, iters: int = 5, batch_size: int = 32, real: str | None = None,
            only: str | None = None, mallopt_mb: int = 1024, device: str = "cpu",
            amp: bool = False, kernels: tuple[str, ...] = ("auto",),
            compile_reference: bool = False, presets: Sequence[str] | None = None) -> list[dict]:
    """One row per (preset, backend): training scenes/s, latencies, parameters, (on CPU) peak RSS
    and, with ``compile_reference``, the compile rows of the reference backend. ``presets`` (exact
    names) or ``only`` (a substring) select the presets.

    On CPU, training runs in a fresh child process per row (its own peak RSS and allocator
    settings); inference runs here."""
    torch.set_num_threads(threads)
    rows = []
    for name, preset in PRESETS.items():
        if (only and only not in name) or (presets is not None and name not in presets):
            continue
        if device != "cpu" and (preset.env or preset.malloc or (amp and preset.amp)):
            continue  # allocator settings are about CPU memory; --amp already runs every preset in bf16
        if preset.malloc:
            try:
                malloc_env(preset.malloc)
            except FileNotFoundError as err:
                print(f"{name}: skipped, {err}", flush=True)
                continue
        dev = torch.device(device)
        data = scenes(preset.scene, batch_size, Path(real) if real else None)  # CPU, for the child
        on_dev = [d.to(dev) for d in data]
        batch = next(iter(DataLoader(on_dev, batch_size=batch_size)))
        print(f"{name}: {edge_summary(batch)}", flush=True)
        use_amp = amp or preset.amp
        for k in kernels:
            torch.manual_seed(0)
            model = build(preset.net, k).to(dev)
            torch.set_float32_matmul_precision(preset.matmul)
            if dev.type == "cpu":
                train, train_best, rss = train_in_child(name, data, iters, threads, mallopt_mb, use_amp, k)
            else:
                (train, train_best), rss = bench_train(model, batch, iters, use_amp), float("nan")
            p50, p90, best, b32 = bench_infer(model, on_dev, batch, iters, use_amp)
            torch.set_float32_matmul_precision("highest")
            row = dict(name=name, kernels=k, train=train, train_best=train_best, p50=p50, p90=p90,
                       best=best, b32=b32, params=sum(p.numel() for p in model.parameters()), rss=rss)
            if compile_reference and k == "reference":
                row["compile_s"], row["compiled_p50"] = bench_compile(model, on_dev)
            rows.append(row)
            print(f"  {k}: train {train:.1f} scenes/s, b1 p50 {p50:.1f} ms", flush=True)
    return rows


def child(args: argparse.Namespace) -> None:
    """--child: train on the saved scenes, print {"train", "train_best", "rss"} as JSON."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    torch.set_float32_matmul_precision(PRESETS[args.child].matmul)
    data = torch.load(args.scenes, weights_only=False)
    model = build(PRESETS[args.child].net, args.kernels)
    batch = next(iter(DataLoader(data, batch_size=len(data))))
    train, train_best = bench_train(model, batch, args.iters, args.amp)
    print(json.dumps(dict(train=train, train_best=train_best, rss=peak_rss_mb())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--batch", type=int, default=32)
    shared = os.environ.get("PROIN_SHARED_DATA",
                            str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--real", nargs="?", const=shared, default=None,
                    help="use the real AV1 and AV2 samples in this folder (default: $PROIN_SHARED_DATA, "
                         "else ../shared/data)")
    ap.add_argument("--only", default=None, help="run the presets whose name contains this")
    ap.add_argument("--preset", action="append", default=None,
                    help="run this preset (exact name; repeat for several)")
    ap.add_argument("--mallopt-mb", type=int, default=1024,
                    help="glibc mmap threshold in MB as `proin fit` sets it (keep_freed_memory); 0 keeps "
                         "glibc's default")
    ap.add_argument("--no-mallopt", action="store_true", help="same as --mallopt-mb 0")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast")
    ap.add_argument("--kernels", default="reference,fused,auto",
                    help="comma-separated Execution(kernels=...) backends to run side by side")
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile of the reference model (batch-1 inference)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--scenes", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.no_mallopt:
        args.mallopt_mb = 0
    mallopt = args.mallopt_mb > 0 and keep_freed_memory(args.mallopt_mb << 20)
    if args.child:
        child(args)
        return
    rows = collect(args.threads, args.iters, args.batch, args.real, args.only,
                   mallopt_mb=args.mallopt_mb if mallopt else 0, device=args.device, amp=args.amp,
                   kernels=tuple(args.kernels.split(",")), compile_reference=args.compile,
                   presets=args.preset)
    print(f"\ntorch {torch.__version__}, {args.device}{' bf16 autocast' if args.amp else ''}, "
          f"{args.threads} threads, batch {args.batch}, "
          f"mmap threshold {f'{args.mallopt_mb} MB' if mallopt else 'glibc default'}, {'real' if args.real else 'random'} scenes "
          "(median; best iteration in brackets)"
          "; 'bf16': autocast; 'bf16 matmul': float32 with torch.set_float32_matmul_precision('medium');"
          " 'lean': all stages recomputed with jemalloc preloaded, 'lean, glibc': with glibc tunables"
          " (bench/README.md)")
    print(f"| preset | kernels | train scenes/s | train peak RSS MB | b1 p50 ms | b1 p90 ms | b{args.batch} ms "
          "| compile s / compiled b1 p50 ms | params |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        comp = f"{r['compile_s']:.1f} / {r['compiled_p50']:.1f}" if "compile_s" in r else ""
        print(f"| {r['name']} | {r['kernels']} | {r['train']:.1f} ({r['train_best']:.1f}) | {r['rss']:.0f} "
              f"| {r['p50']:.1f} ({r['best']:.1f}) | {r['p90']:.1f} | {r['b32']:.0f} | {comp} "
              f"| {r['params'] / 1e6:.2f} M |")


if __name__ == "__main__":
    main()
