"""``proin plot``: draw a checkpoint's forecasts and M2A attention maps (Fig. 4) for dataset scenes.

    proin plot --ckpt model.ckpt --dataset av1 --root data/argoverse1 --split val --num 4 --out plots/

Writes ``<scenario_id>.png`` (lanes, histories, ground truth, the K forecasts shaded by probability,
the lanes M2A_m attends to emphasised) and ``<scenario_id>_attention.png`` (the focal agent's
attention over lane nodes in M2A_e, M2A_s and, for its most probable mode, M2A_m; one colour scale).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torch_geometric.loader import DataLoader

from proin_pyg.data import InteractionGraph, resolve_dataset_class
from proin_pyg.files import output_file
from proin_pyg.module import ProInModule
from proin_pyg.viz import network_outputs, plot_scene_outputs, scene_outputs


def _at_least_one(text: str) -> int:
    """argparse type: an integer >= 1 (a count of scenes)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def main_plot(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="proin plot", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--dataset", default="av1", help="av1, av2 or a dotted dataset class")
    parser.add_argument("--root", required=True, help="dataset root (official layout)")
    parser.add_argument("--map-dir", default=None, help="AV1 maps (default: ROOT/map_files)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--num", type=_at_least_one, default=4, help="number of scenes (>= 1)")
    parser.add_argument("--out", default="plots")
    parser.add_argument("--processed-root", default=None,
                        help="folder for processed files (default ROOT/processed; for a read-only ROOT)")
    args = parser.parse_args(argv)
    module = ProInModule.load(args.ckpt)
    net_args = getattr(module.model, "init_args", {})
    cls = resolve_dataset_class(args.dataset)
    kwargs = dict(root=args.root, split=args.split, subset=args.num, dilations=net_args.get("dilations"),
                  transform=InteractionGraph(), processed_root=args.processed_root)
    if args.map_dir:
        kwargs["map_dir"] = args.map_dir
    dataset = cls(**kwargs)
    batch = next(iter(DataLoader(dataset, batch_size=args.num)))
    out = network_outputs(module.model, batch)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, item in enumerate(scene_outputs(batch, out, args.num)):
        sid, source = item["data"].scenario_id, dataset.raw_path(i)
        png = output_file(out_dir, sid, ".png", source)
        plot_scene_outputs(item, png, output_file(out_dir, sid, "_attention.png", source))
        print(f"wrote {png}")
    return 0
