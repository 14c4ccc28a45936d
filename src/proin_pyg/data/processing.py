"""The processing engine of :class:`~proin_pyg.data.datasets.ScenarioDataset`: building scenes in a
process pool, the skip ledger (``skipped.json``) and the input records (``inputs.json``) of a
processed folder, and the hashes that name it.

A processed folder ``<split>-<hash>/`` holds one ``<name>.scene`` per scene
(:mod:`~proin_pyg.data.storage`), ``args.json`` (the hashed configuration), ``inputs.json``
(:data:`INPUTS_FILE`) and ``skipped.json`` (:data:`SKIPPED_FILE`). Nothing here knows a dataset:
the builder and its arguments come with each task.
"""
from __future__ import annotations

import errno
import hashlib
import json
import logging
import multiprocessing as mp
import os
import pickle
import re
import stat
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import torch

from proin_pyg.files import atomic_write_bytes

from .errors import ScenarioError
from .scene_builder import ScenarioGraph, SceneLimits
from .storage import encode_scene, save_scene

log = logging.getLogger(__name__)

STORAGE_VERSION = 2  # .scene format 2: length + checksum in the header
SKIPPED_FILE = "skipped.json"
ARGS_FILE = "args.json"
#: {scenario name: [input stamp, agents, lane nodes, stored edges, largest relation's edges, its
#: name]}: each scene's input as it was when the scene was built, and the scene's sizes.
INPUTS_FILE = "inputs.json"

#: One task of :func:`process_one`: (builder, raw input path, output .scene path, the builder's
#: keyword arguments, pre_transform or None).
Task = tuple[Callable[..., ScenarioGraph], str, str, dict[str, Any], Callable | None]


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask, else ``os.cpu_count()``; at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def capped_workers(requested: int) -> int:
    """``requested`` worker processes, at most :func:`usable_cpus` (a config's value is a cap:
    more processes than CPUs only add memory and PyTorch's warning)."""
    return min(int(requested), usable_cpus()) if requested > 0 else 0


def input_stamp(raw: str) -> list:
    """What identifies the state of a raw input without reading it: [size, mtime_ns] of a file
    (AV1 CSV), or [[name, size, mtime_ns], ...] of the files in a scenario folder (AV2 parquet and
    map JSON); None when it is missing. A scene is rebuilt when its input's stamp changes."""
    try:
        st = os.stat(raw)  # one stat per input (a full split opens 200k of them)
        if not stat.S_ISDIR(st.st_mode):
            return [st.st_size, st.st_mtime_ns]
        with os.scandir(raw) as entries:
            found = [(e.name, e.stat()) for e in entries if e.is_file()]
    except OSError:
        return None  # type: ignore[return-value]
    return [[name, st.st_size, st.st_mtime_ns] for name, st in sorted(found)]


def scene_sizes(data: ScenarioGraph) -> list:
    """[agents, lane nodes, stored edges, largest relation's edges, its name] of a scene."""
    counts = {f"relation ({', '.join(et)})": int(data[et].edge_index.shape[1])
              for et in data.edge_types if "edge_index" in data[et]}
    largest = max(counts, key=counts.get, default="")
    agents = data["agent"].num_nodes if "agent" in data.node_types else 0
    lanes = data["lane"].num_nodes if "lane" in data.node_types else 0
    return [int(agents or 0), int(lanes or 0), sum(counts.values()), counts.get(largest, 0), largest]


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def transform_key(transform: Callable | None) -> str | None:
    """What identifies a ``pre_transform`` in the processed folder's hash.

    Its ``repr`` alone is not enough: the default one holds a memory address (a new folder every
    run), and two instances with other settings may share one (PyG's ``ToUndirected(merge=True)``
    and ``merge=False``). So the key is the repr without addresses plus the SHA-1 of the pickled
    transform (class path and settings). A transform that cannot be pickled is keyed by its repr
    when that holds no address, and refused otherwise (a lambda or a local function).

    Raises:
        ValueError: naming the transform, when it cannot be keyed.
    """
    if transform is None:
        return None
    text = repr(transform)
    try:
        state = pickle.dumps(transform, protocol=4)
    except Exception as exc:  # lambdas, local functions, open files, locks ...
        if _ADDRESS.search(text) or "<lambda>" in text or "<locals>" in text:
            raise ValueError(
                f"pre_transform {text} cannot identify its processed folder: its repr does not "
                f"state its settings and it cannot be pickled ({type(exc).__name__}: {exc}); use "
                "a module-level function or a picklable transform class") from None
        return text
    return f"{_ADDRESS.sub('', text)} #{hashlib.sha1(state).hexdigest()[:16]}"


