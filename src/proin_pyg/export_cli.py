"""``proin export``: a checkpoint as ONNX, checked against torch before it is reported written.

    proin export --ckpt model.ckpt --out model.onnx [--opset 18]
    proin export --ckpt model.ckpt --out model.onnx --scenes data/argoverse1/val/data \
        --map-dir data/argoverse1/map_files

The checkpoint is read as by every other command (``ProInModule.load``: weights only, registered
classes only) and its network exported with the reference layers. Writes ``model.onnx`` and, beside
it, ``model.json`` (inputs: names, order, dtypes, symbolic shapes; relation order; T, F, K, H;
the outputs' frame; the project version; the check's results). Node and edge counts are dynamic.

The check runs onnxruntime and torch on two batches of different sizes, a one-agent scene and a
scene without left/right lane edges, built from scenes of the checkpoint's format: generated ones
(:mod:`proin_pyg.data.synthetic`) or those of ``--scenes DIR`` (AV1 CSV files with ``--map-dir``,
or AV2 scenario folders). It fails (exit 1) above 1e-3 m in ``traj`` or 1e-4 in ``prob``.
Needs the optional packages: ``pip install -e ".[export]"``.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
from pathlib import Path

import torch
from torch_geometric.data import Batch

from proin_pyg.data import InteractionGraph
from proin_pyg.data.scene import ScenarioGraph

#: the check's limits: max |Δ| of traj (metres) and of prob
TRAJ_TOL, PROB_TOL = 1e-3, 1e-4
_NEEDED = ("onnx", "onnxruntime", "onnxscript")


def missing_packages() -> list[str]:
    """The optional export packages that are not installed (none imported)."""
    return [name for name in _NEEDED if importlib.util.find_spec(name) is None]


def scene_paths(folder: Path) -> list[Path]:
    """The scenarios in ``folder``: its AV1 CSV files, else its AV2 scenario folders (sorted)."""
    csvs = sorted(folder.glob("*.csv"))
    return csvs or sorted(p for p in folder.iterdir()
                          if p.is_dir() and next(p.glob("scenario_*.parquet"), None))


def generated_scenes(fmt: str, folder: Path, count: int = 4) -> tuple[list[Path], Path | None]:
    """``count`` generated scenarios of ``fmt`` written under ``folder``: (paths, AV1 map folder)."""
    from proin_pyg.data.synthetic import generate

    generate(fmt, folder, count, seed=0, splits={"train": 1.0})
    return scene_paths(folder / "train" / ("data" if fmt == "av1" else "")), \
        (folder / "map_files" if fmt == "av1" else None)


def without(scene: ScenarioGraph, relations: tuple[str, ...] = ("left", "right")) -> ScenarioGraph:
    """A copy of ``scene`` without its lane edges of ``relations``."""
    out = scene.clone()
    for rel in relations:
        if ("lane", rel, "lane") in out.edge_types:
            del out["lane", rel, "lane"]
    return out


def one_agent(scene: ScenarioGraph) -> ScenarioGraph:
    """``scene`` reduced to its focal agent (its edges with it)."""
    focal = scene["agent"].is_focal.nonzero().flatten()[:1]
    return scene.subgraph({"agent": focal if focal.numel() else torch.tensor([0])})


def check_batches(scenes: list[ScenarioGraph]) -> dict[str, Batch]:
    """The check's batches: two of different sizes, a one-agent scene, an absent relation."""
    if len(scenes) < 3:
        raise ValueError(f"the check needs at least 3 scenes, got {len(scenes)}")
    return {"batch of 2": Batch.from_data_list(scenes[:2]),
            f"batch of {len(scenes)}": Batch.from_data_list(scenes),
            "one agent": Batch.from_data_list([one_agent(scenes[0])]),
            "no left/right edges": Batch.from_data_list([without(scenes[-1])])}


def main_export(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="proin export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="checkpoint written by proin/lightning fit")
    parser.add_argument("--out", required=True, help="the .onnx file (model.json is written beside it)")
    parser.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    parser.add_argument("--scenes", default=None,
                        help="folder of AV1 CSVs or AV2 scenario folders to check on (default: generated)")
    parser.add_argument("--map-dir", default=None, help="AV1 map_files folder for --scenes")
    parser.add_argument("--num-scenes", type=int, default=4, help="scenes the check uses (≥ 3)")
    args = parser.parse_args(argv)
    missing = missing_packages()
    if missing:
        from proin_pyg.export import INSTALL_HINT

        print(f"{INSTALL_HINT} (missing: {', '.join(missing)})", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.suffix != ".onnx":
        parser.error(f"--out {out}: expected a file name ending in .onnx")
    from proin_pyg.export import compare, export_onnx, write_description
    from proin_pyg.forecast import load_scenario, network_format
    from proin_pyg.module import ProInModule
    from proin_pyg.nn.kernels import set_backend

    module = ProInModule.load(args.ckpt)
    model = set_backend(module.model, "reference").eval()
    net_args = dict(getattr(model, "init_args", {}))
    transform = InteractionGraph()
    with tempfile.TemporaryDirectory() as tmp:
        if args.scenes:
            paths, map_dir = scene_paths(Path(args.scenes)), args.map_dir
        else:
            fmt = network_format(net_args)
            if fmt is None:
                parser.error(f"{args.ckpt}: no generated format fits this network; give --scenes DIR")
            paths, map_dir = generated_scenes(fmt, Path(tmp) / "scenes", max(3, args.num_scenes))
        paths = paths[:max(3, args.num_scenes)]
        scenes = [transform(load_scenario(p, map_dir, net_args, args.ckpt)) for p in paths]
    batches = check_batches(scenes)
    out.parent.mkdir(parents=True, exist_ok=True)
    description = export_onnx(model, batches["batch of 2"], out, args.opset)
    results = compare(out, model, batches)
    description["check"] = {"traj_tolerance_m": TRAJ_TOL, "prob_tolerance": PROB_TOL,
                            "scenes": args.scenes or "generated", "results": results}
    write_description(description, out.with_suffix(".json"))
    width = max(len(name) for name in results)
    for name, r in results.items():
        print(f"  {name:<{width}}  {r['agents']:4d} agents  traj max |Δ| {r['traj']:.2e} m"
              f"  prob max |Δ| {r['prob']:.2e}")
    bad = [name for name, r in results.items() if not (r["traj"] <= TRAJ_TOL and r["prob"] <= PROB_TOL)]
    if bad:
        print(f"proin export: onnxruntime differs from torch on {', '.join(bad)} (limits {TRAJ_TOL} m, "
              f"{PROB_TOL}); {out} is not to be trusted", file=sys.stderr)
        return 1
    print(f"wrote {out} and {out.with_suffix('.json')} (onnxruntime equals torch on {len(results)} checks)")
    return 0
