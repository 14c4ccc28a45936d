"""The fused AV1 batch-1 call with G's per-edge chains in torch (``fused``) against the same call
with them in the prototype C++ kernel chain.cpp (``native``): paired, in fresh processes.

    PATH=<folder with ninja>:$PATH python bench/results/issue25-native-chain/ab.py [--rounds 5]

An experiment record (issue 25), not a backend: the kernel is built here with
``torch.utils.cpp_extension.load`` (a C++ compiler with AVX2 and glibc's libmvec, and ninja) into a
temporary folder, and swapped in for ``_softmax_sum`` of nn/kernels/interaction.py in inference
mode only. Each round runs one process per allocator setting (glibc's defaults, then
``keep_freed_memory``); each process calls the two arms alternately (60 iterations after 3
warm-up rounds, 2 torch threads) and reports both p50s and the largest output difference.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCH = HERE.parents[1]


def build(folder: Path):  # noqa: ANN201 - the extension module
    from torch.utils.cpp_extension import load

    if shutil.which("ninja") is None:
        raise SystemExit("ab.py: ninja is not on PATH (pip install ninja, into any folder on PATH)")
    return load("proin_chain_proto", [str(HERE / "chain.cpp")], build_directory=str(folder),
                extra_cflags=["-O3", "-mavx2", "-mfma", "-fopenmp-simd"], extra_ldflags=["-lmvec"])


def child(setting: str, folder: Path, threads: int, iters: int) -> dict:
    import torch

    ext = build(folder)
    sys.path.insert(0, str(BENCH))
    import latency as latency_bench
    import model as model_bench

    if setting == "keep_freed_memory":
        from proin_pyg.memory import keep_freed_memory
        keep_freed_memory()
    kernels = importlib.import_module("proin_pyg.nn.kernels.interaction")
    sparse = importlib.import_module("proin_pyg.nn.kernels.sparse")
    plain = kernels._softmax_sum

    def native(conv, src_part, dst_part, edge_part, edges, fw, return_attention, copies=1, dst_per_edge=False):
        if return_attention or torch.is_grad_enabled():
            return plain(conv, src_part, dst_part, edge_part, edges, fw, return_attention, copies, dst_per_edge)
        if edges.group_op is not None:
            edge_part = sparse.spmm(edges.group_op, edge_part)
        n2, n3 = conv.phi2.norm, conv.phi3.norm
        return ext.chain(dst_part.contiguous(), src_part, edge_part.contiguous(), edges.src, edges.dst, edges.ptr,
                         copies, dst_per_edge, n2.weight, n2.bias, n2.eps, fw.logit, fw.logit_bias, fw.value,
                         n3.weight, n3.bias, n3.eps, conv.phi3.lin2.weight, fw.value_bias, 256), None

    torch.set_num_threads(threads)
    scene = latency_bench.one_scene("AV1")
    torch.manual_seed(0)
    net = model_bench.build(latency_bench.PRESETS["AV1"], "fused").eval()

    def arm(fn):
        def call():
            kernels._softmax_sum = fn
            return net(scene)
        return call

    with torch.inference_mode():
        ref, new = arm(plain)(), arm(native)()
        diff = max(float((a - b).abs().max()) for a, b in zip(ref, new) if a is not None)
    times = latency_bench.interleaved({"fused": arm(plain), "native": arm(native)}, iters)
    kernels._softmax_sum = plain
    return {"setting": setting, "diff": diff, **{k: latency_bench.p50_p90(v[0])[0] for k, v in times.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--build-dir", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, Path(args.build_dir), args.threads, args.iters)))
        return
    from proin_pyg.paired import paired

    settings = ("glibc defaults", "keep_freed_memory")
    runs: dict[str, list[dict]] = {s: [] for s in settings}
    with tempfile.TemporaryDirectory() as tmp:
        build(Path(tmp))  # once, before the timed processes
        for r in range(args.rounds):
            for s in settings:
                out = subprocess.run([sys.executable, __file__, "--child", s, "--build-dir", tmp,
                                      "--threads", str(args.threads), "--iters", str(args.iters)],
                                     check=True, capture_output=True, text=True).stdout
                runs[s].append(json.loads(out.strip().splitlines()[-1]))
                print(f"round {r}: {runs[s][-1]}", file=sys.stderr)
    print(f"\n| allocator | rounds | fused p50 ms per round | native p50 ms per round | native - fused | "
          f"largest output difference |")
    print("|---|---|---|---|---|---|")
    for s in settings:
        fused = [x["fused"] for x in runs[s]]
        native = [x["native"] for x in runs[s]]
        p = paired([n - f for n, f in zip(native, fused)])
        print(f"| {s} | {len(fused)} | {' / '.join(f'{x:.1f}' for x in fused)} | "
              f"{' / '.join(f'{x:.1f}' for x in native)} | {p.compact('ms')}, {p.verdict} | "
              f"{max(x['diff'] for x in runs[s]):.1e} |")


if __name__ == "__main__":
    main()
