"""The whole benchmark suite in one table: ``python -m bench`` (from the repository root).

Runs the data pipeline (bench/data.py) and the network (bench/model.py) on the real samples in
../shared/data (``PROIN_SHARED_DATA`` overrides) with 2 threads, and prints each figure beside
the reference figure of issue 7 (LaneGCN, HiVT and QCNet on the same kind of machine) and the
target, then AV1 and AV2 with each network backend side by side (``Execution(kernels=...)``:
reference, fused, auto; plus ``torch.compile`` of the reference). About 10 minutes on 2 cores.

``python -m bench --only latency [--iters 40]``: batch-1 latency per runtime (torch eager reference
and fused, ``torch.compile``, onnxruntime) on one real AV1 and one real AV2 scene, interleaved, at
1 and 2 threads, and where the time goes (bench/latency.py; about 2 minutes on an idle 2-core
machine); the suite prints the same tables at its end.

``python -m bench scale [--sizes 1000,5000,25000] [--full]``: processing and reopening costs in
the split's size on generated AV1 scenes (bench/scale.py).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import data as data_bench  # noqa: E402
import latency as latency_bench  # noqa: E402
import model as model_bench  # noqa: E402

BACKEND_PRESETS = ("AV1 full", "AV2 full")  #: presets run with every backend side by side
SHARED = Path(os.environ.get("PROIN_SHARED_DATA", HERE.parents[0].parent / "shared" / "data"))


def rows_for(data_rows: list[dict], model_rows: list[dict]) -> list[tuple[str, float, float, str, str]]:
    """(figure, ours, reference, 'higher'|'lower' is better, target) rows."""
    d = {r["dataset"]: r for r in data_rows}
    m = {r["name"]: r for r in model_rows if r["kernels"] == "auto"}
    out = [
        ("AV1 processing, scenes/s per process (1 worker, map parse and pool start included, fastest of 3 runs)",
         d["av1"]["e2e1"], 11.5, "higher", ">= 10x"),
        ("AV1 processing, scenes/s per process (1 worker, steady)", d["av1"]["steady1"], 11.5, "higher", ">= 10x"),
        ("AV1 processing, scenes/s per process (2 workers, steady)", d["av1"]["steady2"], 11.5, "higher", ">= 10x"),
        ("AV1 processing peak RSS per worker, MB", d["av1"]["rss1"], 700.0, "lower", "<= 1024 MB"),
        ("AV1 bytes per processed scene, KB", d["av1"]["bytes_mean"] / 1e3, 192.0, "lower", "<= 50 KB"),
        ("AV2 processing, scenes/s per process (1 worker, pool start included, fastest of 3 runs)", d["av2"]["e2e1"], 27.2,
         "higher", ">= 5x"),
        ("AV2 processing, scenes/s per process (1 worker, steady)", d["av2"]["steady1"], 27.2, "higher", ">= 5x"),
        ("AV2 processing, scenes/s per process (2 workers, steady)", d["av2"]["steady2"], 27.2, "higher", ">= 5x"),
        ("AV2 bytes per processed scene, KB", d["av2"]["bytes_mean"] / 1e3, 192.0, "lower", "<= 50 KB"),
        ("AV1 loading, scenes/s per worker (best of 5 passes)", d["av1"]["load_best"], float("nan"),
         "higher", ">= 1000"),
        ("AV1 loading, scenes/s per worker (median of 5 passes)", d["av1"]["load_median"], float("nan"),
         "higher", ">= 1000"),
        ("AV2 loading, scenes/s per worker (best of 5 passes)", d["av2"]["load_best"], float("nan"),
         "higher", ">= 1000"),
        ("AV2 loading, scenes/s per worker (median of 5 passes)", d["av2"]["load_median"], float("nan"),
         "higher", ">= 1000"),
    ]
    for name in model_bench.PRESETS:
        if name in m:
            r = m[name]
            ref = 5.96 if name.startswith("AV1") else float("nan")
            out += [(f"{name}: training scenes/s, batch 32", r["train"], ref, "higher", ">= 2x"),
                    (f"{name}: training peak RSS, MB", r["rss"], 6600.0 if name.startswith("AV1") else float("nan"),
                     "lower", "<= 1/3"),
                    (f"{name}: inference batch 1 p50, ms", r["p50"], 49.5 if name.startswith("AV1") else float("nan"),
                     "lower", "<= 1/2"),
                    (f"{name}: inference batch 1 p90, ms", r["p90"], 65.0 if name.startswith("AV1") else float("nan"),
                     "lower", ""),
                    (f"{name}: inference batch 32, ms", r["b32"], 1320.0 if name.startswith("AV1") else float("nan"),
                     "lower", "")]
    return out


def main() -> None:
    if sys.argv[1:2] == ["scale"]:  # python -m bench scale: costs in the split's size (bench/scale.py)
        import scale

        scale.main(sys.argv[2:])
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=20, help="copies of each real scene set (data)")
    parser.add_argument("--iters", type=int, default=5, help="timed iterations (network)")
    parser.add_argument("--only", choices=["latency"], default=None,
                        help="latency: only the batch-1 latency tables (bench/latency.py)")
    parser.add_argument("--latency-iters", type=int, default=40, help="interleaved rounds (latency)")
    args = parser.parse_args()
    if args.only == "latency":
        latency_bench.main(["--iters", str(args.latency_iters)])
        return
    model_bench.keep_freed_memory()
    data_rows = data_bench.collect(SHARED, args.repeat, epochs=5)
    model_rows = model_bench.collect(threads=2, iters=args.iters, batch_size=32, real=str(SHARED))
    side = model_bench.collect(threads=2, iters=args.iters, batch_size=32, real=str(SHARED),
                               kernels=("reference", "fused"), compile_reference=True,
                               presets=list(BACKEND_PRESETS))
    print("\n| figure | proin_pyg | reference | ratio | target |")
    print("|---|---|---|---|---|")
    for figure, ours, ref, better, target in rows_for(data_rows, model_rows):
        ratio = ours / ref if better == "higher" else ref / ours
        ratio_s = "" if math.isnan(ratio) else f"{ratio:.1f}x {'faster' if better == 'higher' else 'smaller'}"
        ref_s = "" if math.isnan(ref) else f"{ref:g}"
        print(f"| {figure} | {ours:.1f} | {ref_s} | {ratio_s} | {target} |")
    print("\n| preset | kernels | training scenes/s, batch 32 | training peak RSS MB | batch 1 p50 ms "
          "| batch 1 p90 ms | batch 32 ms | torch.compile s / compiled batch 1 p50 ms |")
    print("|---|---|---|---|---|---|---|---|")
    auto = [r for r in model_rows if r["name"] in BACKEND_PRESETS]
    for r in sorted(side + auto, key=lambda r: (r["name"], r["kernels"])):
        comp = f"{r['compile_s']:.1f} / {r['compiled_p50']:.1f}" if "compile_s" in r else ""
        print(f"| {r['name']} | {r['kernels']} | {r['train']:.1f} | {r['rss']:.0f} | {r['p50']:.1f} "
              f"| {r['p90']:.1f} | {r['b32']:.0f} | {comp} |")
    for r in data_rows:
        print(f"\n{r['dataset'].upper()} processing, 1 worker, e2e scenes/s of each run: "
              f"{', '.join(f'{x:.1f}' for x in r['e2e1_all'])}", end="")
    latency_bench.main(["--iters", str(args.latency_iters)])
    print("\n\nreferences: LaneGCN (AV1 processing, training, inference, 700 MB city map), QCNet (AV2 "
          "processing), HiVT/QCNet (192 KB per scene); 2-core CPU, 2 threads, torch 2.13 CPU")


if __name__ == "__main__":
    main()
