"""The paper's tables from configs: config rows x seeds, each one ``proin fit`` run, then a table.

    proin table --table 1 --seeds 0,1,2 --root data/argoverse1 --out runs/table1
    proin table --table 2 --seeds 0,1,2 --root data/argoverse1 --out runs/table1   # + Table III
    proin table --rows conf/ablation/full.yaml conf/av1_ensemble.yaml --seeds 0 ...

Every run is ``proin fit -c BASE -c ROW [-c WITH ...] -c OUT/ROW/seedS/run.yaml [overrides]`` in its
own process, followed by a test of its final weights on the base config's test split (conf/av1.yaml:
``val``), which writes ``OUT/ROW/seedS/test_metrics.json``. ``run.yaml`` (written by this script)
sets the seed, the data root, and the run's own logger and checkpoints (``OUT/ROW/seedS/``); the
base config's plot and submission callbacks are not used. Overrides after ``--`` go to every run.

Resumable: a run with ``test_metrics.json`` is skipped; an unfinished one continues from its
``checkpoints/last.ckpt``. A run folder remembers the configs (with their contents' hashes) and
overrides it was started with and refuses to continue under others. ``OUT`` must be new or a
folder this script made (``OUT/TABLE.json``). The table (markdown, also ``OUT/table.md``): per row
the mean ± sample std over seeds and the per-seed values, then Table III's per-branch FDE / hit
rate (branches sorted by FDE in each run, then averaged over seeds rank by rank), then each row
minus the ``full`` row (or ``--reference LABEL``) on the same seeds (paired; minFDE_6, brier-minFDE_6
and MR_6), with a 95 % t interval, the smallest effect the pairs could detect at 80 % power, and
"undetermined at this power" where the interval holds 0 (``proin_pyg.paired``). Each run records the
machine it ran on (``machine.json``: CPU model, cores, torch build); a seed whose two runs ran on
different machines is reported apart, not paired.
``--report`` runs nothing and prints the table of what OUT holds, e.g. after two invocations ran
side by side (one thread each: ``OMP_NUM_THREADS=1``) on disjoint rows or seeds of one OUT.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import statistics
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from proin_pyg.files import atomic_write_text
from proin_pyg.paired import paired

#: the checkout whose conf/ the rows name: the repository of an editable install, else the current folder
REPO = next((p for p in (Path(__file__).resolve().parents[2], Path.cwd()) if (p / "conf" / "av1.yaml").is_file()),
            Path.cwd())
CONF = REPO / "conf"
ABLATION = CONF / "ablation"
MARKER = "TABLE.json"

#: rows of the paper's tables, in the paper's order (Table II's last row is the full model)
TABLES: dict[str, list[str]] = {
    "1": ["one_stage", "wo_m2a_m", "wo_m2a_s", "wo_a2a", "wo_m2a_e", "full"],
    "2": ["loss_neither", "loss_allocation", "loss_endpoint", "full"],
}
TABLES["3"] = TABLES["2"]  # Table III: the per-branch statistics of Table II's runs
#: (metric in test_metrics.json, column title, scale)
COLUMNS = [("test_minFDE_6", "minFDE_6", 1.0), ("test_brier_minFDE_6", "b-minFDE_6", 1.0),
           ("test_MR_6", "MR_6 %", 100.0), ("test_minADE_6", "minADE_6", 1.0)]

#: runs one ``proin fit`` (argument list after ``proin``) with its log file; returns the exit code
Runner = Callable[[list[str], Path], int]


@dataclass(frozen=True)
class Row:
    label: str
    config: Path


def parse_row(spec: str) -> Row:
    """``full`` (conf/ablation/full.yaml), ``path/to/overlay.yaml`` or ``LABEL=path``."""
    label, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
    if not path.endswith((".yaml", ".yml")):
        path = str(ABLATION / f"{path}.yaml")
    config = Path(path)
    if not config.is_file():
        raise FileNotFoundError(f"row {spec!r}: no config file {config}")
    return Row(label or config.stem, config)


def _sha1(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()


def _name(path: Path) -> str:
    """A config's name in a run's record: relative to the repository where inside it."""
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def _claim(out: Path) -> None:
    """Make ``out`` this script's folder, or check that it is one."""
    if out.exists() and not (out / MARKER).is_file():
        if any(out.iterdir()):
            raise FileExistsError(f"{out} holds files this script did not write (no {MARKER}): "
                                  "choose a new --out folder")
    out.mkdir(parents=True, exist_ok=True)
    if not (out / MARKER).is_file():
        atomic_write_text(out / MARKER, json.dumps({"made_by": "bench/table.py"}) + "\n")