# ----------------------------------------------------------------------------------------------
# processing one scenario (module level: runs in pool workers)


def init_worker() -> None:
    """Pool initializer: one torch thread per process (the pool provides the parallelism)."""
    torch.set_num_threads(1)


def process_one(task: Task) -> tuple[str, str | None, int, float, tuple | None, list | None]:
    """Build, pre-transform and save one scenario.

    Returns:
        (raw path, problem or None when processed, bytes written, seconds, the fault of a skip:
        (kind ``"input"`` / ``"map"`` / ``"limit"``, the file at fault) or None, the scene's
        :data:`INPUTS_FILE` record or None).

    Raises:
        OSError: ``ENOSPC`` naming the scene file and its size when the disk is full.
    """
    build, raw, out, kwargs, pre_transform = task
    start = time.perf_counter()
    stamp = input_stamp(raw)  # before reading: an edit during the build is seen at the next open
    try:
        data = build(raw, **kwargs)
    except ScenarioError as exc:
        return raw, skip_problem(raw, exc), 0, time.perf_counter() - start, (exc.kind, exc.path), None
    except Exception as exc:  # a bug, not a bad input: fail, naming the file
        raise RuntimeError(f"{raw}: processing failed: {type(exc).__name__}: {exc}") from exc
    if pre_transform is not None:
        data = pre_transform(data)
    try:
        nbytes = save_scene(data, out)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise OSError(errno.ENOSPC, f"no space left on the device of {out} to write "
                                    f"{len(encode_scene(data))} bytes") from None
    return raw, None, nbytes, time.perf_counter() - start, None, [stamp, *scene_sizes(data)]


def file_stamp(path: str) -> list[int] | None:
    """[size, mtime_ns] of a file or folder (None when missing): a skip is retried once its
    file at fault has a different stamp (fixed, replaced, or created)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def skip_problem(raw: str, exc: ScenarioError) -> str:
    """The skip problem of ``raw``: prefixed with the file at fault when that is another one
    (a map file, the parquet inside a scenario folder)."""
    if os.path.abspath(exc.path) == os.path.abspath(raw):
        return exc.problem
    return f"{exc.path}: {exc.problem}"


_UUID = re.compile(r"[0-9a-f]{8}(-[0-9a-f]{4}){3}-[0-9a-f]{12}")


def skip_reason(problem: str) -> str:
    """A skip reason for counting: the problem with numbers and quoted values generalised (a file
    named in front is reduced to its name, an AV2 scenario id in it to ``<id>``)."""
    head, sep, rest = problem.partition(": ")
    if sep and os.sep in head:
        problem = _UUID.sub("<id>", os.path.basename(head)) + sep + rest
    text = re.sub(r"'[^']*'|\"[^\"]*\"|\[[^\]]*\]", "...", problem)
    return re.sub(r"\d+(\.\d+)?", "N", text)


MAP_FILE_PATTERNS = ("pruned_argoverse_*_vector_map.xml", "*_halluc_bbox_table.npy",
                     "*_tableidx_to_laneid_map.json")
_FILE_HASHES: dict[tuple[str, int, int], str] = {}


def file_sha1(path: Path) -> str:
    """SHA-1 of a file's content, memoised per process on (resolved path, size, mtime_ns)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    digest = _FILE_HASHES.get(key)
    if digest is None:
        h = hashlib.sha1()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
        digest = _FILE_HASHES[key] = h.hexdigest()
    return digest


def map_files_identity(map_dir: str | os.PathLike) -> dict[str, str]:
    """{file name: content SHA-1} of the AV1 map files the readers use in ``map_dir``.

    Names and contents, not the folder's path: a dataset moved with its maps keeps its processed
    files; another map folder with other contents (or a map file edited in place) gets new ones.
    """
    folder = Path(map_dir)
    files = sorted({p for pattern in MAP_FILE_PATTERNS for p in folder.glob(pattern) if p.is_file()})
    return {p.name: file_sha1(p) for p in files}


def stem_key(name: str) -> tuple[int, int | str]:
    """Numeric stems first in numeric order (AV1 ``2645.csv``), then the others by name."""
    return (0, int(name)) if name.isdigit() else (1, name)


START_METHOD = "fork" if "fork" in mp.get_all_start_methods() else "spawn"


