"""``proin synth``: write a synthetic Argoverse-format dataset.

Example: ``proin synth --format av2 --out data/syn_av2 --scenes 2000 --seed 0``.
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence

from tqdm import tqdm

from . import FORMATS, check_args, generate


def _parse_splits(text: str) -> dict[str, float]:
    """``"train=0.8,val=0.1,test=0.1"`` -> ``{"train": 0.8, ...}``."""
    out = {}
    for part in text.split(","):
        name, _, value = part.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad split {part!r}: expected name=fraction, e.g. train=0.8,val=0.1,test=0.1") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``proin synth``."""
    p = argparse.ArgumentParser(prog="proin synth",
                                description="Generate synthetic Argoverse-format scenarios.")
    p.add_argument("--format", required=True, choices=FORMATS, help="output format")
    p.add_argument("--out", required=True, help="dataset root folder")
    p.add_argument("--scenes", type=int, required=True, help="total number of scenes")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (same seed, same bytes)")
    p.add_argument("--splits", type=_parse_splits, default=None,
                   help="split fractions, e.g. train=0.8,val=0.1,test=0.1 (default)")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--city-grid", type=int, default=14, help="junctions per side of the city grid")
    return p


def main_synth(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``proin synth``; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:  # before any work: one line saying what to set
        check_args(args.format, args.scenes, args.seed, args.splits, args.city_grid)
    except ValueError as err:
        parser.error(str(err))
    with tqdm(total=args.scenes, desc=f"synth {args.format}", unit="scene") as bar:
        last = [0]

        def tick(done: int) -> None:
            bar.update(done - last[0])
            last[0] = done

        generate(args.format, args.out, args.scenes, args.seed, splits=args.splits,
                 workers=args.workers, city_grid=args.city_grid, progress=tick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main_synth())
