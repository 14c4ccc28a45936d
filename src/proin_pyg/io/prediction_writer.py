"""Lightning callback that turns ``predict`` outputs into leaderboard files.

``ProInModule.predict_step`` returns, per batch, the focal agents' K forecasts in the city frame.
At the end of ``predict`` this writer collects them and writes, atomically:

* ``format: av1`` -> the Argoverse 1 leaderboard h5 (FORMATS.md §A4; keys are the integer CSV stems),
* ``format: av2`` -> the Argoverse 2 challenge parquet (FORMATS.md §B6),
* optionally one readable JSON per scenario (``json_dir``).

For a multi-agent module (``ProInModule(multi_agent=True)``, :mod:`proin_pyg.forecasts_worlds`)
the entries are scenes with every scored track and one probability per world: the AV2 parquet
then holds every scored track of each scenario, its worlds ranked by probability with exact ties
separated so that av2's reader keeps them aligned across tracks
(:func:`proin_pyg.io.av2_parquet.rank_worlds`); the JSON holds every scored track. AV1 has no
multi-agent task: ``format: av1`` refuses such predictions.

A scenario whose network forecast was not finite carries the constant-velocity forecast of
:func:`proin_pyg.forecasts.constant_velocity_fallback` (all K modes, probability 1/K each); the writer
names every such scenario and prints their count, so that a leaderboard file still covers every
scenario and the replaced ones are known. A forecast still not finite after that (non-finite
inputs) is left out of the file, also named and counted.

When ``predict`` starts (before any batch) the writer refuses an ``output`` that is an existing
folder and a ``json_dir`` that is an existing file, naming the path, and removes the temporaries
of ``output`` that a killed earlier run of this host left beside it
(:func:`proin_pyg.files.remove_dead_temporaries_of`).
"""
from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import BasePredictionWriter

from proin_pyg.files import output_file, remove_dead_temporaries_of
from proin_pyg.io.av1_h5 import write_av1_h5
from proin_pyg.io.av2_parquet import write_av2_parquet
from proin_pyg.io.json_writer import write_scenario_json

log = logging.getLogger(__name__)


class SubmissionWriter(BasePredictionWriter):
    """Write the predictions of ``lightning predict`` as a leaderboard file.

    Args:
        format: ``"av1"`` (h5) or ``"av2"`` (parquet).
        output: the file to write (``.h5`` or ``.parquet``).
        json_dir: also write ``<scenario_id>.json`` files there.
    """

    def __init__(self, format: Literal["av1", "av2"], output: str, json_dir: str | None = None) -> None:
        super().__init__(write_interval="epoch")
        self.format = format
        self.output = output
        self.json_dir = json_dir

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        """At the start of ``predict``: check the output paths, remove a killed run's temporaries."""
        super().setup(trainer, pl_module, stage)
        if stage != "predict":
            return
        self._check_paths()
        if trainer.is_global_zero:
            removed = remove_dead_temporaries_of(self.output)
            if removed:
                log.info("%s: removed %d temporaries a killed earlier run left beside it",
                         self.output, removed)

    def _check_paths(self) -> None:
        """``ValueError`` naming ``output`` if it is a folder, or ``json_dir`` if it is a file."""
        out = Path(self.output)
        if out.is_dir():
            suffix = ".h5" if self.format == "av1" else ".parquet"
            raise ValueError(f"{out}: the SubmissionWriter output is an existing folder; give the {suffix} "
                             f"file to write, e.g. {out / ('submission' + suffix)}")
        if self.json_dir is not None and os.path.lexists(self.json_dir) and not Path(self.json_dir).is_dir():
            raise ValueError(f"{self.json_dir}: the SubmissionWriter json_dir exists and is not a folder")

    def write_on_epoch_end(self, trainer: Trainer, pl_module: LightningModule, predictions: Any,
                           batch_indices: Any) -> None:
        batches = [b for b in _flatten(predictions) if b]
        worlds = any(b.get("worlds", False) for b in batches)
        if worlds and not all(b.get("worlds", False) for b in batches):
            raise ValueError("predict returned single-agent and multi-agent batches together")
        scenarios = [(sid, city, tid, traj.numpy(), prob.numpy(), replaced)
                     for b in batches
                     for sid, city, tid, traj, prob, replaced in zip(
                         b["scenario_id"], b["city"], b["track_id"], b["traj"], b["prob"],
                         b.get("fallback", [False] * len(b["scenario_id"])))]
        if trainer.world_size > 1:
            gathered: list[Any] = [None] * trainer.world_size
            import torch.distributed as dist

            dist.all_gather_object(gathered, scenarios)
            scenarios = [s for part in gathered for s in part]
        if not trainer.is_global_zero:
            return
        self._write(_report_fallbacks(scenarios), worlds)

    def _write(self, scenarios: list[tuple[str, str, Any, np.ndarray, np.ndarray]],
               worlds: bool = False) -> None:
        """Write the entries ``(scenario_id, city, track_id, traj, prob)``: one focal track with
        traj [K, F, 2], or (``worlds``) a list of A scored tracks with traj [A, K, F, 2]; prob [K]."""
        self._check_paths()
        if worlds and self.format == "av1":
            raise ValueError("the multi-agent (multi-world) predictions need format: av2; "
                             "Argoverse 1 has no multi-agent task")
        # file names from data are checked before anything is written
        json_paths = [output_file(self.json_dir, sid, ".json") for sid, *_ in scenarios] if self.json_dir else []
        out = Path(self.output)
        out.parent.mkdir(parents=True, exist_ok=True)
        if self.format == "av1":
            try:
                preds = {int(sid): traj for sid, _, _, traj, _ in scenarios}
            except ValueError as err:
                raise ValueError(f"AV1 submissions need integer scenario ids (CSV stems): {err}") from err
            probs = {int(sid): prob for sid, _, _, _, prob in scenarios}
            write_av1_h5(out, preds, probs)
        else:
            write_av2_parquet(out, entry_rows(scenarios, worlds), worlds=worlds)
        tracks = f" ({sum(len(s[2]) for s in scenarios)} scored tracks)" if worlds else ""
        print(f"wrote {len(scenarios)} scenarios{tracks} to {out}")
        for path, entry in zip(json_paths, scenarios):
            write_scenario_json(path, entry[0], entry[1], entry_agents(entry, worlds))


