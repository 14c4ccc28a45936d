"""How low the fused batch-1 call can go in eager PyTorch: its dense products and its operator count
against this machine's limits (issue 25, item 4: what stands between the fused AV1 call and 12 ms).

    python bench/latency_floor.py [--preset AV1] [--iters 10] [--keep-freed-memory]

Three tables, one process:

1. The fused call's dense products (``aten::mm`` / ``addmm`` / ``bmm``, read from the PyTorch
   profiler with input shapes): MFLOP per call, and their time and rate inside the call at 1 and 2
   torch threads, beside the same shapes run back to back (inputs hot, threads awake: the rate this
   core reaches). Plus the call's p50 wall time and its operator count.
2. The fixed cost of one operator: a chain of 500 element-wise operators on [13, 128] (one row per
   agent) and [359, 128] (one row per lane -> agent edge), torch eager against onnxruntime on its
   ONNX export, at 1 and 2 threads.
3. The estimate: products at the back-to-back rate, plus the call's remaining operators at
   onnxruntime's per-node cost, is what the same algebra could take as one graph; the p50 minus the
   products is what eager spends elsewhere.

The profiler adds its own cost per operator, so table 1's in-call times are upper bounds.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
import latency as latency_bench  # noqa: E402
import model as model_bench  # noqa: E402

PRODUCTS = ("aten::mm", "aten::addmm", "aten::bmm")


#: profile categories of the operators that are not dense products: (label, operator names)
CATEGORIES = (
    ("LayerNorm", ("aten::native_layer_norm",)),
    ("LSTM", ("aten::mkldnn_rnn_layer",)),
    ("gathers, scatters, segment max, sort", ("aten::index_select", "aten::scatter_add_", "aten::index_add_",
                                              "aten::scatter_reduce_", "aten::index_reduce_", "aten::sort",
                                              "aten::_index_put_impl_", "aten::gather", "aten::nonzero")),
    ("element-wise and reductions", ("aten::add", "aten::add_", "aten::sub_", "aten::mul", "aten::mul_",
                                     "aten::div_", "aten::exp_", "aten::clamp_min", "aten::clamp_min_",
                                     "aten::addcmul", "aten::sum", "aten::gt", "aten::relu", "aten::relu_")),
)


def product_shapes(net: nn.Module, scene: object, iters: int) -> tuple[Counter, dict[str, float], int]:
    """((a shape, b shape) -> calls per forward, category -> self ms per forward, top-level
    operators per forward), from the profiler at the current thread count."""
    with torch.inference_mode():
        for _ in range(3):
            net(scene)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for _ in range(iters):
                net(scene)
    shapes: Counter = Counter()
    ms: dict[str, float] = {"dense products": 0.0, **{label: 0.0 for label, _ in CATEGORIES}, "the rest": 0.0}
    names = {name: label for label, group in CATEGORIES for name in group}
    for ev in prof.key_averages(group_by_input_shape=True):
        self_ms = ev.self_cpu_time_total / 1e3 / iters
        if ev.key in PRODUCTS:
            a, b = (ev.input_shapes[1], ev.input_shapes[2]) if ev.key == "aten::addmm" else ev.input_shapes[:2]
            shapes[(tuple(a), tuple(b))] += ev.count // iters
            ms["dense products"] += self_ms
        else:
            ms[names.get(ev.key, "the rest")] += self_ms
    top = sum(1 for ev in prof.events() if ev.cpu_parent is None and ev.name.startswith("aten::")) // iters
    return shapes, ms, top


def mflop(shapes: Counter) -> float:
    return sum(2 * math.prod(a) * b[-1] * n for (a, b), n in shapes.items()) / 1e6


def back_to_back_ms(shapes: Counter, reps: int = 50, rounds: int = 3) -> float:
    """The products of one forward, each shape run ``reps`` times in a row: the median ms per
    forward, the least of ``rounds`` rounds (another job on the machine only slows a round)."""
    return min(_back_to_back_round(shapes, reps) for _ in range(rounds))


def _back_to_back_round(shapes: Counter, reps: int) -> float:
    total = 0.0
    for (a, b), n in shapes.items():
        x, w = torch.randn(*a), torch.randn(*b)
        out = torch.empty(*a[:-1], b[-1])
        mm = torch.bmm if len(a) == 3 else torch.mm
        for _ in range(5):
            mm(x, w, out=out)
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            mm(x, w, out=out)
            ts.append(time.perf_counter() - t0)
        total += statistics.median(ts) * 1e3 * n
    return total


class Chain(nn.Module):
    """``n`` element-wise operators in a row (a multiply, then an add, then a ReLU, ...)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i in range(self.n):
            x = x * 0.5 if i % 3 == 0 else (x + 1.0 if i % 3 == 1 else torch.relu(x))
        return x


