"""onnxruntime time per layer, PyG's scatter sums against the index_add_ sums (docs/export.md).

    python bench/export_layers.py [--hidden 32 128] [--scene data/.../2645.csv --map-dir ...]

Each layer of one AV1 scene (its own edges and sizes) is exported alone at opset 18 twice: with
PyG's ``MessagePassing.aggregate`` and ``torch_geometric.utils.softmax`` (ONNX ScatterElements) and
with the layers' ``index_add_`` sums (ScatterND). 1 thread; the two files' runs interleaved, 100
each after 5 warm-ups; min (median) ms.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn
from torch.export import Dim

SHARED = Path(os.environ.get("PROIN_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@contextmanager
def pyg_sums():
    """The layers with PyG's own sum aggregation and softmax (the code before issue 25)."""
    from torch_geometric.nn import MessagePassing
    from torch_geometric.utils import softmax

    import proin_pyg.nn.interaction as interaction
    from proin_pyg.nn import InteractionConv, LaneConv

    saved = InteractionConv.aggregate, LaneConv.aggregate, interaction.segment_softmax
    InteractionConv.aggregate = LaneConv.aggregate = MessagePassing.aggregate
    interaction.segment_softmax = lambda src, index, n: softmax(src, index, None, n)
    try:
        yield
    finally:
        InteractionConv.aggregate, LaneConv.aggregate, interaction.segment_softmax = saved


def session(module: nn.Module, args: tuple, dims: tuple, path: Path) -> tuple:
    """(onnxruntime session with 1 thread, its feeds) of ``module`` exported at opset 18."""
    import onnxruntime as ort

    from proin_pyg.export import translations

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=True, opset_version=18, dynamic_shapes=dims,
                          verbose=False, custom_translation_table=translations())
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return sess, {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args)}


def interleaved_ms(sessions: list[tuple], runs: int) -> list[tuple[float, float]]:
    """(min, median) ms of each session, their runs interleaved (a busy CPU slows them alike)."""
    times: list[list[float]] = [[] for _ in sessions]
    for r in range(runs + 5):
        for i, (sess, feeds) in enumerate(sessions):
            t = time.perf_counter()
            sess.run(None, feeds)
            if r >= 5:
                times[i].append((time.perf_counter() - t) * 1e3)
    return [(min(t), sorted(t)[len(t) // 2]) for t in times]


class Block(nn.Module):
    def __init__(self, block: nn.Module, copies: int) -> None:
        super().__init__()
        self.block, self.copies = block, copies

    def forward(self, x_src, x_dst, ei, attr):
        return self.block(x_src, x_dst, ei, attr, False, self.copies)[0]


def layers(hidden: int, scene) -> dict[str, tuple[nn.Module, tuple, tuple]]:
    from proin_pyg.export import onnx_inputs
    from proin_pyg.nn import InteractionBlock, LaneConv
    from proin_pyg.nn.laneconv import concat_relations, lane_relations

    torch.manual_seed(0)
    rels = lane_relations([1, 2, 4])
    inp = onnx_inputs(scene, rels)
    n, l_, k = inp["agent_x"].size(0), inp["lane_x"].size(0), 6
    a, m = torch.randn(n, hidden), torch.randn(l_, hidden)
    ei, et = concat_relations([inp[f"lane_{r}"] for r in rels])
    N, L, E = Dim("N"), Dim("L"), Dim("E")
    edge = ({1: E}, {0: E})
    out = {"LaneConv (one layer)": (LaneConv(hidden, len(rels)), (m, ei, et), ({0: L}, {1: E}, {0: E}))}
    for name, (src, dst, key, sd) in {"M2A_e / M2A_s (lane->agent)": (m, a, "l2a", (L, N)),
                                      "A2L fusion (agent->lane)": (a, m, "a2l", (N, L)),
                                      "A2A (agent->agent)": (a, a, "a2a", (N, N))}.items():
        block = Block(InteractionBlock(1, hidden, hidden, hidden), 1)
        out[name] = (block, (src, dst.clone(), inp[f"{key}_index"], inp[f"{key}_attr"]),
                     ({0: sd[0]}, {0: sd[1]}, *edge) if key != "a2a" else ({0: N}, {0: N}, *edge))
    block = Block(InteractionBlock(1, hidden, hidden, hidden), k)
    modes = torch.randn(n * k, hidden)
    out["M2A_m (lane->mode, K copies)"] = (block, (m, modes, inp["l2a_index"], inp["l2a_attr"]),
                                           ({0: L}, {0: Dim("NK")}, *edge))
    return out


def main() -> None:
    from torch_geometric.data import Batch

    from proin_pyg.data import InteractionGraph
    from proin_pyg.forecast import load_scenario

    parser = argparse.ArgumentParser()
    parser.add_argument("--hidden", type=int, nargs="+", default=[32, 128])
    parser.add_argument("--scene",
                        default=str(SHARED / "argoverse1" / "forecasting_sample" / "data" / "2645.csv"))
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--map-dir", default=str(SHARED / "argoverse1" / "map_files"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    scene = Batch.from_data_list([InteractionGraph()(load_scenario(args.scene, args.map_dir, {}))])
    print(f"one AV1 scene: {scene['agent'].num_nodes} agents, {scene['lane'].num_nodes} lanes; "
          "onnxruntime, 1 thread, min (median) ms")
    print("| layer | hidden | PyG scatter (ScatterElements) | index_add_ (ScatterND) |")
    print("|---|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for hidden in args.hidden:
            totals = [0.0, 0.0]
            for name, (module, margs, dims) in layers(hidden, scene).items():
                module.eval()
                with pyg_sums():
                    old = session(module, margs, dims, Path(tmp) / "a.onnx")
                new = session(module, margs, dims, Path(tmp) / "b.onnx")
                (b_min, b_med), (a_min, a_med) = interleaved_ms([old, new], args.runs)
                totals[0] += b_min
                totals[1] += a_min
                print(f"| {name} | {hidden} | {b_min:.2f} ({b_med:.2f}) | {a_min:.2f} ({a_med:.2f}) |",
                      flush=True)
            print(f"| sum of the rows | {hidden} | {totals[0]:.2f} | {totals[1]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