def run_yaml(run_dir: Path, seed: int, root: str, map_dir: str | None) -> str:
    """The run's own settings, applied after the base and row configs."""
    data: dict[str, Any] = {"root": root, "predict_split": None}
    if map_dir:
        data["map_dir"] = map_dir
    config = {
        "seed_everything": seed,
        "test_after_fit": True,
        "trainer": {
            "default_root_dir": str(run_dir),
            "logger": {"class_path": "lightning.pytorch.loggers.CSVLogger",
                       "init_args": {"save_dir": str(run_dir), "name": "logs"}},
            # no monitor: last.ckpt after every epoch (what a resumed run starts from), and the test
            # after fit sees the final weights, not a pick on the validation split
            # atomic saves in the checkpoint folder: a kill during a save never costs last.ckpt
            "plugins": [{"class_path": "proin_pyg.checkpoint_io.AtomicCheckpointIO"}],
            "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                           "init_args": {"dirpath": str(run_dir / "checkpoints"), "filename": "last",
                                         "save_top_k": 1}}],
        },
        "model": {"init_args": {"metrics_dir": str(run_dir)}},
        "data": {"init_args": data},
    }
    return json.dumps(config, indent=1) + "\n"  # JSON is YAML


def plan(base: Path, row: Row, with_: Sequence[Path], seed: int, out: Path, root: str,
         map_dir: str | None, overrides: Sequence[str]) -> tuple[Path, list[str], dict[str, Any]]:
    """(run folder, ``proin`` arguments without the resume flag, the record of what was asked)."""
    run_dir = (out / row.label / f"seed{seed}").resolve()
    configs = [base, row.config, *with_]
    record = {"configs": [[_name(c), _sha1(c)] for c in configs], "overrides": list(overrides),
              "seed": seed, "root": root, "map_dir": map_dir}
    args = ["fit"] + [a for c in configs for a in ("-c", str(c.resolve()))] + [
        "-c", str(run_dir / "run.yaml"), *overrides]
    return run_dir, args, record


def execute(run_dir: Path, args: list[str], record: dict[str, Any], seed: int, root: str,
            map_dir: str | None, runner: Runner) -> str:
    """Run (or resume, or skip) one run; returns ``done``, ``skipped`` or ``failed (log)``."""
    if (run_dir / "test_metrics.json").is_file():
        return "skipped"
    run_dir.mkdir(parents=True, exist_ok=True)
    asked = run_dir / "command.json"
    if asked.is_file():
        before = json.loads(asked.read_text())
        if before != record:
            raise ValueError(f"{run_dir} was started with {before}, not {record}: use another --out or "
                             "the same configs and overrides")
    else:
        atomic_write_text(asked, json.dumps(record, indent=1) + "\n")
    atomic_write_text(run_dir / "run.yaml", run_yaml(run_dir, seed, root, map_dir))
    record_machine(run_dir)
    last = run_dir / "checkpoints" / "last.ckpt"
    full = args + (["--ckpt_path", str(last)] if last.is_file() else [])
    code = runner(full, run_dir / "fit.log")
    if code != 0 or not (run_dir / "test_metrics.json").is_file():
        return f"failed (exit {code}, see {run_dir / 'fit.log'})"
    return "done"


def subprocess_runner(args: list[str], log: Path) -> int:
    """``python -m proin_pyg.cli ARGS`` with stdout and stderr appended to ``log``."""
    with log.open("a") as handle:
        handle.write(f"$ proin {' '.join(args)}\n")
        handle.flush()
        return subprocess.run([sys.executable, "-m", "proin_pyg.cli", *args], stdout=handle,
                              stderr=subprocess.STDOUT, check=False).returncode