def per_operator_us(rows: int, threads: int, tmp: Path, n: int = 500, iters: int = 30) -> tuple[float, float]:
    """(torch eager µs per operator, onnxruntime µs per node) on a chain of ``n`` operators."""
    import onnxruntime as ort

    chain, x = Chain(n), torch.randn(rows, 128)
    path = tmp / f"chain{rows}.onnx"
    if not path.exists():
        torch.onnx.export(chain, (x,), str(path), dynamo=False, input_names=["x"], output_names=["y"])
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    feed = {"x": x.numpy()}
    eager, onnx = [], []
    with torch.inference_mode():
        for it in range(iters + 5):
            t0 = time.perf_counter()
            chain(x)
            t1 = time.perf_counter()
            sess.run(None, feed)
            t2 = time.perf_counter()
            if it >= 5:
                eager.append(t1 - t0)
                onnx.append(t2 - t1)
    return statistics.median(eager) / n * 1e6, statistics.median(onnx) / n * 1e6


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(latency_bench.PRESETS), default="AV1")
    ap.add_argument("--iters", type=int, default=10, help="profiled forwards per thread count")
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="glibc keeps freed blocks (proin_pyg.memory.keep_freed_memory)")
    args = ap.parse_args(argv)
    if args.keep_freed_memory:
        from proin_pyg.memory import keep_freed_memory
        print(f"keep_freed_memory: {'applied' if keep_freed_memory() else 'not applied'}")
    scene = latency_bench.one_scene(args.preset)
    torch.manual_seed(0)
    net = model_bench.build(latency_bench.PRESETS[args.preset], "fused").eval()
    rows, cats = [], {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        wall_ms = latency_bench.interleaved({"fused": lambda: net(scene)}, 40)["fused"][0]
        p50 = latency_bench.p50_p90(wall_ms)[0]
        shapes, ms, ops = product_shapes(net, scene, args.iters)
        rows.append((threads, p50, ops, shapes, ms, back_to_back_ms(shapes)))
        cats[threads] = ms
    print(f"\nThe fused {args.preset} batch-1 call (hidden 128, torch {torch.__version__}; products from the profiler)")
    print("| torch threads | call p50 ms | top-level operators | products | product MFLOP | products in the call ms "
          "(GFLOP/s) | the same back to back ms (GFLOP/s) |")
    print("|---|---|---|---|---|---|---|")
    for t, p50, ops, shapes, ms, b2b in rows:
        mf, in_call = mflop(shapes), ms["dense products"]
        print(f"| {t} | {p50:.1f} | {ops} | {sum(shapes.values())} | {mf:.0f} | {in_call:.2f} ({mf / in_call:.0f}) | "
              f"{b2b:.2f} ({mf / b2b:.0f}) |")
    print("\nWhere the call's operator time goes (profiler self ms per call)")
    print("| operators | 1 thread | 2 threads |")
    print("|---|---|---|")
    for label in cats[1]:
        print(f"| {label} | {cats[1][label]:.2f} | {cats[2][label]:.2f} |")
    print(f"| all (profiled) | {sum(cats[1].values()):.2f} | {sum(cats[2].values()):.2f} |")
    per_op = {}
    with tempfile.TemporaryDirectory() as tmp:
        print("\nThe fixed cost of one operator (a chain of 500 element-wise operators)")
        print("| rows x 128 | threads | torch eager µs / operator | onnxruntime µs / node |")
        print("|---|---|---|---|")
        for rows_ in (13, 359):
            for t in (1, 2):
                torch.set_num_threads(t)
                per_op[(rows_, t)] = per_operator_us(rows_, t, Path(tmp))
                print(f"| {rows_} | {t} | {per_op[(rows_, t)][0]:.2f} | {per_op[(rows_, t)][1]:.2f} |")
    print("\nThe estimate (ms per call)")
    print("| torch threads | call p50 | products back to back | other operators (profiled) | operators x (eager - "
          "onnxruntime) fixed cost | the same kernels as one graph: p50 minus that |")
    print("|---|---|---|---|---|---|")
    for t, p50, ops, shapes, ms, b2b in rows:
        eager, onnx = per_op[(13, t)]
        shed = ops * (eager - onnx) / 1e3
        other = sum(ms.values()) - ms["dense products"]
        print(f"| {t} | {p50:.1f} | {b2b:.1f} | {other:.1f} | {shed:.1f} | {p50 - shed:.1f} |")


if __name__ == "__main__":
    main()
