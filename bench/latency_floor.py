"""How low the fused batch-1 call can go in eager PyTorch: its dense products and its operator count
against this machine's limits (issue 25, item 4: what stands between the fused AV1 call and 12 ms).

    python bench/latency_floor.py [--preset AV1] [--iters 10] [--keep-freed-memory]

Five tables, one process:

1. The fused call's dense products (``aten::mm`` / ``addmm`` / ``bmm``, read from the PyTorch
   profiler with input shapes): MFLOP per call, and their time and rate inside the call at 1 and 2
   torch threads, beside the same shapes run back to back (inputs hot, threads awake: the rate this
   core reaches). Plus the call's p50 wall time and its operator count.
2. The fixed cost of one operator: a chain of 500 element-wise operators on [13, 128] (one row per
   agent) and [359, 128] (one row per lane -> agent edge), torch eager against onnxruntime on its
   ONNX export, at 1 and 2 threads.
4. (The operator kinds' self time, from the profiler.)
5. The estimate: products at the back-to-back rate, plus the call's remaining operators at
   onnxruntime's per-node cost, is what the same algebra could take as one graph; the p50 minus the
   products is what eager spends elsewhere.

The profiler adds its own cost per operator, so table 1's in-call times are upper bounds.
"""
from __future__ import annotations

import argparse
import importlib
import math
import resource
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
#: the module whose ``_softmax_sum`` :class:`ChainTimer` times (the package exports a function of
#: the same name as the module, hence the import by name)
KERNELS = importlib.import_module("proin_pyg.nn.kernels.interaction")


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


def faults_per_call(net: nn.Module, scene: object, calls: int = 20) -> float:
    """Minor page faults of this process per forward (after 3 warm-up calls)."""
    with torch.inference_mode():
        for _ in range(3):
            net(scene)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(calls):
            net(scene)
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / calls


class ChainTimer:
    """Wraps ``KERNELS._softmax_sum`` while entered: the wall ms of each forward's chains
    (:attr:`per_call`, one entry per :meth:`forward`), their products' shapes ((rows, h), (h, h))
    x 3 per chain, and the arguments of the chain with the most rows."""

    def __init__(self) -> None:
        self.per_call: list[float] = []
        self.shapes: Counter = Counter()
        self.largest: tuple[int, tuple] = (0, ())
        self._ms = 0.0

    def __enter__(self) -> "ChainTimer":
        self.plain = KERNELS._softmax_sum
        KERNELS._softmax_sum = self._timed
        return self

    def __exit__(self, *_: object) -> None:
        KERNELS._softmax_sum = self.plain

    def _timed(self, conv: nn.Module, src_part: object, dst_part: torch.Tensor, edge_part: torch.Tensor,
               edges: object, fw: object, return_attention: bool, copies: int = 1,
               dst_per_edge: bool = False) -> object:
        args = (conv, src_part, dst_part, edge_part, edges, fw, return_attention, copies, dst_per_edge)
        t0 = time.perf_counter()
        out = self.plain(*args)
        self._ms += (time.perf_counter() - t0) * 1e3
        rows, h = edges.num_edges * copies, dst_part.size(1)
        if not self.per_call:  # the first forward gives the shapes
            self.shapes[((rows, h), (h, h))] += 3
        if rows > self.largest[0]:
            self.largest = (rows, args)
        return out

    def forward(self, net: nn.Module, scene: object) -> None:
        self._ms = 0.0
        net(scene)
        self.per_call.append(self._ms)


def chain_ms(net: nn.Module, scene: object, calls: int = 40) -> ChainTimer:
    """The chains of ``calls`` forwards (after 3 warm-up calls), timed by a :class:`ChainTimer`."""
    with torch.inference_mode(), ChainTimer() as timer:
        for _ in range(3):
            net(scene)
        timer.shapes.clear()
        for _ in range(calls):
            timer.forward(net, scene)
    return timer


def compiled_chain_ms(timer: ChainTimer, calls: int = 100) -> tuple[float, float, float]:
    """(eager ms, ``torch.compile`` ms, compile s) of the largest chain, alternated, medians."""
    _, args = timer.largest
    plain = timer.plain
    compiled = torch.compile(plain, dynamic=True)
    with torch.inference_mode():
        t0 = time.perf_counter()
        compiled(*args)
        compile_s = time.perf_counter() - t0
        eager, comp = [], []
        for _ in range(calls):
            for fn, out in ((plain, eager), (compiled, comp)):
                t0 = time.perf_counter()
                fn(*args)
                out.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(eager), statistics.median(comp), compile_s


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


def measure(net: nn.Module, scene: object, threads: int) -> dict:
    """Tables 1 and 2's wall-clock figures at ``threads`` torch threads. Taken before anything else
    (compiling, profiling) allocates: that changes what glibc's heap keeps between calls."""
    torch.set_num_threads(threads)
    wall_ms = latency_bench.interleaved({"fused": lambda: net(scene)}, 40)["fused"][0]
    row = dict(threads=threads, p50=latency_bench.p50_p90(wall_ms)[0], faults=faults_per_call(net, scene))
    chains = chain_ms(net, scene)
    row.update(chains=chains, chain=statistics.median(chains.per_call),
               chain_b2b=back_to_back_ms(chains.shapes), compiled=None)
    return row


