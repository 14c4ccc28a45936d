"""Argoverse 1 / 2 motion-forecasting datasets over the official folder layouts, and their base
class :class:`ScenarioDataset` (a new dataset: a subclass naming its layout and its builder). The
engine that processes them (pool, skip ledger, input records, hashes) is
:mod:`~proin_pyg.data.processing`.

Each scenario is processed once into one compact file (:mod:`proin_pyg.data.storage`) under
``root/processed/<split>-<hash>/`` (or ``processed_root/<split>-<hash>/``, so that a read-only data
root can be used), where the hash covers every argument that changes the processed graph
(dataset, dilations, crop, T, F, pre_transform, storage format, the data root when
``processed_root`` is given, and for AV1 the content hashes of the city map files in ``map_dir``).
Processing

- runs in ``num_workers`` processes (each parses a city map at most once: the readers cache maps
  per process and pool workers live for the whole run), with a tqdm progress bar;
- is resumable: only scenarios without a processed file (and not recorded as skipped) are built;
- is atomic: files appear under their final name only when complete (fsynced, then renamed), and
  temporary files left by a killed run are removed at the next start; those of a process still
  running on the same root are left alone (:func:`proin_pyg.files.remove_stale_temporaries`);
- heals: a processed file found empty, truncated or altered when loaded (its header holds its
  length and a checksum) is rebuilt from its raw input, with a warning naming it;
- checks the scenario ids from the split listing first (AV1: CSV stems must be distinct integers;
  AV2: ``<folder>/scenario_<folder>.parquet`` must exist), before reading any scene;
- skips bad inputs (the builders raise :class:`ScenarioError`) unless ``strict``: they are
  counted per reason, printed and logged, and listed in ``skipped.json`` in the processed folder
  with their cause (``kind``: ``input``, ``map`` or ``name``; the file at fault and its size and
  mtime). A skip is retried when that file has changed (a fixed CSV, map JSON or city map).

Nothing is downloaded: a missing or wrongly laid-out root raises ``FileNotFoundError`` that says
what to download and the layout expected.
"""
from __future__ import annotations

import errno
import functools
import hashlib
import json
import logging
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch_geometric.data import Dataset
from tqdm import tqdm

from . import av1, av2
from .av1 import build_av1_scene, load_city_map, map_file_city
from .av2 import build_av2_scene
from .errors import LimitError, ScenarioError
from .scene_builder import ScenarioGraph, SceneLimits
from proin_pyg.files import TEMP_PREFIX, atomic_write_bytes, remove_stale_temporaries

from . import processing
from .processing import (ARGS_FILE, INPUTS_FILE, MAP_FILE_PATTERNS, SKIPPED_FILE,
                         STORAGE_VERSION, capped_workers, file_sha1, file_stamp, input_stamp,
                         map_files_identity, scene_sizes, stem_key, transform_key, usable_cpus)
from .storage import SUFFIX, CorruptSceneError, load_scene
from .transforms import transform_fresh

log = logging.getLogger(__name__)

__all__ = ["ARGS_FILE", "INPUTS_FILE", "MAP_FILE_PATTERNS", "SKIPPED_FILE", "STORAGE_VERSION",
           "Argoverse1Dataset", "Argoverse2Dataset", "ScenarioDataset", "capped_workers", "file_sha1",
           "input_stamp", "map_files_identity", "scene_sizes", "transform_key", "usable_cpus"]

# ----------------------------------------------------------------------------------------------
# datasets