# ---- the table -------------------------------------------------------------------------------

def _mean_std(values: list[float]) -> str:
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}"


def _by_fde(metrics: dict[str, Any]) -> list[tuple[float, float]]:
    """(FDE, hit rate) per branch of one run, sorted by FDE (never-best branches last)."""
    pairs = list(zip(metrics.get("branch_fde", []), metrics.get("branch_hit_rate", [])))
    return sorted(pairs, key=lambda p: (p[0] is None or math.isnan(p[0]), p[0] or 0.0))


#: the metrics paired against the reference row (minFDE_6, brier-minFDE_6: what eq:cls mostly moves, MR_6)
PAIRED = ("test_minFDE_6", "test_brier_minFDE_6", "test_MR_6")


def format_table(results: dict[str, dict[int, dict[str, Any]]], reference: str = "full",
                 machines: dict[str, dict[int, Any]] | None = None) -> str:
    """Markdown: one line per row with mean ± std and per-seed values, the branch table, then
    each row minus ``reference`` on the same seeds."""
    lines = ["| row | seeds | " + " | ".join(t for _, t, _ in COLUMNS) + " | minFDE_6 per seed |",
             "|---" * (len(COLUMNS) + 3) + "|"]
    for label, runs in results.items():
        seeds = sorted(runs)
        cells = [_mean_std([float(runs[s][key]) * scale for s in seeds]) for key, _, scale in COLUMNS]
        per_seed = ", ".join(f"s{s} {float(runs[s]['test_minFDE_6']):.3f}" for s in seeds)
        lines.append(f"| {label} | {len(seeds)} | " + " | ".join(cells) + f" | {per_seed} |")
    branches = [label for label, runs in results.items()
                if runs and all("branch_fde" in m for m in runs.values())]
    if branches:
        k = max(len(next(iter(results[b].values()))["branch_fde"]) for b in branches)
        lines += ["", "Per-branch FDE / hit rate % (Table III; branches sorted by FDE per run, "
                      "mean over seeds):", "",
                  "| row | " + " | ".join(str(i + 1) for i in range(k)) + " |", "|---" * (k + 1) + "|"]
        for label in branches:
            sorted_runs = [_by_fde(m) for m in results[label].values()]
            cells = []
            for rank in range(k):
                at = [r[rank] for r in sorted_runs if rank < len(r)]
                fde = [p[0] for p in at if p[0] is not None and not math.isnan(p[0])]
                hit = [100.0 * p[1] for p in at]
                mean_fde = f"{statistics.mean(fde):.2f}" if fde else "—"
                cells.append(f"{mean_fde}/{statistics.mean(hit):.1f}")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for key in PAIRED:
        lines += paired_lines(results, key, reference, machines)
    return "\n".join(lines)


def paired_lines(results: dict[str, dict[int, dict[str, Any]]], key: str = "test_minFDE_6",
                 reference: str = "full", machines: dict[str, dict[int, Any]] | None = None
                 ) -> list[str]:
    """Each row minus ``reference`` on the seeds both have: mean ± std, 95 % interval, the effect
    the pairs could detect (80 % power), verdict.

    The arms are paired by seed (same data order, same initial draw where shapes agree), so the
    per-seed difference cancels the seed's own luck; a difference whose 95 % t interval holds 0 is
    undetermined at this power. With ``machines`` (label -> seed -> fingerprint), a seed whose two
    runs ran on different machines is left out of the pairs and named (same-seed runs differ by
    about 0.1 m across machines).
    """
    if reference not in results or len(results) < 2:
        return []
    scale = next((sc for k, _, sc in COLUMNS if k == key), 1.0)
    unit = " (in %)" if scale == 100.0 else ""
    lines = ["", f"{key}{unit} minus {reference}'s on the same seed (paired; negative is better):", "",
             "| row | pairs | mean ± std | 95 % interval | detectable (80 % power) | verdict |",
             "|---|---|---|---|---|---|"]
    apart: list[str] = []
    for label, runs in results.items():
        seeds = sorted(set(runs) & set(results[reference]))
        if label == reference or not seeds:
            continue
        if machines is not None:
            crossed = [s for s in seeds if not same_machine(machines.get(label, {}).get(s),
                                                             machines.get(reference, {}).get(s))]
            apart += [f"{label} seed {s}" for s in crossed]
            seeds = [s for s in seeds if s not in crossed]
            if not seeds:
                continue
        diffs = [scale * (float(runs[s][key]) - float(results[reference][s][key])) for s in seeds]
        lines.append(f"| {label} | {len(diffs)} | " + " | ".join(paired_cells(diffs)) + " |")
    if apart:
        lines += ["", "Reported apart (the two runs of the seed ran on different machines): "
                  + ", ".join(apart) + "."]
    return lines