def profiled(row: dict, net: nn.Module, scene: object, iters: int) -> None:
    """Adds table 1's products and table 4's kinds to ``row``, from the profiler."""
    torch.set_num_threads(row["threads"])
    row["shapes"], row["ms"], row["ops"] = product_shapes(net, scene, iters)
    row["b2b"] = back_to_back_ms(row["shapes"])


def table(title: str, header: list[str], body: list[list[object]]) -> None:
    """Prints a markdown table under ``title``."""
    print(f"\n{title}")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for cells in body:
        print("| " + " | ".join(str(c) for c in cells) + " |")


def print_products(preset: str, rows: list[dict]) -> None:
    body = []
    for r in rows:
        mf, in_call = mflop(r["shapes"]), r["ms"]["dense products"]
        body.append([r["threads"], f"{r['p50']:.1f}", f"{r['faults']:.0f}", r["ops"], sum(r["shapes"].values()),
                     f"{mf:.0f}", f"{in_call:.2f} ({mf / in_call:.0f})", f"{r['b2b']:.2f} ({mf / r['b2b']:.0f})"])
    table(f"The fused {preset} batch-1 call (hidden 128, torch {torch.__version__}; products from the profiler)",
          ["torch threads", "call p50 ms", "minor page faults per call", "top-level operators", "products",
           "product MFLOP", "products in the call ms (GFLOP/s)", "the same back to back ms (GFLOP/s)"], body)


def print_chains(rows: list[dict]) -> None:
    body = []
    for r in rows:
        rest, shapes = r["chain"] - r["chain_b2b"], r["chains"].shapes
        sizes = " / ".join(str(a[0]) for (a, _), n in shapes.items() for _ in range(n // 3))
        body.append([r["threads"], sum(shapes.values()) // 3, sizes, f"{r['chain']:.2f}", f"{r['chain_b2b']:.2f}",
                     f"{rest:.2f}", f"{r['p50'] - rest:.1f}"])
    table("G's per-edge chains (nn/kernels/interaction.py _softmax_sum, wall ms per call, median of 40 calls)",
          ["torch threads", "chains per call", "their rows", "chains in the call", "their products back to back",
           "the rest of the chains: the most a fused per-edge kernel could save", "call p50 minus that"], body)
    if all(r["compiled"] for r in rows):
        table("The largest chain, eager against torch.compile (inductor, dynamic shapes) of the same function, "
              "alternated, median of 100",
              ["torch threads", "rows", "eager ms", "torch.compile ms", "compile s"],
              [[r["threads"], r["chains"].largest[0], *(f"{x:.2f}" for x in r["compiled"][:2]),
                f"{r['compiled'][2]:.1f}"] for r in rows])


def print_kinds(rows: list[dict]) -> None:
    body = [[label, *(f"{r['ms'][label]:.2f}" for r in rows)] for label in rows[0]["ms"]]
    body.append(["all (profiled)", *(f"{sum(r['ms'].values()):.2f}" for r in rows)])
    table("Where the call's operator time goes (profiler self ms per call)",
          ["operators", *(f"{r['threads']} thread{'s' if r['threads'] > 1 else ''}" for r in rows)], body)


def print_estimate(rows: list[dict], per_op: dict) -> None:
    body = []
    for r in rows:
        eager, onnx = per_op[(13, r["threads"])]
        shed = r["ops"] * (eager - onnx) / 1e3
        other = sum(r["ms"].values()) - r["ms"]["dense products"]
        fused = r["p50"] - shed - (r["chain"] - r["chain_b2b"])
        body.append([r["threads"], f"{r['p50']:.1f}", f"{r['b2b']:.1f}", f"{other:.1f}", f"{shed:.1f}",
                     f"{r['p50'] - shed:.1f}", f"{fused:.1f}"])
    table("The estimate (ms per call; the last column subtracts both savings, which overlap: a lower bound)",
          ["torch threads", "call p50", "products back to back", "other operators (profiled)",
           "operators x (eager - onnxruntime) fixed cost", "the same kernels as one graph: p50 minus that",
           "and the per-edge chains fused as well"], body)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(latency_bench.PRESETS), default="AV1")
    ap.add_argument("--iters", type=int, default=10, help="profiled forwards per thread count")
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="glibc keeps freed blocks (proin_pyg.memory.keep_freed_memory)")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile of the largest chain")
    args = ap.parse_args(argv)
    if args.keep_freed_memory:
        from proin_pyg.memory import keep_freed_memory
        print(f"keep_freed_memory: {'applied' if keep_freed_memory() else 'not applied'}")
    scene = latency_bench.one_scene(args.preset)
    torch.manual_seed(0)
    net = model_bench.build(latency_bench.PRESETS[args.preset], "fused").eval()
    rows = [measure(net, scene, t) for t in (1, 2)]
    for row in rows:
        if not args.no_compile:
            torch.set_num_threads(row["threads"])
            row["compiled"] = compiled_chain_ms(row["chains"])
        profiled(row, net, scene, args.iters)
    print_products(args.preset, rows)
    print_chains(rows)
    print_kinds(rows)
    per_op = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rows_ in (13, 359):
            for t in (1, 2):
                torch.set_num_threads(t)
                per_op[(rows_, t)] = per_operator_us(rows_, t, Path(tmp))
    table("The fixed cost of one operator (a chain of 500 element-wise operators)",
          ["rows x 128", "threads", "torch eager µs / operator", "onnxruntime µs / node"],
          [[n, t, f"{e:.2f}", f"{o:.2f}"] for (n, t), (e, o) in per_op.items()])
    print_estimate(rows, per_op)


if __name__ == "__main__":
    main()