class ScenarioDataset(Dataset):
    """Base class: one processed file per scenario of ``root/<split>``.

    Subclasses define the raw layout (:meth:`_raw_items`, :meth:`_check_layout`), the builder
    (:meth:`_builder`) and the class attributes below.

    Args:
        root: dataset root (official layout, see the subclasses).
        split: split folder name (``train``, ``val``, ``test``, ``forecasting_sample``, ...).
        transform: applied to each loaded scene (e.g. :class:`~proin_pyg.data.transforms.InteractionGraph`).
        pre_transform: applied once before saving (part of the processed-folder hash).
        dilations: ``pre_d`` / ``suc_d`` hops (default: the class's ``default_dilations``).
        crop: half side (m) of the square around the focal agent kept in the scene.
        num_workers: processing processes (0: in this process), at most the usable CPUs.
        subset: keep only the first ``subset`` scenarios (in sorted order).
        strict: re-raise the first :class:`ScenarioError` instead of skipping the input.
        force_reload: delete this configuration's processed files and rebuild them.
        log: print progress and the skipped summary.
        processed_root: folder for the processed files (default ``root/processed``); nothing is
            then written under ``root``.
        max_agents / max_lane_nodes / max_relation_edges: size caps of one scene
            (:class:`~proin_pyg.data.scene.SceneLimits`, defaults far above the real scenes'); a
            scene beyond one is a counted skip. Not part of the folder's hash: a change applies to
            the processed scenes from their recorded sizes, and retries the skips it concerns.
        keep_scored: keep every scored agent, wherever it is, with the lanes within
            ``scored_margin`` m of it (the crop widens for that scene:
            :func:`~proin_pyg.data.scene_builder.scored_crop`; the multi-agent task). Part of the
            folder's hash only when on.
        scored_margin: metres of lanes kept around the farthest scored agent (``keep_scored``).

    A processed scene whose raw input's size or mtime changed since it was built (the CSV, or a
    file of the AV2 scenario folder: parquet, map JSON) is rebuilt when the dataset is opened; the
    stamps are kept in :data:`INPUTS_FILE`.
    """

    agent_types: ClassVar[list[str]] = []
    #: type vocabulary the network embeds (``agent.type`` < it); 0: no type embedding
    num_agent_types: ClassVar[int] = 0
    lane_feature_names: ClassVar[list[str]] = []
    num_hist: ClassVar[int] = 0
    num_future: ClassVar[int] = 0
    default_dilations: ClassVar[tuple[int, ...]] = (1, 2, 4)

    def __init__(self, root: str | os.PathLike, split: str, transform: Callable | None = None,
                 pre_transform: Callable | None = None, dilations: Sequence[int] | None = None,
                 crop: float = 100.0, num_workers: int = 0, subset: int | None = None,
                 strict: bool = False, force_reload: bool = False, log: bool = True,
                 processed_root: str | os.PathLike | None = None,
                 max_agents: int = SceneLimits.max_agents,
                 max_lane_nodes: int = SceneLimits.max_lane_nodes,
                 max_relation_edges: int = SceneLimits.max_relation_edges,
                 keep_scored: bool = False, scored_margin: float = 50.0) -> None:
        self.split = str(split)
        self.keep_scored, self.scored_margin = bool(keep_scored), float(scored_margin)
        self.limits = SceneLimits(int(max_agents), int(max_lane_nodes), int(max_relation_edges))
        self.processed_root = None if processed_root is None else os.path.abspath(processed_root)
        self.dilations = tuple(int(d) for d in (dilations or self.default_dilations))
        self.crop = float(crop)
        self.num_workers = int(num_workers)
        self.subset = None if subset is None else int(subset)
        self.strict = bool(strict)
        self.skipped: dict[str, str] = {}
        #: Why each skip happened: {name: {"kind": "input" | "map" | "name", "file": the file at
        #: fault, "stamp": its [size, mtime_ns] then}} (kept in ``skipped.json``).
        self.skip_causes: dict[str, dict[str, Any]] = {}
        #: Filled by a run that processed something: processed, skipped, bytes, wall_s, and
        #: task_s (per-scene seconds: build + pre_transform + save, including map loading).
        self.processing_stats: dict[str, Any] = {}
        #: {name: [input stamp, agents, lane nodes, stored edges, largest relation]} (INPUTS_FILE)
        self.records: dict[str, list] = {}
        root = os.fspath(root)
        self._check_layout(Path(root))
        super().__init__(root, transform, pre_transform, None, log=log, force_reload=force_reload)
        self._raw = self._raw_items()
        if self.subset is not None:
            self._raw = self._raw[: max(self.subset, 0)]
        #: the scenario name of each raw input (``_name``), computed once per open
        self._raw_names = [self._name(raw) for raw in self._raw]
        self._prepare()
        self._names = [name for name in self._raw_names if name not in self.skipped]

    # ---- layout (subclasses) -----------------------------------------------------------------

    def _check_layout(self, root: Path) -> None:
        raise NotImplementedError

    def _raw_items(self) -> list[str]:
        """Sorted raw inputs of the split (paths of files or scenario folders)."""
        raise NotImplementedError

    def _builder(self) -> tuple[Callable[..., ScenarioGraph], dict[str, Any]]:
        """(scene builder, its keyword arguments besides the raw path)."""
        raise NotImplementedError

    def _build_args(self) -> tuple[Callable[..., ScenarioGraph], dict[str, Any]]:
        """:meth:`_builder` with this dataset's size caps."""
        build, kwargs = self._builder()
        scored = {"keep_scored": True, "scored_margin": self.scored_margin} if self.keep_scored else {}
        return build, {**kwargs, "limits": self.limits, **scored}

    def _bad_ids(self) -> dict[str, str]:
        """{raw input: problem} of inputs whose name cannot be a scenario id, found from the split
        listing alone (before any scene is read); they are skipped (or raise when ``strict``)."""
        return {}

    @staticmethod
    def _name(raw: str) -> str:
        """Scenario name of a raw input (file stem or folder name): ``Path(raw).stem``."""
        return _stem(raw)

    # ---- PyG Dataset ------------------------------------------------------------------------

    @property
    def raw_dir(self) -> str:
        return os.path.join(self.root, self.split)

    @property
    def processed_dir(self) -> str:
        base = self.processed_root or os.path.join(self.root, "processed")
        return os.path.join(base, f"{self.split}-{self.config_hash()}")

    @property
    def raw_file_names(self) -> list[str]:
        return [os.path.relpath(raw, self.raw_dir) for raw in self._raw]

    @property
    def processed_file_names(self) -> list[str]:
        return [name + SUFFIX for name in self._names]

    def len(self) -> int:
        return len(self._names)

    @functools.cached_property
    def _folder(self) -> str:
        """``processed_dir`` once: hashing the config for every scene cost a few % of loading."""
        return self.processed_dir

    def get(self, idx: int) -> ScenarioGraph:
        path = os.path.join(self._folder, self._names[idx] + SUFFIX)
        try:
            return load_scene(path, ScenarioGraph)
        except CorruptSceneError as err:
            return self._rebuild(idx, err)

    def _rebuild(self, idx: int, err: CorruptSceneError) -> ScenarioGraph:
        """Process scene ``idx`` again after its file was found corrupt; errors name both files."""
        raw = self.raw_path(idx)
        log.warning("%s; rebuilding it from %s", err, raw)
        build, kwargs = self._build_args()
        _, problem, *_ = processing.process_one((build, raw, str(err.path), kwargs, self.pre_transform))
        if problem is not None:
            raise RuntimeError(f"{err}; rebuilding it from {raw} failed: {problem}") from err
        return load_scene(err.path, ScenarioGraph)

    def __getitem__(self, idx: Any) -> Any:
        """As PyG's: the scene (transformed) for an integer, a subset for a slice or index list;
        the transform gets the freshly loaded graph without the defensive copies of
        ``BaseTransform.__call__`` (:func:`~proin_pyg.data.transforms.transform_fresh`)."""
        if isinstance(idx, (int, np.integer)) or (isinstance(idx, torch.Tensor) and idx.dim() == 0):
            data = self.get(self.indices()[idx])
            return data if self.transform is None else transform_fresh(self.transform, data)
        return super().__getitem__(idx)

    def sizes(self) -> np.ndarray:
        """int64 [len, 3]: (agents, lane nodes, stored edges) of each scene in index order, from
        the processed folder's records (a scene without one is loaded to count them)."""
        out = np.zeros((len(self._names), 3), dtype=np.int64)
        for i, name in enumerate(self._names):
            record = self.records.get(name, [])
            if len(record) < 4:
                record = [None, *scene_sizes(self.get(i))]
            out[i] = record[1:4]
        return out

    def raw_path(self, idx: int) -> str:
        """The raw input (AV1 CSV / AV2 scenario folder) of scene ``idx`` (O(1): a name -> input
        index built at the first call)."""
        return self._raw_index[self._names[idx]]

    @functools.cached_property
    def _raw_index(self) -> dict[str, str]:
        """{scenario name: its raw input} (the first input of a name, as a scan finds it)."""
        index: dict[str, str] = {}
        for raw, name in zip(self._raw, self._raw_names):
            index.setdefault(name, raw)
        return index

    def __repr__(self) -> str:
        """``Argoverse1Dataset(17, split='train', T=20, F=30, dilations=(1, 2, 4))``, plus the
        skipped count when inputs were skipped and the transform when there is one."""
        parts = [str(len(self)), f"split={self.split!r}", f"T={self.num_hist}",
                 f"F={self.num_future}", f"dilations={self.dilations}"]
        if self.skipped:
            parts.append(f"skipped={len(self.skipped)}")
        if self.transform is not None:
            parts.append(f"transform={self.transform!r}")
        return f"{type(self).__name__}({', '.join(parts)})"

    @property
    def scenario_ids(self) -> list[str]:
        """Names (AV1 CSV stems / AV2 scenario ids) of the scenes, in index order."""
        return list(self._names)

    # ---- processing ---------------------------------------------------------------------------

    def config(self) -> dict[str, Any]:
        """Everything that changes the processed graphs (hashed into the folder name)."""
        return {"dataset": type(self).__name__, "storage": STORAGE_VERSION,
                "dilations": list(self.dilations), "crop": self.crop, "num_hist": self.num_hist,
                "num_future": self.num_future,
                "pre_transform": transform_key(self.pre_transform),
                **({"root": os.path.abspath(self.root)} if self.processed_root else {}),
                **({"keep_scored": True, "scored_margin": self.scored_margin} if self.keep_scored else {})}

    def config_hash(self) -> str:
        text = json.dumps(self.config(), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:10]

    def _open_folder(self) -> Path:
        """The processed folder, emptied first with ``force_reload`` and created when missing.

        Raises:
            ValueError: ``force_reload`` on a folder that is a link (never deleted through).
            PermissionError: the folder cannot be created or written (says to set processed_root).
        """
        out_dir = Path(self.processed_dir)
        if self.force_reload and out_dir.is_symlink():
            raise ValueError(f"{out_dir} is a link to {os.readlink(out_dir)}: force_reload does not "
                             "delete through a link; remove the link (or empty the folder it "
                             "points to) and rerun")
        if self.force_reload and out_dir.exists():
            shutil.rmtree(out_dir)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            writable = os.access(out_dir, os.W_OK)
            problem = "" if writable else "not writable"
        except OSError as exc:
            problem = exc.strerror or str(exc)
        if problem:
            where = ("set processed_root (data module: --data.init_args.processed_root) to a "
                     "writable folder" if self.processed_root is None
                     else "choose a writable processed_root")
            raise PermissionError(f"{out_dir}: cannot write the processed scenes there ({problem}): "
                                  f"{where}")
        return out_dir

    def _prepare(self) -> None:
        """Process every raw input without an up-to-date processed file (resumably, atomically)."""
        out_dir = self._open_folder()
        listing = os.listdir(out_dir)  # once: a full split's folder holds 200k scenes
        temporaries = [n for n in listing if n.startswith(TEMP_PREFIX)]
        # left by a killed run; never a running process's
        remove_stale_temporaries(out_dir, names=temporaries)
        self._skips_changed = False
        self.skipped = self._read_skipped()
        if self.strict:
            self.skipped, self.skip_causes = {}, {}  # retried, so that they raise
        bad_ids = self._bad_ids()
        if bad_ids and self.strict:
            raw, problem = next(iter(bad_ids.items()))
            raise ScenarioError(raw, problem)
        bad_names = {self._name(raw) for raw in bad_ids}
        for name in [n for n, c in self.skip_causes.items() if c["kind"] == "name" and n not in bad_names]:
            del self.skipped[name], self.skip_causes[name]  # e.g. the other CSV of a duplicate id is gone
            self._skips_changed = True
        new_skipped = {self._name(raw): problem for raw, problem in bad_ids.items()
                       if self.skipped.get(self._name(raw)) != problem}
        self.skipped.update(new_skipped)
        self.skip_causes.update({self._name(raw): {"kind": "name", "file": raw, "stamp": None}
                                 for raw in bad_ids})
        existing = set(listing)
        existing.difference_update(n for n in temporaries if not os.path.lexists(out_dir / n))
        records_changed, capped = self._check_records(out_dir, existing, new_skipped)
        todo = [raw for raw, name in zip(self._raw, self._raw_names)
                if name + SUFFIX not in existing and name not in self.skipped]
        if todo:
            if not (out_dir / ARGS_FILE).exists():
                atomic_write_bytes(out_dir / ARGS_FILE, json.dumps(self.config(), indent=1).encode())
            try:
                new_skipped.update(self._run(todo, out_dir))
            finally:
                self._write_records()
        elif records_changed:
            self._write_records()
        if new_skipped or self.strict or self._skips_changed:
            self.skipped.update(new_skipped)
            self._write_skipped()
        if new_skipped:
            self._report(new_skipped, len(todo) + len(bad_ids) + capped)
        elif self.skipped:
            self._say(f"{type(self).__name__}[{self.split}]: {len(self.skipped)} inputs skipped "
                      f"earlier ({Path(self.processed_dir) / SKIPPED_FILE})", warn=False)

    def _check_records(self, out_dir: Path, existing: set[str], new_skipped: dict[str, str]
                       ) -> tuple[bool, int]:
        """Compare the processed scenes with :data:`INPUTS_FILE`: a scene whose input changed since
        it was built is deleted from ``existing`` (so rebuilt), one beyond the current size caps
        becomes a skip (into ``new_skipped``), one without a record (built by an older version, or
        by a run killed before writing the records) gets its input's current stamp. Returns
        (whether the records changed, how many scenes the caps skipped)."""
        self.records = self._read_records()
        changed: list[str] = []
        adopted = capped = 0
        for raw, name in zip(self._raw, self._raw_names):
            if name + SUFFIX not in existing or name in self.skipped:
                continue
            record = self.records.get(name)
            if record is None:
                self.records[name] = [input_stamp(raw)]
                adopted += 1
            elif record[0] != input_stamp(raw):
                changed.append(raw)
                existing.discard(name + SUFFIX)
                (out_dir / (name + SUFFIX)).unlink(missing_ok=True)
                del self.records[name]
            elif len(record) == 6:
                problem = self.limits.problem(agents=record[1], lane_nodes=record[2],
                                              edges={record[5]: record[4]})
                if problem is not None and self.strict:
                    raise LimitError(raw, problem)
                if problem is not None:
                    new_skipped[name] = problem
                    capped += 1
                    self.skip_causes[name] = {"kind": "limit", "file": raw, "stamp": file_stamp(raw),
                                              "limits": self.limits.as_dict()}
        if changed:
            self._say(f"{type(self).__name__}[{self.split}]: {len(changed)} scenes whose input "
                      f"changed since they were processed are rebuilt (first: {changed[0]})")
        return bool(changed or adopted), capped

    def _read_records(self) -> dict[str, list]:
        return processing.read_records(self.processed_dir)

    def _write_records(self) -> None:
        """Write :data:`INPUTS_FILE` (:func:`~proin_pyg.data.processing.write_records`)."""
        processing.write_records(self.processed_dir, set(self._raw_names), self.records)

    def _run(self, todo: list[str], out_dir: Path) -> dict[str, str]:
        """Process ``todo``; returns {scenario name: problem} of the skipped ones."""
        build, kwargs = self._build_args()
        names = dict(zip(todo, map(self._name, todo)))  # {raw: scenario name}
        folder = str(out_dir)
        tasks = [(build, raw, os.path.join(folder, name + SUFFIX), kwargs, self.pre_transform)
                 for raw, name in names.items()]
        skipped: dict[str, str] = {}
        task_s: list[float] = []
        nbytes = 0
        start = time.perf_counter()
        bar = tqdm(total=len(tasks), desc=f"Processing {type(self).__name__}[{self.split}]",
                   unit="scene", disable=not self.log, file=sys.stderr)
        try:
            for raw, problem, size, seconds, fault, record in self._results(tasks):
                bar.update()
                task_s.append(seconds)
                nbytes += size
                if problem is None:
                    self.records[names[raw]] = record
                    continue
                if self.strict:
                    raise ScenarioError(raw, problem)
                name = names[raw]
                skipped[name] = problem
                kind, file = fault
                self.skip_causes[name] = {"kind": kind, "file": file, "stamp": file_stamp(file),
                                          "input": raw, "input_stamp": file_stamp(raw)}
                if kind == "limit":
                    self.skip_causes[name]["limits"] = self.limits.as_dict()
        except OSError as exc:
            if exc.errno != errno.ENOSPC:
                raise
            done = len(task_s) - len(skipped)
            left = len(tasks) - len(task_s)
            mean = nbytes / done if done else 0
            need = f"; about {int(mean * left)} more bytes for the {left} scenes left" if mean else ""
            raise OSError(errno.ENOSPC, f"{exc.strerror}{need}: free space there or set "
                                        "processed_root to another disk") from None
        finally:
            bar.close()
        self.processing_stats = {"processed": len(task_s) - len(skipped), "skipped": len(skipped),
                                 "bytes": nbytes, "wall_s": time.perf_counter() - start,
                                 "task_s": task_s}
        return skipped

    def _results(self, tasks: list[tuple]) -> Any:
        """:func:`~proin_pyg.data.processing.results`: in a pool when ``num_workers`` > 0."""
        return processing.results(tasks, self.num_workers, self._warm_caches)

    def _warm_caches(self) -> None:
        """Load shared per-process inputs (AV1 city maps) before forking workers."""

    def _read_skipped(self) -> dict[str, str]:
        """The recorded skips whose cause still holds (:func:`~proin_pyg.data.processing.read_skipped`)."""
        kept, self.skip_causes, self._skips_changed = processing.read_skipped(self.processed_dir,
                                                                              self.limits)
        return kept

    def _write_skipped(self) -> None:
        processing.write_skipped(self.processed_dir, self.skipped, self.skip_causes)

    def _report(self, skipped: dict[str, str], total: int) -> None:
        self._say(processing.skip_report(f"{type(self).__name__}[{self.split}]", skipped, total,
                                         self.processed_dir))

    def _say(self, text: str, warn: bool = True) -> None:
        """Log ``text`` (a warning, else info) and print it to stderr when ``log``."""
        if log.hasHandlers():  # otherwise logging's last-resort handler would print it twice
            log.log(logging.WARNING if warn else logging.INFO, text)
        if self.log:
            print(text, file=sys.stderr)