def paired_cells(diffs: Sequence[float]) -> tuple[str, str, str, str]:
    """Paired differences (negative is better) as (mean ± std, 95 % t interval, detectable effect,
    verdict) cells (:func:`proin_pyg.paired.paired`); one pair has no interval."""
    if len(diffs) == 1:
        return f"{diffs[0]:+.3f}", "—", "—", "one pair: no interval"
    summary = paired(diffs)
    return (f"{summary.mean:+.3f} ± {summary.std:.3f}", f"[{summary.low:+.3f}, {summary.high:+.3f}]",
            f"≥ {summary.detectable:.3f}", summary.verdict)


# ---- the machine a run ran on ----------------------------------------------------------------

def fingerprint() -> dict[str, Any]:
    """CPU model, core count and torch build of this machine (what makes same-seed runs differ)."""
    import platform

    import torch

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "torch": torch.__version__,
            "torch_cuda": torch.version.cuda, "python": platform.python_version(),
            "rounding": rounding_probe()}


def rounding_probe() -> str:
    """12 hex digits of sha1 over a fixed float32 computation on one thread (an LSTM, a Linear,
    an ``index_add_`` sum, a softmax: the kernels a training step runs). Two VMs that print the same
    CPU model can still round differently (issue 26: same-seed runs 0.1 m apart); equal probes do
    not prove equal training, a bit-identical rerun does, but different probes prove different
    rounding."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        lstm, linear = torch.nn.LSTM(32, 64, batch_first=True), torch.nn.Linear(64, 64)
        with torch.no_grad():
            for param in [*lstm.parameters(), *linear.parameters()]:
                param.copy_(0.1 * torch.randn(param.shape, generator=gen))
            hidden = lstm(torch.randn(16, 8, 32, generator=gen))[0][:, -1]
            sums = torch.zeros(4, 64).index_add_(0, torch.arange(16) % 4, torch.relu(linear(hidden)))
            probs = torch.softmax(sums @ sums.T, dim=-1)
        return hashlib.sha1(sums.numpy().tobytes() + probs.numpy().tobytes()).hexdigest()[:12]
    finally:
        torch.set_num_threads(threads)


def same_machine(a: Any, b: Any) -> bool:
    """Whether two runs' ``machine.json`` records name one machine; a run without a record (older
    runs) pairs with anything, a run resumed on another machine with nothing."""
    if a is None or b is None:
        return True
    if not (a.get("machine") and b.get("machine")) or a.get("resumed_elsewhere") or b.get("resumed_elsewhere"):
        return False
    shared = set(a["machine"]) & set(b["machine"])  # a record from before the rounding probe lacks it
    return all(a["machine"][key] == b["machine"][key] for key in shared)


def record_machine(run_dir: Path) -> None:
    """Write ``machine.json`` at a run's start; a resume on another machine is noted in it."""
    path, here = run_dir / "machine.json", fingerprint()
    if not path.is_file():
        atomic_write_text(path, json.dumps({"machine": here}, indent=1) + "\n")
        return
    record = json.loads(path.read_text())
    if record.get("machine") != here and here not in record.get("resumed_elsewhere", []):
        record.setdefault("resumed_elsewhere", []).append(here)
        atomic_write_text(path, json.dumps(record, indent=1) + "\n")


