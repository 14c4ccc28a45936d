"""Each hydra head of a self-ensemble checkpoint alone, against their k-means ensemble (§IV-D).

    python bench/ensemble_heads.py runs/issue16-3k/ensemble/seed0/checkpoints/last.ckpt [--split val]

Rebuilds the checkpoint's network and data module (its stored hyper-parameters: root, map folder,
radii), runs the split once without augmentation, and prints the official metrics (proin_pyg.metrics)
of the focal agents for: every head h alone (its K forecasts), the mean over heads, the k-means
ensemble of the H·K forecasts into K (endpoint features, as ``test`` scores it, and trajectory
features), and the oracle minFDE over all H·K forecasts (a floor no clustering into K can beat).
Tells whether an ensemble that trails one head loses in its heads or in the clustering.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Sequence

import torch
from torch import Tensor

from proin_pyg.checkpoint import read_checkpoint
from proin_pyg.data.datamodule import ScenarioDataModule
from proin_pyg.ensemble import ensemble_heads, flatten_heads
from proin_pyg.metrics import forecasting_metrics
from proin_pyg.module import ProInModule, focal_predictions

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


def format_rows(results: dict[str, dict[str, float]]) -> str:
    lines = ["| forecasts | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 1) + "|"]
    heads = [r for r in results if r.startswith("head ")]
    rows = dict(results)
    if heads:
        rows = {**{h: results[h] for h in heads},
                "mean of the heads": {key: statistics.mean(results[h][key] for h in heads) for key in KEYS},
                **{r: v for r, v in results.items() if r not in heads}}
    for row, values in rows.items():
        lines.append(f"| {row} | " + " | ".join(f"{values[key]:.3f}" for key in KEYS) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a last.ckpt of a run with num_heads > 1")
    ap.add_argument("--split", default="val", help="the split to score (val)")
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args(argv)
    module = ProInModule.load(args.checkpoint)
    hp = read_checkpoint(args.checkpoint, require=("datamodule_hyper_parameters",))
    data_args = {k: v for k, v in hp["datamodule_hyper_parameters"].items() if not k.startswith("_")}
    data_args.update(train_split=None, test_split=None, predict_split=None, val_split=args.split,
                     batch_size=args.batch_size, num_workers=0, val_subset=None)
    data = ScenarioDataModule(**data_args)
    data.setup("validate")
    print(format_rows(evaluate(module, data.val_dataloader())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