def _basename(raw: str) -> str:
    """``Path(raw).name`` without building a Path (a full split names 200k inputs per open)."""
    name = raw.rpartition(os.sep)[2]
    return name if name not in ("", ".", "..") else Path(raw).name


def _stem(raw: str) -> str:
    """``Path(raw).stem``, as :func:`_basename` (a name's last suffix removed, a leading dot kept)."""
    name = _basename(raw)
    dot = name.rfind(".")
    return name[:dot] if 0 < dot < len(name) - 1 else name


def _any_csv(folder: Path) -> bool:
    """``any(folder.glob("*.csv"))``, stopping at the first (glob lists the whole folder first)."""
    with os.scandir(folder) as entries:
        return any(e.name.endswith(".csv") for e in entries)


def _child(folder: str, name: str) -> str:
    """``str(Path(folder) / name)`` of a normalised ``folder`` and a listed entry name."""
    return name if folder == "." else os.path.join(folder, name)


def _is_dir(entry: os.DirEntry) -> bool:
    """``Path.is_dir()`` of a listed entry (following links; False when it cannot be read)."""
    try:
        return entry.is_dir()
    except OSError:
        return False


_AV1_HELP = """\
Argoverse 1.1 motion forecasting data not found: {problem}.
Download (nothing is downloaded automatically) from https://www.argoverse.org/av1.html:
  forecasting_train_v1.1.tar.gz, forecasting_val_v1.1.tar.gz, forecasting_test_v1.1.tar.gz
  and hd_maps.tar.gz, and unpack them so that
  {root}/
    train/data/*.csv   val/data/*.csv   test_obs/data/*.csv (or the split name you pass)
    map_files/pruned_argoverse_{{MIA_10316,PIT_10314}}_vector_map.xml, *_halluc_bbox_table.npy,
              *_tableidx_to_laneid_map.json
  (or pass map_dir= where map_files/ lives)."""