def collect(out: Path, rows: Sequence[Row], seeds: Sequence[int],
            name: str = "test_metrics.json") -> dict[str, dict[int, Any]]:
    """label -> seed -> the run's ``name`` file (``test_metrics.json``; ``machine.json``: the
    machine record); runs without it are left out."""
    found: dict[str, dict[int, Any]] = {}
    for row in rows:
        for seed in seeds:
            path = out / row.label / f"seed{seed}" / name
            if path.is_file():
                found.setdefault(row.label, {})[seed] = json.loads(path.read_text())
    return found


def run_table(base: Path, rows: Sequence[Row], seeds: Sequence[int], out: Path, root: str,
              map_dir: str | None = None, with_: Sequence[Path] = (), overrides: Sequence[str] = (),
              runner: Runner = subprocess_runner, dry_run: bool = False,
              reference: str = "full") -> tuple[str, list[str]]:
    """Run every (row, seed) not finished yet; returns (the table, the failures)."""
    root = str(Path(root).resolve())
    map_dir = str(Path(map_dir).resolve()) if map_dir else None
    labels = [r.label for r in rows]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two rows share a label: {labels} (name them LABEL=path)")
    if not dry_run:
        _claim(out)
    failures = []
    for row in rows:
        for seed in seeds:
            run_dir, args, record = plan(base, row, with_, seed, out, root, map_dir, overrides)
            if dry_run:
                print("proin " + " ".join(args))
                continue
            status = execute(run_dir, args, record, seed, root, map_dir, runner)
            print(f"{row.label} seed {seed}: {status}", flush=True)
            if status.startswith("failed"):
                failures.append(f"{row.label} seed {seed}: {status}")
    table = format_table(collect(out, rows, seeds), reference, collect(out, rows, seeds, "machine.json"))
    if not dry_run:
        atomic_write_text(out / "table.md", table + "\n")
    return table, failures


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--table", choices=sorted(TABLES), help="the rows of the paper's Table I, II or III")
    what.add_argument("--rows", nargs="+", metavar="ROW",
                      help="overlays: a name under conf/ablation/, a path, or LABEL=path")
    ap.add_argument("--base", type=Path, default=CONF / "av1.yaml", help="dataset config (conf/av1.yaml)")
    ap.add_argument("--with", dest="with_", type=Path, nargs="*", default=[],
                    help="configs applied after each row (a shorter schedule, conf/lean.yaml, ...)")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds, one run each")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--root", help="the data root (data.init_args.root)")
    where.add_argument("--av1-3k", action="store_true",
                       help="the real argoverse1-3k set (2,800 train / 500 val) of ../shared/data, unpacked "
                            "once into data/bench as bench/quality.py --real does, with its map files")
    ap.add_argument("--map-dir", default=None, help="AV1 map folder when not ROOT/map_files")
    ap.add_argument("--out", type=Path, required=True, help="where the runs and table.md go")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--report", action="store_true",
                    help="run nothing: the table of the runs OUT already holds (for runs made by several "
                         "invocations side by side)")
    ap.add_argument("--reference", default="full", metavar="LABEL",
                    help="the row the others are paired against, seed by seed (full)")
    args = ap.parse_args(argv)
    rows = [parse_row(r) for r in (TABLES[args.table] if args.table else args.rows)]
    if not args.report and not (args.root or args.av1_3k):
        ap.error("one of --root or --av1-3k is required (except with --report)")
    for path in [args.base, *args.with_]:
        if not path.is_file():
            raise FileNotFoundError(f"no config file {path}")
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.report:
        text = format_table(collect(args.out, rows, seeds), args.reference,
                            collect(args.out, rows, seeds, "machine.json"))
        print(text)
        return 0
    if args.av1_3k:
        sys.path.insert(0, str(REPO / "bench"))
        from quality import SHARED, real_root

        cache = REPO / "data" / "bench"
        args.root = cache / "argoverse1-3k" if args.dry_run else real_root(cache)
        args.map_dir = str(SHARED / "argoverse1" / "map_files")
    table, failures = run_table(args.base, rows, seeds, args.out, os.fspath(args.root), args.map_dir,
                                args.with_, overrides, dry_run=args.dry_run, reference=args.reference)
    if not args.dry_run:
        print("\n" + table)
    for failure in failures:
        print(f"failed: {failure}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
