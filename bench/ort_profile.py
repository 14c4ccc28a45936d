"""Where onnxruntime spends its time on the exported network (issue 25), beside torch eager.

    python bench/ort_profile.py [--preset AV2] [--iters 20] [--top 25] [--keep DIR] [--pyg-max]

One real scene of the preset (bench/latency.py's), hidden 128, batch 1, the exported reference
model in onnxruntime with 1 intra-op thread and ``SessionOptions.enable_profiling``; the profile's
JSON (one event per node run) summed by op type and by node name, per call (mean over ``--iters``
calls after 3 warm-ups). Beside it torch eager with the reference layers per stage (bench/latency.py's
forward hooks, CPU ms of the calling thread, 1 torch thread). ``--pyg-max`` exports the softmax
maximum as before (PyG's ``scatter(reduce="max")``: two ScatterElements), not as ScatterND max.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import latency  # noqa: E402
import model as model_bench  # noqa: E402


def ort_profile(path: Path, feeds: dict, iters: int, warmup: int = 3) -> list[dict]:
    """The node events ("cat": "Node", "dur" in µs) of ``iters`` profiled runs of ``path``."""
    import onnxruntime as ort

    from proin_pyg import export

    options = ort.SessionOptions()
    options.intra_op_num_threads = export.ORT_THREADS
    options.enable_profiling = True
    options.profile_file_prefix = str(path.with_suffix(""))
    sess = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    for _ in range(warmup + iters):
        sess.run(list(export.OUTPUTS), feeds)
    events = json.loads(Path(sess.end_profiling()).read_text())
    runs = [e for e in events if e.get("name") == "model_run"]
    start = runs[warmup]["ts"] if len(runs) > warmup else 0  # drop the warm-up runs' nodes
    return [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")
            and e["ts"] >= start], [e["dur"] / 1e3 for e in runs[warmup:]]


def summed(events: list[dict], key: str, iters: int) -> list[tuple[str, float, int]]:
    """(key, ms per call, nodes) sorted by time: key "op" (op type) or "node" (node name)."""
    ms: dict[str, float] = defaultdict(float)
    nodes: dict[str, set] = defaultdict(set)
    for e in events:
        name = e["name"][: -len("_kernel_time")]
        k = e["args"].get("op_name", "?") if key == "op" else name
        ms[k] += e["dur"] / 1e3 / iters
        nodes[k].add(name)
    return sorted(((k, v, len(nodes[k])) for k, v in ms.items()), key=lambda r: -r[1])


def shapes(events: list[dict]) -> dict[str, str]:
    """Node name -> its input shapes, from the profile's events."""
    out = {}
    for e in events:
        args = e["args"]
        dims = [list(d.values())[0] for d in args.get("input_type_shape", [])]
        out[e["name"][: -len("_kernel_time")]] = " ".join("x".join(map(str, d)) for d in dims)
    return out


def node_stages(path: Path) -> dict[str, str]:
    """ONNX node name -> its :data:`latency.STAGE_ROWS` label, from the exporter's name scopes
    (``pkg.torch.onnx.name_scopes``: the module path of the node); "rest" outside every stage."""
    import ast

    import onnx

    out = {}
    for node in onnx.load(str(path), load_external_data=False).graph.node:
        meta = {p.key: p.value for p in node.metadata_props}
        scopes = ast.literal_eval(meta.get("pkg.torch.onnx.name_scopes", "[]"))
        out[node.name] = next((label for label, paths in latency.STAGE_ROWS for prefix in paths
                               if any(sc == f"model.{prefix}" for sc in scopes)), "rest")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=list(latency.PRESETS), default="AV2")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--pyg-max", action="store_true", help="the softmax maximum as PyG exports it")
    ap.add_argument("--keep", type=Path, default=None, help="keep the .onnx and profile JSON here")
    args = ap.parse_args(argv)
    from proin_pyg import export

    torch.set_num_threads(1)
    net = latency.PRESETS[args.preset]
    scene = latency.one_scene(args.preset)
    torch.manual_seed(0)
    ref = model_bench.build(net, "reference").eval()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{args.preset}.onnx"
        if path.exists():  # --keep names a folder of the user's: never write over a file there
            raise SystemExit(f"{path} exists; --keep a folder without it")
        from proin_pyg.nn import sums

        saved = sums.index_max
        if args.pyg_max:
            from torch_geometric.utils import scatter

            sums.index_max = lambda s, i, n: scatter(s, i, 0, dim_size=n, reduce="max")
        try:
            export.export_onnx(copy.deepcopy(ref), scene, path)
        finally:
            sums.index_max = saved
        names = {i.name for i in export.ort_session(path).get_inputs()}
        feeds = {k: v.numpy() for k, v in export.onnx_inputs(scene, ref.relations).items() if k in names}
        events, runs = ort_profile(path, feeds, args.iters)
        stage_of = node_stages(path)
    stages = latency.profile({"reference": ref}, scene, args.iters)["reference"]
    node_sum = sum(e["dur"] for e in events) / 1e3 / args.iters
    print(f"{args.preset}: {scene['agent'].num_nodes} agents, {scene['lane'].num_nodes} lanes, "
          f"{scene['lane', 'to', 'agent'].edge_index.size(1)} l2a edges; hidden 128, batch 1, "
          f"{args.iters} calls; onnxruntime 1 thread: model_run median {sorted(runs)[len(runs) // 2]:.1f} ms, "
          f"node kernels {node_sum:.1f} ms per call; torch eager reference (1 thread, CPU ms): "
          f"{stages['total']:.1f}")
    print("\nonnxruntime by op type (ms per call, share of node time, nodes)")
    print("| op | ms | share | nodes |\n|---|---:|---:|---:|")
    for op, ms, n in summed(events, "op", args.iters)[: args.top]:
        print(f"| {op} | {ms:.2f} | {100 * ms / node_sum:.1f}% | {n} |")
    print("\nonnxruntime by node (ms per call; input shapes)")
    print("| node | ms | inputs |\n|---|---:|---|")
    shape = shapes(events)
    for node, ms, _ in summed(events, "node", args.iters)[: args.top]:
        print(f"| {node} | {ms:.2f} | {shape[node]} |")
    ort_ms: dict[str, float] = defaultdict(float)
    for e in events:  # nodes onnxruntime made (fusions) have no scope: "rest"
        ort_ms[stage_of.get(e["name"][: -len("_kernel_time")], "rest")] += e["dur"] / 1e3 / args.iters
    ort_ms["total"] = node_sum
    print("\nper stage: onnxruntime node time (ms per call, wall) beside torch eager reference (CPU ms "
          "of the calling thread, median); shares of each total")
    print("| stage | onnxruntime ms | share | torch eager ms | share |\n|---|---:|---:|---:|---:|")
    for label in [lab for lab, _ in latency.STAGE_ROWS] + ["rest", "total"]:
        print(f"| {label} | {ort_ms[label]:.2f} | {100 * ort_ms[label] / node_sum:.0f}% | "
              f"{stages[label]:.2f} | {100 * stages[label] / stages['total']:.0f}% |")


if __name__ == "__main__":
    main()