Entry = tuple[str, str, Any, np.ndarray, np.ndarray]
"""``(scenario_id, city, track_id, traj, prob)``: one focal track with traj [K, F, 2], or (worlds)
a list of A scored track ids with traj [A, K, F, 2]; prob [K] (world probabilities)."""


def entry_agents(entry: Entry, worlds: bool) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{track_id: (traj [K, F, 2], prob [K])}`` of an entry: its focal track, or (``worlds``)
    every scored track, all with the scenario's world probabilities."""
    _, _, tid, traj, prob = entry
    return dict(zip(tid, ((t, prob) for t in traj))) if worlds else {tid: (traj, prob)}


def entry_rows(scenarios: Iterable[Entry], worlds: bool) -> Iterator[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(scenario_id, track_id, traj [K, F, 2], prob [K])`` per track of the entries: the rows of
    :func:`proin_pyg.io.av2_parquet.write_av2_parquet` (with ``worlds=worlds``)."""
    for entry in scenarios:
        for track_id, (traj, prob) in entry_agents(entry, worlds).items():
            yield entry[0], track_id, traj, prob


def _report_fallbacks(scenarios: list[tuple]) -> list[tuple[str, str, str, np.ndarray, np.ndarray]]:
    """Name and count the scenarios with a replaced forecast; drop (and name) non-finite ones."""
    replaced = [s[0] for s in scenarios if s[5]]
    bad = [s[0] for s in scenarios if not (np.isfinite(s[3]).all() and np.isfinite(s[4]).all())]
    lines = []
    if replaced:
        lines.append(f"{len(replaced)} of {len(scenarios)} scenarios had a non-finite forecast and got a "
                     f"constant-velocity forecast instead: {', '.join(map(str, replaced))}")
    if bad:
        lines.append(f"{len(bad)} of {len(scenarios)} scenarios are LEFT OUT of the file: their forecast "
                     f"is not finite even by constant velocity: {', '.join(map(str, bad))}")
    for line in lines:
        log.warning(line)
        print(f"WARNING: {line}", file=sys.stderr)
    left_out = set(bad)
    return [s[:5] for s in scenarios if s[0] not in left_out]


def _flatten(predictions: Any) -> list[Any]:
    """Lightning returns a list of batch outputs, or a list of such lists with several loaders."""
    if predictions and isinstance(predictions[0], list):
        return [b for group in predictions for b in group]
    return list(predictions)
