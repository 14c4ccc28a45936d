"""Forecasting quality: constant velocity vs one-stage (Table I row 1) vs full ProIn (row 6).

    python bench/quality.py                 # generated AV1 scenes, the demo schedule (conf/demo.yaml)
    python bench/quality.py --real          # the 2,800 + 500 real AV1 sequences of argoverse1-3k

Prints one table of focal-agent metrics on the validation split (official AV1 definitions, K = 6
and K = 1). ``--real`` unpacks ``../shared/data/argoverse1-3k.tar.xz`` once into the cache folder
(``--cache``, default ``data/bench``) and uses the map files of ``../shared/data/argoverse1``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tarfile
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
import yaml

from proin_pyg.baselines import ConstantVelocity
from proin_pyg.data import ScenarioDataModule
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.execution import Execution
from proin_pyg.files import remove_stale_temporaries, temporary_name
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PROIN_SHARED_DATA", REPO.parent / "shared" / "data"))
COLUMNS = ["minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6", "minADE_1", "minFDE_1"]


def demo_config() -> dict[str, Any]:
    return yaml.safe_load((REPO / "conf" / "demo.yaml").read_text())


def real_root(cache: Path) -> Path:
    """``cache/argoverse1-3k``, unpacked from the shared tarball if it is not there yet: into a
    temporary folder beside it (:func:`proin_pyg.files.temporary_name`) that is renamed onto it
    once complete, so a killed unpacking never leaves a partial folder that looks complete."""
    root = cache / "argoverse1-3k"
    if root.exists() and not (root / "val" / "data").is_dir():
        raise FileExistsError(f"{root} exists without val/data (an incomplete unpacking, or another folder): "
                              "remove it to unpack the shared argoverse1-3k.tar.xz there")
    if not root.exists():
        cache.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(cache, folders=(root.name,))
        print(f"unpacking {SHARED / 'argoverse1-3k.tar.xz'} into {cache} ...")
        tmp = temporary_name(root)
        tmp.mkdir()
        try:
            with tarfile.open(SHARED / "argoverse1-3k.tar.xz") as tar:
                tar.extractall(tmp, filter="data")
            os.replace(tmp / root.name, root)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def datamodule(args: argparse.Namespace, cfg: dict[str, Any]) -> pl.LightningDataModule:
    common = dict(batch_size=args.batch_size, num_workers=args.workers, process_workers=2,
                  train_split="train", val_split="val", test_split="val", predict_split=None)
    if args.real:
        return ScenarioDataModule(dataset_class="Argoverse1Dataset", root=str(real_root(args.cache)),
                                  map_dir=str(SHARED / "argoverse1" / "map_files"), **common)
    data = cfg["data"]["init_args"]
    return GeneratedDataModule(format="av1", root=str(args.cache / "synthetic-av1"),
                               num_scenes=data["num_scenes"], seed=data["seed"], **common)


def network(cfg: dict[str, Any], args: argparse.Namespace, **switches: bool) -> ProIn:
    init = dict(cfg["model"]["init_args"]["model"]["init_args"])
    if args.hidden:
        init["hidden"] = args.hidden
    for item in args.model_arg:
        name, _, value = item.partition("=")
        init[name] = yaml.safe_load(value)
    return Execution(**(cfg.get("execution") or {})).apply(ProIn(**init, **switches))


def evaluate(module: ProInModule, dm: pl.LightningDataModule, epochs: int, args: argparse.Namespace
             ) -> tuple[dict[str, float], float]:
    trainer = pl.Trainer(accelerator="auto", devices=1, max_epochs=epochs, logger=False,
                         enable_checkpointing=False, enable_model_summary=False,
                         default_root_dir=str(args.cache / "runs"), num_sanity_val_steps=0,
                         limit_val_batches=0 if epochs else 1.0, precision=args.precision)
    start = time.perf_counter()
    if epochs:
        trainer.fit(module, datamodule=dm)
    elapsed = time.perf_counter() - start
    trainer = pl.Trainer(accelerator="auto", devices=1, logger=False, enable_model_summary=False,
                         precision=args.precision)
    metrics = trainer.validate(module, datamodule=dm, verbose=False)[0]
    return {k.removeprefix("val_"): float(v) for k, v in metrics.items()}, elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", action="store_true", help="train/validate on the real argoverse1-3k set")
    parser.add_argument("--epochs", type=int, default=None, help="default: the demo's max_epochs")
    parser.add_argument("--stage2-start", type=int, default=None, help="default: the demo's")
    parser.add_argument("--hidden", type=int, default=None, help="default: the demo's")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the demo's")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=REPO / "data" / "bench")
    parser.add_argument("--variants", default="cv,one_stage,full")
    parser.add_argument("--seeds", default="0", help="comma-separated; one training run per seed")
    parser.add_argument("--model-arg", action="append", default=[], metavar="NAME=YAML",
                        help="extra ProIn argument for both networks, e.g. zero_init_residual=true")
    parser.add_argument("--precision", default="32-true",
                        help="Lightning precision of training and validation, e.g. bf16-mixed")
    parser.add_argument("--matmul-precision", default="highest", choices=["highest", "high", "medium"],
                        help="torch.set_float32_matmul_precision (proin_pyg.precision.MatmulPrecision)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision(args.matmul_precision)
    cfg = demo_config()
    args.batch_size = args.batch_size or cfg["data"]["init_args"]["batch_size"]
    epochs = args.epochs or cfg["trainer"]["max_epochs"]
    module_args = dict(cfg["model"]["init_args"])
    module_args.pop("model")
    if args.stage2_start is not None:
        module_args["stage2_start_epoch"] = args.stage2_start
    if args.epochs and args.epochs != cfg["trainer"]["max_epochs"]:
        lr = module_args["lr_schedule"][0][1]
        module_args["lr_schedule"] = [[0, lr], [max(epochs - 1, 1), lr / 10]]
    dm = datamodule(args, cfg)
    seeds = [int(x) for x in args.seeds.split(",")]
    rows: list[tuple[str, dict[str, float], float]] = []
    for name in args.variants.split(","):
        runs = []
        for seed in [0] if name == "cv" else seeds:
            pl.seed_everything(seed, verbose=False)
            if name == "cv":
                module = ProInModule(ConstantVelocity(future_steps=30), **module_args)
                runs.append(evaluate(module, dm, 0, args))
            else:
                switches = dict(use_m2a_s=False, use_m2a_m=False) if name == "one_stage" else {}
                module = ProInModule(network(cfg, args, **switches), **module_args)
                runs.append(evaluate(module, dm, epochs, args))
            label = name if len(runs) == 1 and (name == "cv" or len(seeds) == 1) else f"{name} s{seed}"
            rows.append((label, *runs[-1]))
            print(f"{label}: " + ", ".join(f"{c} {runs[-1][0].get(c, float('nan')):.3f}" for c in COLUMNS),
                  flush=True)
        if len(runs) > 1:
            mean = {c: sum(r[0][c] for r in runs) / len(runs) for c in COLUMNS}
            rows.append((f"{name} mean of {len(runs)}", mean, sum(r[1] for r in runs) / len(runs)))
    data = "real AV1 (argoverse1-3k val, 500)" if args.real else "generated AV1 (val split)"
    extra = f", model args {' '.join(args.model_arg)}" if args.model_arg else ""
    extra += f", precision {args.precision}" if args.precision != "32-true" else ""
    extra += f", float32 matmul precision {args.matmul_precision}" if args.matmul_precision != "highest" else ""
    print(f"\n{data}; {epochs} epochs, stage 2 from epoch {module_args.get('stage2_start_epoch')}, "
          f"batch {args.batch_size}, {args.threads} threads, seeds {args.seeds}{extra}")
    print("| method | " + " | ".join(COLUMNS) + " | train s |")
    print("|---" * (len(COLUMNS) + 2) + "|")
    for name, metrics, secs in rows:
        print(f"| {name} | " + " | ".join(f"{metrics.get(c, float('nan')):.3f}" for c in COLUMNS)
              + f" | {secs:.0f} |")
    cv = {n: m for n, m, _ in rows}.get("cv")
    if cv:
        for name, metrics, _ in rows:
            if name != "cv" and (len(seeds) == 1 or "mean" in name):
                print(f"{name}: minFDE_6 / CV FDE = {metrics['minFDE_6'] / cv['minFDE_1']:.3f}")

if __name__ == "__main__":
    main()
