"""Each hydra head of a self-ensemble checkpoint alone, against their k-means ensemble (§IV-D).

    proin ensemble-heads runs/issue16-3k/ensemble/seed*/checkpoints/last.ckpt [--split val] [--json OUT]

Rebuilds the checkpoint's network and data module (its stored hyper-parameters: root, map folder,
radii), runs the split once without augmentation, and prints the official metrics (proin_pyg.metrics)
of the focal agents for: every head h alone (its K forecasts), the mean over heads, the k-means
ensemble of the H·K forecasts into K (endpoint features, as ``test`` scores it, and trajectory
features), and the oracle minFDE over all H·K forecasts (a floor no clustering into K can beat).
Tells whether an ensemble that trails one head loses in its heads or in the clustering.

Given several checkpoints (seeds), it prints each table, then the rows' mean ± std over them and the
paired difference of the two clusterings (trajectory minus endpoint, on the same heads: the
clustering is the only difference). ``--json OUT`` also writes every checkpoint's rows to OUT.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from proin_pyg.checkpoint_files import read_checkpoint
from proin_pyg.data.datamodule import ScenarioDataModule
from proin_pyg.ensemble import ensemble_heads, flatten_heads
from proin_pyg.files import atomic_write_text
from proin_pyg.forecasts import focal_predictions
from proin_pyg.metrics import forecasting_metrics
from proin_pyg.module import ProInModule

from proin_pyg.tables import paired_cells

KEYS = ("minADE", "minFDE", "MR", "brier-minFDE")


def _scores(traj: Tensor, prob: Tensor, y: Tensor, k: int) -> dict[str, Tensor]:
    """Per-sample minADE, minFDE, MR, brier-minFDE of ``traj [B, M, F, 2]`` keeping ``k``."""
    m = forecasting_metrics(traj, prob, y, k=k)
    return {key: m[name].float() for key, name in zip(KEYS, ("minADE", "minFDE", "MR", "brier_minFDE"))}


@torch.no_grad()
def evaluate(module: ProInModule, loader: Sequence) -> dict[str, dict[str, float]]:
    """{row: {metric: mean over the scored focal agents}}."""
    sums: dict[str, dict[str, list[Tensor]]] = {}

    def add(row: str, scores: dict[str, Tensor]) -> None:
        for key, value in scores.items():
            sums.setdefault(row, {}).setdefault(key, []).append(value)

    for batch in loader:
        out = module.model(batch)
        heads, _, k = out.prob.shape
        y = batch["agent"].y[batch["agent"].is_focal]
        valid = batch["agent"].y_valid[batch["agent"].is_focal].all(dim=1)
        for h in range(heads):
            traj, prob, _ = focal_predictions(batch, out.traj[h], out.prob[h])
            add(f"head {h}", _scores(traj[valid], prob[valid], y[valid], k))
        for features in ("endpoint", "trajectory"):
            traj, prob = ensemble_heads(out.traj, out.prob, num_modes=k, features=features)
            traj, prob, _ = focal_predictions(batch, traj, prob)
            add(f"k-means ({features})", _scores(traj[valid], prob[valid], y[valid], k))
        flat_t, flat_p = flatten_heads(out.traj, out.prob)
        traj, prob, _ = focal_predictions(batch, flat_t, flat_p)
        add(f"oracle over {heads * k}", _scores(traj[valid], prob[valid], y[valid], heads * k))
    return {row: {key: float(torch.cat(v).mean()) for key, v in d.items()} for row, d in sums.items()}


def with_head_summary(results: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """The rows with "mean of the heads" and "best head" (lowest minFDE) after the per-head rows."""
    heads = [r for r in results if r.startswith("head ")]
    if not heads:
        return dict(results)
    best = min(heads, key=lambda h: results[h]["minFDE"])
    return {**{h: results[h] for h in heads},
            "mean of the heads": {key: statistics.mean(results[h][key] for h in heads) for key in KEYS},
            "best head": results[best],
            **{r: v for r, v in results.items() if r not in heads}}


def format_rows(results: dict[str, dict[str, float]]) -> str:
    lines = ["| forecasts | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 1) + "|"]
    for row, values in with_head_summary(results).items():
        lines.append(f"| {row} | " + " | ".join(f"{values[key]:.3f}" for key in KEYS) + " |")
    return "\n".join(lines)


def format_summary(per_ckpt: Sequence[dict[str, dict[str, float]]]) -> str:
    """Mean ± std over checkpoints of the summary rows, and trajectory − endpoint paired by checkpoint."""
    tables = [with_head_summary(r) for r in per_ckpt]
    rows = [r for r in tables[0] if not r.startswith("head ") and all(r in t for t in tables)]

    def cell(values: list[float]) -> str:
        return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"

    lines = [f"Over {len(tables)} checkpoints (mean ± std):", "",
             "| forecasts | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 1) + "|"]
    for row in rows:
        lines.append(f"| {row} | " + " | ".join(cell([t[row][key] for t in tables]) for key in KEYS) + " |")
    lines += ["", "k-means (trajectory) minus k-means (endpoint), same heads (paired; negative is better):", "",
              "| metric | pairs | mean ± std | 95 % interval | detectable (80 % power) | verdict | per checkpoint |",
              "|---" * 7 + "|"]
    for key in KEYS:
        diffs = [t["k-means (trajectory)"][key] - t["k-means (endpoint)"][key] for t in tables]
        each = ", ".join(f"{d:+.3f}" for d in diffs)
        lines.append(f"| {key} | {len(diffs)} | " + " | ".join(paired_cells(diffs)) + f" | {each} |")
    return "\n".join(lines)


def _write_json(path: Path, payload: dict) -> None:
    """Whole or not at all (:func:`proin_pyg.files.atomic_write_text`)."""
    atomic_write_text(path, json.dumps(payload, indent=1) + "\n")


def score_checkpoint(checkpoint: str, split: str, batch_size: int) -> dict[str, dict[str, float]]:
    """The rows of one checkpoint on its own data module's ``split``."""
    module = ProInModule.load(checkpoint)
    hp = read_checkpoint(checkpoint, require=("datamodule_hyper_parameters",))
    data_args = {k: v for k, v in hp["datamodule_hyper_parameters"].items() if not k.startswith("_")}
    data_args.update(train_split=None, test_split=None, predict_split=None, val_split=split,
                     batch_size=batch_size, num_workers=0, val_subset=None)
    data = ScenarioDataModule(**data_args)
    data.setup("validate")
    return evaluate(module, data.val_dataloader())


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="last.ckpt files of runs with num_heads > 1 (one per seed)")
    ap.add_argument("--split", default="val", help="the split to score (val)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--json", type=Path, help="also write {checkpoint: {row: {metric: value}}} to this file")
    args = ap.parse_args(argv)
    per_ckpt = {}
    for checkpoint in args.checkpoints:
        per_ckpt[checkpoint] = score_checkpoint(checkpoint, args.split, args.batch_size)
        print(f"{checkpoint}:\n\n{format_rows(per_ckpt[checkpoint])}\n", flush=True)
    if len(per_ckpt) > 1:
        print(format_summary(list(per_ckpt.values())))
    if args.json:
        _write_json(args.json, per_ckpt)
    return 0


if __name__ == "__main__":
    sys.exit(main())
