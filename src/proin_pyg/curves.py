"""Learning curves of training runs: validation metrics per epoch, and where each curve settles.

    proin curve bench/results/issue26-3k-curve/curve/seed0 bench/results/issue26-3k/offsets/seed0 \
        [--metrics val_minFDE_6,val_brier_minFDE_6] [--within 0.05] [--out curve.md]

A run folder is what ``proin table`` (or any ``proin fit`` with the CSV logger) leaves: its
``logs/version_*/metrics.csv`` files, one per start of the run (a resumed run adds a version).
The versions are read in order and a later row for an epoch replaces an earlier one (a run killed
mid-epoch and resumed repeats that epoch's validation). The table has one row per epoch and one
column per run and metric. Under it, per run and metric: the final value and the *settling epoch*,
the first epoch from which every later value lies within ``--within`` (0.05 m by default) of the
final one, and the last epoch's change, which says whether the curve still falls at the end.
"""
from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from proin_pyg.files import atomic_write_text

#: the metrics a curve shows by default (what eq:reg and eq:cls move most)
METRICS = ("val_minFDE_6", "val_brier_minFDE_6")

Curve = dict[int, dict[str, float]]


def _version(path: Path) -> int:
    match = re.fullmatch(r"version_(\d+)", path.parent.name)
    return int(match.group(1)) if match else -1


def read_curve(run_dir: Path) -> Curve:
    """epoch -> {metric: value} over a run's ``logs/version_*/metrics.csv`` (later versions win).

    Raises ``FileNotFoundError`` naming the folder when it holds no metrics file, and
    ``ValueError`` naming the file when a row's epoch is not an integer."""
    files = sorted(Path(run_dir).glob("logs/version_*/metrics.csv"), key=_version)
    if not files:
        raise FileNotFoundError(f"{run_dir}: no logs/version_*/metrics.csv (not a run folder?)")
    curve: Curve = {}
    for path in files:
        with path.open(newline="") as handle:
            for line, row in enumerate(csv.DictReader(handle), start=2):
                try:
                    epoch = int(float(row.get("epoch") or "nan"))
                except ValueError:
                    raise ValueError(f"{path}:{line}: epoch {row.get('epoch')!r} is not a number") from None
                values = {k: float(v) for k, v in row.items() if k.startswith("val_") and v not in ("", None)}
                if values:
                    curve.setdefault(epoch, {}).update(values)
    return curve


def settling_epoch(values: Mapping[int, float], within: float) -> int | None:
    """The first epoch from which every later value lies within ``within`` of the last epoch's.

    ``values``: epoch -> value (non-finite values never count as settled). ``None`` when empty."""
    if not values:
        return None
    epochs = sorted(values)
    final = values[epochs[-1]]
    settled = epochs[-1]
    for epoch in reversed(epochs):
        value = values[epoch]
        if not (math.isfinite(value) and abs(value - final) <= within):
            break
        settled = epoch
    return settled


def format_curves(curves: Mapping[str, Curve], metrics: Sequence[str] = METRICS,
                  within: float = 0.05) -> str:
    """A markdown table (epoch x run x metric) and each curve's final value and settling epoch."""
    epochs = sorted({e for curve in curves.values() for e in curve})
    head = ["epoch"] + [f"{label} {m}" for label in curves for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for epoch in epochs:
        cells = [str(epoch)]
        for curve in curves.values():
            for metric in metrics:
                value = curve.get(epoch, {}).get(metric)
                cells.append("" if value is None else f"{value:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"| run | metric | epochs | final | settled (within {within:g} of final) from epoch | "
              "last epoch's change |", "|---|---|---|---|---|---|"]
    for label, curve in curves.items():
        for metric in metrics:
            values = {e: row[metric] for e, row in curve.items() if metric in row}
            if not values:
                lines.append(f"| {label} | {metric} | 0 | — | — | — |")
                continue
            ordered = sorted(values)
            change = values[ordered[-1]] - values[ordered[-2]] if len(ordered) > 1 else float("nan")
            lines.append(f"| {label} | {metric} | {len(values)} | {values[ordered[-1]]:.3f} | "
                         f"{settling_epoch(values, within)} | {change:+.3f} |")
    return "\n".join(lines) + "\n"


def _label(run_dir: Path) -> str:
    """``row/seedS`` for a ``proin table`` run folder, else the folder's name."""
    run_dir = Path(run_dir)
    return f"{run_dir.parent.name}/{run_dir.name}" if run_dir.name.startswith("seed") else run_dir.name


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="proin curve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (with logs/version_*/metrics.csv)")
    ap.add_argument("--metrics", default=",".join(METRICS), help="comma-separated val_* metrics")
    ap.add_argument("--within", type=float, default=0.05, help="settling tolerance, in the metric's unit")
    ap.add_argument("--out", type=Path, default=None, help="also write the table there (markdown)")
    args = ap.parse_args(list(sys.argv[1:] if argv is None else argv))
    curves = {_label(run): read_curve(run) for run in args.runs}
    text = format_curves(curves, [m for m in args.metrics.split(",") if m], args.within)
    print(text, end="")
    if args.out is not None:
        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
