"""Where a run's time goes: a Lightning callback that times the phases of ``fit`` / ``test``.

Configs add it as a callback (``conf/demo.yaml`` does)::

    trainer:
      callbacks:
        - class_path: proin_pyg.timing.RunTimer

It times, in wall-clock and in CPU seconds (this process and its finished children: the loader
workers, a generation pool), the phases the trainer's hooks bound (each training epoch, the
sanity check, each validation, the test) and the phases code elsewhere marks with
:func:`phase` (scene generation and processing in the data module, the plots of
:class:`~proin_pyg.viz.PlotCallback` and of the test report). A phase inside another one
(the validation inside its training epoch, the plots inside a validation) counts for itself
only: the rows add up, with ``other`` the rest of the run since the process started (imports,
config parsing, checkpoint loading, ...). The command line prints the table at the end of ``fit`` / ``test``
(:func:`report`) and writes it to ``<log dir>/timing.json``.
"""
from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import lightning.pytorch as pl

from proin_pyg.files import atomic_write_text

__all__ = ["RunTimer", "phase", "report", "TIMING_FILE"]

TIMING_FILE = "timing.json"


def _clock() -> tuple[float, float]:
    """(wall s, CPU s of this process and its waited-for children)."""
    t = os.times()
    return time.perf_counter(), t.user + t.system + t.children_user + t.children_system


def process_start() -> tuple[float, float]:
    """:func:`_clock` as it read when this process started (wall from ``/proc`` where there is
    one, else now; CPU 0), so ``other`` holds the imports and the config parsing too."""
    wall, _ = _clock()
    try:
        with open("/proc/self/stat") as f:
            started = int(f.read().rsplit(")", 1)[1].split()[19]) / os.sysconf("SC_CLK_TCK")
        with open("/proc/uptime") as f:
            wall -= max(float(f.read().split()[0]) - started, 0.0)
    except (OSError, ValueError, IndexError):
        pass
    return wall, 0.0


@dataclass
class _Open:
    name: str
    wall: float
    cpu: float
    inner_wall: float = 0.0  # time of the phases opened inside this one
    inner_cpu: float = 0.0


class RunTimer(pl.Callback):
    """Times the phases of a run (module docstring); :meth:`rows` is the table so far.

    Rows keep the order of first appearance; a name seen again (``processing`` for the test
    split after the fit's) adds to its row.
    """

    def __init__(self) -> None:
        super().__init__()
        self.start = process_start()
        self.totals: dict[str, list[float]] = {}  # name -> [wall s, cpu s, count]
        self.stack: list[_Open] = []

    # ---- phases ----------------------------------------------------------------------------

    def open(self, name: str) -> None:
        wall, cpu = _clock()
        self.stack.append(_Open(name, wall, cpu))
        self.totals.setdefault(name, [0.0, 0.0, 0])  # rows in the order the phases first open

    def close(self, name: str) -> None:
        """Close the innermost phase ``name`` (and any left open inside it, e.g. by an exception)."""
        if not any(p.name == name for p in self.stack):
            return
        wall, cpu = _clock()
        while self.stack:
            top = self.stack.pop()
            own_wall, own_cpu = wall - top.wall, cpu - top.cpu
            row = self.totals.setdefault(top.name, [0.0, 0.0, 0])
            row[0] += own_wall - top.inner_wall
            row[1] += own_cpu - top.inner_cpu
            row[2] += 1
            if self.stack:
                self.stack[-1].inner_wall += own_wall
                self.stack[-1].inner_cpu += own_cpu
            if top.name == name:
                return

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        self.open(name)
        try:
            yield
        finally:
            self.close(name)

    # ---- the trainer's phases ------------------------------------------------------------------

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.open(f"train epoch {trainer.current_epoch}")

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.close(f"train epoch {trainer.current_epoch}")

    def _validation(self, trainer: pl.Trainer) -> str:
        return "sanity check" if trainer.sanity_checking else "validation"

    def on_validation_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.open(self._validation(trainer))

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.close(self._validation(trainer))

    def on_test_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.open("test")

    def on_test_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.close("test")

    # ---- the table -----------------------------------------------------------------------------

    def rows(self) -> list[dict[str, Any]]:
        """One row per phase (``name``, ``wall_s``, ``cpu_s``, ``count``), then ``other`` and
        ``total`` (wall and CPU since the process started)."""
        wall, cpu = _clock()
        total_wall, total_cpu = wall - self.start[0], cpu - self.start[1]
        rows = [{"name": name, "wall_s": w, "cpu_s": c, "count": int(n)}
                for name, (w, c, n) in self.totals.items()]
        rows.append({"name": "other", "wall_s": total_wall - sum(r["wall_s"] for r in rows),
                     "cpu_s": total_cpu - sum(r["cpu_s"] for r in rows), "count": 1})
        rows.append({"name": "total", "wall_s": total_wall, "cpu_s": total_cpu, "count": 1})
        return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The table as text: phase, wall s, CPU s, share of the total wall time."""
    total = max(rows[-1]["wall_s"], 1e-9)
    width = max(len(r["name"]) for r in rows)
    lines = [f"{'phase':<{width}}  {'wall s':>8}  {'cpu s':>8}  {'wall %':>6}"]
    for r in rows:
        lines.append(f"{r['name']:<{width}}  {r['wall_s']:8.1f}  {r['cpu_s']:8.1f}  "
                     f"{100 * r['wall_s'] / total:6.1f}")
    return "\n".join(lines)


def timer_of(trainer: Any) -> RunTimer | None:
    """The trainer's :class:`RunTimer` callback, None without a trainer or without one."""
    for cb in getattr(trainer, "callbacks", None) or ():
        if isinstance(cb, RunTimer):
            return cb
    return None


@contextlib.contextmanager
def phase(trainer: Any, name: str) -> Iterator[None]:
    """Time the block as phase ``name`` of the trainer's :class:`RunTimer` (nothing without one)."""
    timer = timer_of(trainer)
    if timer is None:
        yield
        return
    with timer.phase(name):
        yield


def report(trainer: Any) -> Path | None:
    """Print the trainer's timing table and write it to ``<log dir>/timing.json`` (rank 0; nothing
    without a :class:`RunTimer`). Returns the file written, if any."""
    timer = timer_of(trainer)
    if timer is None or not getattr(trainer, "is_global_zero", True):
        return None
    rows = timer.rows()
    print("\nwhere the time went:\n" + format_rows(rows))
    folder = Path(getattr(trainer, "log_dir", None) or trainer.default_root_dir)
    path = folder / TIMING_FILE
    atomic_write_text(path, json.dumps({"rows": rows}, indent=2))
    print(f"timing written to {path}")
    return path