def pool_map(tasks: list[Task], num_workers: int) -> Iterator[Any]:
    """Yield :func:`process_one` results from a process pool (closed when exhausted)."""
    ctx = mp.get_context(START_METHOD)
    chunk = max(1, min(16, len(tasks) // (4 * num_workers)))
    with ctx.Pool(num_workers, initializer=init_worker) as pool:
        yield from pool.imap_unordered(process_one, tasks, chunksize=chunk)


def results(tasks: list[Task], num_workers: int, warm_caches: Callable[[], None]) -> Iterable[Any]:
    """Iterator over :func:`process_one` results (in completion order), in a pool of at most
    :func:`usable_cpus` processes when ``num_workers`` > 0. ``warm_caches`` loads what the
    workers share (AV1 city maps) before a fork pool of enough tasks, so each inherits it."""
    workers = capped_workers(num_workers)
    if workers <= 0 or len(tasks) == 1:
        return map(process_one, tasks)
    if START_METHOD == "fork" and len(tasks) >= 8 * workers:
        warm_caches()  # parsed once here, inherited by every forked worker
    return pool_map(tasks, workers)


# ----------------------------------------------------------------------------------------------
# the skip ledger (skipped.json) and the input records (inputs.json) of a processed folder


def read_skipped(folder: str | os.PathLike, limits: SceneLimits
                 ) -> tuple[dict[str, str], dict[str, dict[str, Any]], bool]:
    """The recorded skips whose cause still holds: (kept {name: problem}, their causes, whether
    any was dropped). A skip is dropped (so retried) when the file at fault (the input, or the map
    file) or the scenario's own input changed since (a CSV whose city has no map is fixed in the
    CSV), or when it was a cap's and the caps (``limits``) differ; ``name`` skips are found anew."""
    path = Path(folder) / SKIPPED_FILE
    if not path.exists():
        return {}, {}, False
    doc = json.loads(path.read_text())
    causes = doc.get("causes", {})

    def holds(cause: dict[str, Any]) -> bool:
        if cause["kind"] == "limit" and cause.get("limits") != limits.as_dict():
            return False  # other caps: tried again
        return cause["kind"] == "name" or (
            file_stamp(cause["file"]) == cause["stamp"]
            and ("input" not in cause or file_stamp(cause["input"]) == cause["input_stamp"]))

    kept = {name: problem for name, problem in doc["files"].items()
            if name not in causes or holds(causes[name])}
    return kept, {name: causes[name] for name in kept if name in causes}, len(kept) != len(doc["files"])


def write_skipped(folder: str | os.PathLike, skipped: dict[str, str],
                  causes: dict[str, dict[str, Any]]) -> None:
    """Write :data:`SKIPPED_FILE`: the count, the counts by reason and by kind, and per scene its
    problem and cause, in :func:`stem_key` order."""
    counts = Counter(skip_reason(p) for p in skipped.values())
    kinds = Counter(causes.get(name, {}).get("kind", "input") for name in skipped)
    order = sorted(skipped, key=stem_key)
    doc = {"count": len(skipped), "by_reason": dict(counts.most_common()),
           "by_kind": dict(kinds.most_common()),
           "files": {name: skipped[name] for name in order},
           "causes": {name: causes[name] for name in order if name in causes}}
    atomic_write_bytes(Path(folder) / SKIPPED_FILE, json.dumps(doc, indent=1).encode())


def skip_report(title: str, skipped: dict[str, str], total: int, folder: str | os.PathLike) -> str:
    """The lines printed for new skips: ``<title>: skipped n of total inputs (listed in ...)``,
    then one count per :func:`skip_reason`."""
    counts = Counter(skip_reason(p) for p in skipped.values())
    lines = [f"{title}: skipped {len(skipped)} of {total} inputs "
             f"(listed in {Path(folder) / SKIPPED_FILE}):"]
    lines += [f"  {n:6d}  {reason}" for reason, n in counts.most_common()]
    return "\n".join(lines)


def read_records(folder: str | os.PathLike) -> dict[str, list]:
    """The scenes of :data:`INPUTS_FILE` ({} when it is missing, or unreadable: with a warning)."""
    path = Path(folder) / INPUTS_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable (%s); the processed scenes get their inputs' stamps anew",
                    path, exc)
        return {}
    return doc.get("scenes", {}) if isinstance(doc, dict) else {}


def write_records(folder: str | os.PathLike, names: set[str], records: dict[str, list]) -> None:
    """Write :data:`INPUTS_FILE`: ``records`` for the scenes ``names`` of this dataset, merged with
    the other records another process may have written since (a record lost in a race only means
    that scene gets its input's stamp at the next open)."""
    merged = {k: v for k, v in read_records(folder).items() if k not in names}
    merged.update(records)
    atomic_write_bytes(Path(folder) / INPUTS_FILE,
                       json.dumps({"version": 1, "scenes": merged}, separators=(",", ":")).encode())
