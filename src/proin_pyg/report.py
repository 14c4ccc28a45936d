"""The test reports: ``test_metrics.json``, the Table III print, ``test_per_scenario.csv`` and plots of
the worst and best scenes.

:class:`proin_pyg.module.ProInModule` computes the metrics and, at the end of ``test`` (rank 0),
hands them to :func:`write_test_results` (or, for a split without ground truth, a note to
:func:`write_metrics`; :func:`no_metrics_note` says which, or raises when nothing could be
evaluated). ``test_metrics.json`` (:data:`METRICS_NAME`) holds the official metrics, the counts of
:func:`test_counts` and the per-branch FDE / hit rate (Table III), every non-finite number as null.

:class:`ScenarioReport` collects, for every tested scenario, the metrics of
:func:`proin_pyg.metrics.forecasting_metrics` (the same definitions as ``test_metrics.json``, so the
mean of a column is the reported metric), and at the end of the test writes

- ``test_per_scenario.csv``: ``scenario_id, city, minADE_6, minFDE_6, brier_minFDE_6, miss_6,
  minADE_1, minFDE_1, brier_minFDE_1, miss_1, non_finite`` (``miss_k`` = 1 when minFDE_k > the miss
  threshold; its mean is MR_k), one row per scenario in test order. ``non_finite`` = 1 marks a
  forecast holding NaN or inf: a miss, with empty distance cells (left out of the means, as in
  ``test_metrics.json``), and never plotted;
- ``test_plots/worst_<i>_<scenario>.png`` and ``best_<i>_<scenario>.png`` (+ ``..._attention.png``):
  the ``num_plots`` scenes with the largest and smallest minFDE_6, drawn by
  :func:`proin_pyg.viz.plot_scene_outputs` from a fresh forward pass over those scenes.

The values stay on the device until the end of the epoch (no host sync per batch); under DDP the
rows of all processes are gathered on rank 0.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import warnings
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import HeteroData

from proin_pyg.scenario_names import scenario_names
from proin_pyg.files import atomic_path, atomic_write_text, output_file
from proin_pyg.timing import phase
from proin_pyg.metrics import format_branch_table, forecasting_metrics, non_finite_forecasts

log = logging.getLogger(__name__)

METRICS_NAME = "test_metrics.json"
CSV_NAME = "test_per_scenario.csv"
PLOT_DIR = "test_plots"
KS = (6, 1)
METRICS = ("minADE", "minFDE", "brier_minFDE", "MR")
RANK_BY = "minFDE_6"  #: the column that orders the worst and best scenes


def columns() -> list[str]:
    """The CSV header: ``scenario_id, city``, ``<metric>_<k>`` (MR written as ``miss``), ``non_finite``."""
    return (["scenario_id", "city"] + [f"{'miss' if m == 'MR' else m}_{k}" for k in KS for m in METRICS]
            + ["non_finite"])


def _cities(batch: HeteroData) -> list[str]:
    city = getattr(batch, "city", None)
    if city is None:
        return []
    return [city] if isinstance(city, str) else [str(c) for c in city]


class ScenarioReport:
    """Accumulates per-scenario metrics of the focal agents over a test epoch.

    Args:
        miss_threshold: metres, for the miss flags (as the module's MR).
        num_plots: worst and best scenes to plot (0: none).
    """

    def __init__(self, miss_threshold: float = 2.0, num_plots: int = 3) -> None:
        self.miss_threshold = float(miss_threshold)
        self.num_plots = int(num_plots)
        self.reset()

    def reset(self) -> None:
        self._values: list[Tensor] = []  # [B, 9] per batch (the value columns), on the device
        self._scenes: list[Tensor] = []  # [B] scene index in its batch, on the device
        self._names: list[tuple[list[str], list[str]]] = []  # (scenario ids, cities) per batch

    def update(self, batch: HeteroData, scene: Tensor, traj: Tensor, prob: Tensor, y: Tensor) -> None:
        """Record B scenes of ``batch``.

        Args:
            scene: long [B], the scenes' indices in the batch (their scenario ids and cities).
            traj: [B, K, F, 2], prob: [B, K], y: [B, F, 2]: their focal forecasts and futures.
        """
        values = []
        for k in KS:
            out = forecasting_metrics(traj.detach(), prob.detach(), y, k, self.miss_threshold)
            values += [out[m] for m in METRICS]
        values.append(non_finite_forecasts(traj.detach(), prob.detach()).to(values[0].dtype))
        self._values.append(torch.stack(values, dim=1).to(torch.float64))
        self._scenes.append(scene)
        self._names.append((scenario_names(batch), _cities(batch)))

    def rows(self) -> list[list[Any]]:
        """``[scenario_id, city, *values]`` of every recorded scene (this process), in order."""
        if not self._values:
            return []
        values = torch.cat(self._values).cpu().tolist()
        index = torch.cat(self._scenes).cpu().tolist()
        labels, start = [], 0  # one host transfer for the epoch, then the names batch by batch
        for scene, (ids, cities) in zip(self._scenes, self._names):
            for i in index[start:start + scene.numel()]:
                labels.append((ids[i] if i < len(ids) else "", cities[i] if i < len(cities) else ""))
            start += scene.numel()
        return [[sid, city, *v] for (sid, city), v in zip(labels, values)]

    def gathered_rows(self) -> list[list[Any]]:
        """:meth:`rows` of all processes (rank order) under torch.distributed, else this one's."""
        rows = self.rows()
        dist = torch.distributed
        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return rows
        parts: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(parts, rows)
        return [row for part in parts for row in part]


def write_csv(rows: Sequence[Sequence[Any]], path: Path, extra_columns: Sequence[str] = (),
              int_columns: Collection[str] = ()) -> Path:
    """Write the rows (see :func:`columns`, then ``extra_columns``) atomically; floats with 6
    decimals (a missing value, NaN, as an empty cell), flags as 0/1 and ``int_columns`` as
    integers (empty where missing)."""
    header = columns() + list(extra_columns)
    flags = {i for i, name in enumerate(header)
             if name.startswith("miss_") or name == "non_finite" or name in int_columns}
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(header)
            for row in rows:
                writer.writerow([_int_cell(v) if i in flags else (_cell(v) if isinstance(v, float) else v)
                                 for i, v in enumerate(row)])
    return path


def _cell(value: float) -> str:
    return f"{value:.6f}" if math.isfinite(value) else ""


def _int_cell(value: Any) -> Any:
    return "" if isinstance(value, float) and not math.isfinite(value) else int(value)


def extremes(rows: Sequence[Sequence[Any]], num: int) -> tuple[list[str], list[str]]:
    """(worst, best) scenario ids by :data:`RANK_BY`: the ``num`` largest, worst first, and the
    ``num`` smallest, best first; with fewer than 2·num rows each gets half, so none is in both.
    Rows without a finite :data:`RANK_BY` (non-finite forecasts) are in neither."""
    col = columns().index(RANK_BY)
    ranked = [row for row in rows if math.isfinite(row[col])]
    order = [row[0] for row in sorted(ranked, key=lambda row: row[col])]
    num = max(0, min(num, len(order) // 2 if len(order) > 1 else len(order)))
    worst = order[::-1][:num]
    return worst, [sid for sid in order[:num] if sid not in worst]


def plot_extremes(model: torch.nn.Module, loader: Any, rows: Sequence[Sequence[Any]], num: int,
                  out_dir: Path, device: torch.device, trainer: Any = None, worlds: bool = False
                  ) -> list[Path]:
    """Plot the worst and best scenes of ``rows`` from ``loader``'s dataset; returns the PNGs.

    The scenes are looked up by scenario id in the dataset (``scenario_ids``), collated with the
    loader's ``collate_fn`` and run through ``model`` once. With a ``trainer`` the figures also go
    to its TensorBoard loggers (tags ``test_worst_scene/<i>``, ``test_worst_attention/<i>``,
    ``test_best_scene/<i>``, ...). ``worlds``: draw the multi-agent worlds
    (:func:`proin_pyg.viz.draw.plot_worlds`).
    """
    from proin_pyg.viz import log_figures, network_outputs, plot_scene_outputs, scene_outputs

    dataset = getattr(loader, "dataset", None)
    ids = getattr(dataset, "scenario_ids", None)
    if num <= 0 or ids is None or not rows:
        return []
    where = {sid: i for i, sid in enumerate(ids)}
    worst, best = extremes(rows, num)
    wanted = [(kind, rank, sid) for kind, group in (("worst", worst), ("best", best))
              for rank, sid in enumerate(group, start=1) if sid in where]
    if not wanted:
        return []
    batch = loader.collate_fn([dataset[where[sid]] for _, _, sid in wanted]).to(device)
    items = scene_outputs(batch, network_outputs(model, batch), len(wanted), worlds=worlds)
    col = columns().index(RANK_BY)
    value = {row[0]: row[col] for row in rows}
    paths = []
    for (kind, rank, sid), item in zip(wanted, items):
        stem = output_file(out_dir, f"{kind}_{rank:02d}_{sid}")
        title = f"{kind} {rank}: scenario {sid}, {RANK_BY} = {value[sid]:.2f} m"
        figs = plot_scene_outputs(item, f"{stem}.png", f"{stem}_attention.png", title=title)
        if trainer is not None:
            log_figures(trainer, {f"test_{kind}_{name}/{rank}": fig for name, fig in figs.items()}, 0)
        for fig in figs.values():
            fig.clear()
        paths.append(Path(f"{stem}.png"))
    return paths


# --------------------------------------------------------------------------- end of a test epoch


def test_counts(scored: int, unscored: int, broken: int, skipped: int) -> dict[str, int]:
    """The counts entry of ``test_metrics.json``: focal agents evaluated, without ground truth and
    with a non-finite forecast, and batches skipped (non-finite inputs)."""
    return {"focal_agents_evaluated": scored, "focal_agents_without_ground_truth": unscored,
            "focal_agents_non_finite_forecast": broken, "batches_skipped": skipped}


def no_metrics_note(scored: int, unscored: int, skipped: int, ckpt_path: str | None) -> str:
    """Why a test with no finite forecast of a scene with ground truth has no metrics: the note of
    a split without ground truth (as a leaderboard test split), to log and write.

    Raises:
        RuntimeError: every one of the ``scored`` forecasts is non-finite (NaN or inf: broken
            weights, named by ``ckpt_path``), or no scene could be evaluated (every batch skipped).
    """
    if scored:
        source = f"the checkpoint {ckpt_path}" if ckpt_path else "the model's weights (no checkpoint given)"
        raise RuntimeError(f"test: every one of the {scored} forecasts of the split is non-finite "
                           f"(NaN or inf): {source} cannot forecast; no metrics written")
    if unscored == 0:
        raise RuntimeError(f"test: no scene could be evaluated: all {skipped} batches were skipped "
                           "for non-finite values (see the warnings above)")
    return (f"test: the split has no ground truth (none of its {unscored} focal agents has a "
            "complete future, as in a leaderboard test split): no metrics computed")


def finite_or_none(value: Any) -> Any:
    """``value`` with every non-finite float (in nested lists / dicts) replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    return value


def write_metrics(payload: dict[str, Any], folder: Path) -> Path:
    """``<folder>/test_metrics.json`` (valid JSON: a NaN, e.g. of a branch never best, becomes null)."""
    path = Path(folder) / METRICS_NAME
    atomic_write_text(path, json.dumps(finite_or_none(payload), indent=2, allow_nan=False))
    print(f"test metrics written to {path}")
    return path


def write_scenarios(rows: Sequence[Sequence[Any]], folder: Path, model: torch.nn.Module, loader: Any,
                    num_plots: int, device: torch.device, trainer: Any = None,
                    extra_columns: Sequence[str] = (), int_columns: Collection[str] = (),
                    worlds: bool = False) -> None:
    """``test_per_scenario.csv`` (:func:`write_csv`) and the plots of the worst and best scenes
    (:func:`plot_extremes`, ``worlds``: of the multi-agent worlds); a plotting failure is a
    warning, never a failed test run."""
    folder = Path(folder)
    path = write_csv(rows, folder / CSV_NAME, extra_columns, int_columns)
    print(f"per-scenario results written to {path}")
    try:
        with phase(trainer, "plots"):
            paths = plot_extremes(model, loader, rows, num_plots, folder / PLOT_DIR, device, trainer, worlds)
    except Exception as err:  # the metrics are written; plots must not fail the run
        warnings.warn(f"plotting the worst and best test scenes failed: {type(err).__name__}: {err}")
        return
    if paths:
        print(f"plots of the worst and best scenes written to {folder / PLOT_DIR}")


def write_test_results(folder: Path, values: dict[str, Any], counts: dict[str, int], fde: Tensor,
                       hit: Tensor, rows: Sequence[Sequence[Any]], model: torch.nn.Module, loader: Any,
                       num_plots: int, device: torch.device, trainer: Any = None,
                       extra_columns: Sequence[str] = (), int_columns: Collection[str] = (),
                       worlds: bool = False) -> None:
    """Print Table III (per-branch FDE / hit rate), write ``test_metrics.json`` (the metric
    ``values``, ``counts``, the branches' FDE and hit rate) and :func:`write_scenarios` (with
    ``extra_columns`` after the focal ones: the multi-agent ones of :mod:`proin_pyg.report_worlds`)."""
    print("\nPer-branch FDE / Hit Rate (Table III):\n" + format_branch_table(fde, hit))
    write_metrics({**{k: float(v) for k, v in values.items()}, "ground_truth": True, **counts,
                   "branch_fde": fde.reshape(-1).tolist(), "branch_hit_rate": hit.reshape(-1).tolist()},
                  folder)
    write_scenarios(rows, folder, model, loader, num_plots, device, trainer, extra_columns, int_columns,
                    worlds)