_AV2_HELP = """\
Argoverse 2 motion forecasting data not found: {problem}.
Download (nothing is downloaded automatically) the Argoverse 2 Motion Forecasting Dataset from
https://www.argoverse.org/av2.html (train.tar, val.tar, test.tar), unpacked so that
  {root}/
    train/<scenario_id>/scenario_<scenario_id>.parquet
    train/<scenario_id>/log_map_archive_<scenario_id>.json
    val/...   test/..."""


class Argoverse1Dataset(ScenarioDataset):
    r"""The `Argoverse 1.1 motion forecasting <https://www.argoverse.org/av1.html>`_ dataset:
    one heterogeneous graph (:class:`~proin_pyg.data.ScenarioGraph`) per 5 s sequence, T = 20
    observed steps and F = 30 future steps at 10 Hz, in a frame centred on the focal agent at
    step T with the x-axis along its motion (``world = scene @ rotation[0].T + origin``).

    Files: ``root/<split>/data/*.csv`` (sorted numerically by stem) and the HD map in ``map_dir``
    (default ``root/map_files``). Each scenario is processed once (see the module docstring);
    nothing is downloaded. The graph holds (``docs/schema.md`` has every field):

    ==================================  ==================================================
    store                               attributes (shapes)
    ==================================  ==================================================
    graph                               ``scenario_id`` (CSV stem), ``city`` (``MIA`` /
                                        ``PIT``), ``origin`` [1, 2], ``rotation`` [1, 2, 2]
    ``agent`` (N)                       ``x`` [N, 20, 3] per-step (dx, dy, valid), ``pos``
                                        [N, 2] at T, ``y`` [N, 30, 2], ``y_valid`` [N, 30],
                                        ``is_focal`` [N], ``is_scored`` [N], ``type`` [N],
                                        ``track_id`` (N str)
    ``lane`` (L, centerline segments)   ``x`` [L, 8] = (Δx, Δy, Cx, Cy, turn_left,
                                        turn_right, is_intersection, has_traffic_control),
                                        ``pos`` [L, 2], ``lane_id`` [L]
    (lane, pre_d / suc_d, lane)         ``edge_index`` [2, E], d in ``dilations`` (1, 2, 4):
                                        d hops along the predecessor / successor chain
    (lane, left / right, lane)          ``edge_index`` [2, E]: the neighbour lane's nearest
                                        node
    ==================================  ==================================================

    The interaction edges come from the ``transform``
    :class:`~proin_pyg.data.InteractionGraph` (each with ``edge_attr`` [E, 2] = source −
    target position): (lane, to, agent) by ProIn's dynamic range, (agent, to, agent) within
    100 m, (agent, to, lane) within 7 m. ``InteractionGraph()`` output has exactly the node types
    ``agent`` and ``lane``, both with features and incoming edges, so ``to_hetero`` and
    ``HeteroConv`` apply directly; :class:`~proin_pyg.data.FlattenHistory` gives the agents a
    2-D ``x`` [N, 60].

    Per-scene statistics of the real samples: ``docs/schema.md`` (Measured sizes).

    Args:
        root (str): dataset root holding ``<split>/data/*.csv``; processed files go to
            ``root/processed/``.
        split (str): split folder (``train``, ``val``, ``test_obs``, ``forecasting_sample``).
        map_dir (str, optional): the ``map_files`` folder. (default: ``root/map_files``)
        transform (callable, optional): applied to every loaded graph, e.g.
            :class:`~proin_pyg.data.InteractionGraph`. (default: :obj:`None`)
        pre_transform (callable, optional): applied once before saving. (default: :obj:`None`)
        dilations (list[int], optional): ``pre_d`` / ``suc_d`` hops. (default: ``(1, 2, 4)``)
        crop (float): half side (m) of the square kept around the focal agent. (default: 100)
        num_workers (int): processing processes. (default: 0)
        subset (int, optional): only the first ``subset`` sequences. (default: :obj:`None`)
        strict (bool): raise on the first bad input instead of skipping it. (default: :obj:`False`)
        force_reload (bool): rebuild the processed files. (default: :obj:`False`)
        log (bool): print progress and skipped inputs. (default: :obj:`True`)

    Example (the official train split)::

        >>> ds = Argoverse1Dataset("data/argoverse1", "train")
        >>> ds
        Argoverse1Dataset(205942, split='train', T=20, F=30, dilations=(1, 2, 4))
        >>> ds[0]["agent"].x.shape   # [N, T, 3]
        torch.Size([6, 20, 3])
    """

    agent_types = list(av1.AGENT_TYPES)
    num_agent_types = 0  # OBJECT_TYPE is the role (AV / AGENT / OTHERS), not a class: not embedded (§IV-A)
    lane_feature_names = list(av1.LANE_FEATURES)
    num_hist = 20
    num_future = 30
    default_dilations = (1, 2, 4)

    def __init__(self, root: str | os.PathLike, split: str, map_dir: str | os.PathLike | None = None,
                 transform: Callable | None = None, pre_transform: Callable | None = None,
                 dilations: Sequence[int] | None = None, crop: float = 100.0, num_workers: int = 0,
                 subset: int | None = None, strict: bool = False, force_reload: bool = False,
                 log: bool = True, processed_root: str | os.PathLike | None = None,
                 max_agents: int = SceneLimits.max_agents,
                 max_lane_nodes: int = SceneLimits.max_lane_nodes,
                 max_relation_edges: int = SceneLimits.max_relation_edges) -> None:
        self.map_dir = os.fspath(map_dir) if map_dir is not None else os.path.join(root, "map_files")
        super().__init__(root, split, transform, pre_transform, dilations, crop, num_workers,
                         subset, strict, force_reload, log, processed_root, max_agents,
                         max_lane_nodes, max_relation_edges)

    @property
    def raw_dir(self) -> str:
        return os.path.join(self.root, self.split, "data")

    def _check_layout(self, root: Path) -> None:
        def fail(problem: str) -> None:
            raise FileNotFoundError(_AV1_HELP.format(problem=problem, root=root))
        data = root / self.split / "data"
        if not root.is_dir():
            fail(f"root {root} does not exist")
        if not data.is_dir():
            fail(f"{data} does not exist")
        if not _any_csv(data):
            fail(f"{data} has no .csv files")
        maps = Path(self.map_dir)
        if not maps.is_dir() or not any(maps.glob("*_vector_map.xml")):
            fail(f"no *_vector_map.xml in map folder {maps}")

    def _raw_items(self) -> list[str]:
        """``root/<split>/data/*.csv`` in :func:`stem_key` order of their stems (one listing)."""
        folder = str(Path(self.raw_dir))
        with os.scandir(folder) as entries:
            names = [e.name for e in entries if e.name.endswith(".csv")]  # as glob("*.csv")
        names.sort(key=lambda name: stem_key(_stem(name)))
        return [_child(folder, name) for name in names]

    def config(self) -> dict[str, Any]:
        """The base configuration plus the content hashes of the city map files (``map_dir``):
        graphs built from other maps, or from a map file changed since, go to another folder."""
        return {**super().config(), "maps": self._maps_identity}

    @functools.cached_property
    def _maps_identity(self) -> dict[str, str]:
        return map_files_identity(self.map_dir)

    def _bad_ids(self) -> dict[str, str]:
        """CSV stems that are not an integer sequence id, that the leaderboard h5 cannot hold
        exactly (beyond 2^53: float64 ids), or that name the same id as another CSV (``7.csv`` and
        ``007.csv``): the leaderboard file keys scenarios by that integer."""
        from proin_pyg.io.av1_h5 import seq_id_problem

        bad: dict[str, str] = {}
        by_id: dict[int, list[str]] = {}
        for raw, stem in zip(self._raw, self._raw_names):
            if stem.isascii() and stem.isdigit():
                seq_id = int(stem)
                problem = seq_id_problem(seq_id)
                if problem is None:
                    by_id.setdefault(seq_id, []).append(raw)
                else:
                    bad[raw] = problem
            else:
                bad[raw] = (f"file name {stem!r} is not an integer sequence id "
                            "(AV1 names its CSVs <seq_id>.csv)")
        for seq_id, raws in by_id.items():
            if len(raws) > 1:
                names = ", ".join(Path(r).name for r in raws)
                bad.update({raw: f"sequence id {seq_id} is named by several CSVs: {names}"
                            for raw in raws})
        return bad

    def _warm_caches(self) -> None:
        for path in sorted(Path(self.map_dir).glob("pruned_argoverse_*_vector_map.xml")):
            city = map_file_city(path.name)
            if city is None:
                continue
            try:
                load_city_map(self.map_dir, city)
            except ScenarioError:
                pass  # reported per scenario by the workers

    def _builder(self) -> tuple[Callable[..., ScenarioGraph], dict[str, Any]]:
        return build_av1_scene, {"map_dir": self.map_dir, "num_hist": self.num_hist,
                                 "num_future": self.num_future, "crop": self.crop,
                                 "dilations": self.dilations}


class Argoverse2Dataset(ScenarioDataset):
    r"""The `Argoverse 2 motion forecasting <https://www.argoverse.org/av2.html>`_ dataset: one
    heterogeneous graph (:class:`~proin_pyg.data.ScenarioGraph`) per 11 s scenario, T = 50
    observed steps and F = 60 future steps at 10 Hz, in a frame centred on the focal agent at
    step T with the x-axis along its motion (``world = scene @ rotation[0].T + origin``).

    Files: ``root/<split>/<scenario_id>/scenario_<scenario_id>.parquet`` and
    ``log_map_archive_<scenario_id>.json``. Each scenario is processed once (see the module
    docstring); nothing is downloaded. The graph holds (``docs/schema.md`` has every field):

    ==================================  ==================================================
    store                               attributes (shapes)
    ==================================  ==================================================
    graph                               ``scenario_id``, ``city`` (lower case), ``origin``
                                        [1, 2], ``rotation`` [1, 2, 2]
    ``agent`` (N)                       ``x`` [N, 50, 3] per-step (dx, dy, valid), ``pos``
                                        [N, 2] at T, ``y`` [N, 60, 2], ``y_valid`` [N, 60],
                                        ``is_focal`` [N], ``is_scored`` [N] (SCORED and
                                        FOCAL tracks), ``type`` [N] (``agent_types``),
                                        ``track_id`` (N str)
    ``lane`` (L, centerline segments)   ``x`` [L, 38] = (Δx, Δy, Cx, Cy, is_intersection,
                                        lane type one-hot ×3, left / right mark type
                                        one-hot ×15 each), ``pos`` [L, 2], ``lane_id`` [L]
    (lane, pre_d / suc_d, lane)         ``edge_index`` [2, E], d in ``dilations`` (1, 2, 4,
                                        8): d hops along the predecessor / successor chain
    (lane, left / right, lane)          ``edge_index`` [2, E] from the left / right lane
    ==================================  ==================================================

    Test splits have no future (``y_valid`` all False). The interaction edges and the use with
    ``to_hetero`` / ``HeteroConv`` are as for :class:`Argoverse1Dataset`;
    :class:`~proin_pyg.data.FlattenHistory` gives the agents a 2-D ``x`` [N, 150].

    Per-scene statistics of the real samples: ``docs/schema.md`` (Measured sizes).

    Args:
        root (str): dataset root holding ``<split>/<scenario_id>/``; processed files go to
            ``root/processed/``.
        split (str): split folder (``train``, ``val``, ``test``).
        dilations (list[int], optional): ``pre_d`` / ``suc_d`` hops. (default: ``(1, 2, 4, 8)``)
        transform, pre_transform, crop, num_workers, subset, strict, force_reload, log: as for
            :class:`Argoverse1Dataset` (``subset`` counts scenarios sorted by id).
    """

    agent_types = list(av2.OBJECT_TYPES)
    num_agent_types = len(av2.OBJECT_TYPES)  # the object types, embedded (§IV-A)
    lane_feature_names = list(av2.LANE_FEATURES)
    num_hist = 50
    num_future = 60
    default_dilations = (1, 2, 4, 8)

    @staticmethod
    def _name(raw: str) -> str:
        """The scenario folder's name (``Path(raw).name``)."""
        return _basename(raw)

    def _check_layout(self, root: Path) -> None:
        def fail(problem: str) -> None:
            raise FileNotFoundError(_AV2_HELP.format(problem=problem, root=root))
        split = root / self.split
        if not root.is_dir():
            fail(f"root {root} does not exist")
        if not split.is_dir():
            fail(f"{split} does not exist")
        if not any(split.glob("*/scenario_*.parquet")):
            fail(f"no <scenario_id>/scenario_*.parquet under {split}")

    def _raw_items(self) -> list[str]:
        """The scenario folders of ``root/<split>`` sorted by name (one listing; links to folders
        count, as ``Path.is_dir``)."""
        folder = str(Path(self.raw_dir))
        with os.scandir(folder) as entries:
            names = [e.name for e in entries if _is_dir(e)]
        return [_child(folder, name) for name in sorted(names)]

    def _bad_ids(self) -> dict[str, str]:
        """Scenario folders without ``scenario_<folder name>.parquet`` (the parquet's own
        ``scenario_id`` is checked against its name when it is read)."""
        bad: dict[str, str] = {}
        for raw in self._raw:
            name = Path(raw).name
            if not os.path.isfile(os.path.join(raw, f"scenario_{name}.parquet")):
                found = sorted(p.name for p in Path(raw).glob("scenario_*.parquet"))
                bad[raw] = (f"folder name does not match its scenario: expected "
                            f"scenario_{name}.parquet, found {found or 'none'}")
        return bad

    def _builder(self) -> tuple[Callable[..., ScenarioGraph], dict[str, Any]]:
        return build_av2_scene, {"num_hist": self.num_hist, "num_future": self.num_future,
                                 "crop": self.crop, "dilations": self.dilations}
