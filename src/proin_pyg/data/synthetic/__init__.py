"""Synthetic Argoverse-format scenarios: procedurally generated roads and rule-based traffic.

``generate("av1" | "av2", out_dir, num_scenes, seed)`` writes the official folder layouts, read by
the same readers as real data:

* AV1: ``out_dir/{train,val,test_obs}/data/<seq>.csv`` and ``out_dir/map_files/`` holding one
  shared synthetic city (code ``SYN``, id 10000);
* AV2: ``out_dir/{train,val,test}/<uuid>/scenario_<uuid>.parquet`` + ``log_map_archive_<uuid>.json``
  (a local crop of a generated city per scenario).

Each scene draws from its own ``numpy`` generator seeded with ``(seed, format, scene index)``, so
scenes can be produced in any order or in parallel and the bytes depend only on the arguments.
Test splits hold only the observed steps. The root gets a ``GENERATED.json`` marker listing the
generated files; generation refuses a folder holding other files and a rerun leaves no stale scenes
(:mod:`.output`).

Modules: ``roads`` (jittered street grid: 1-2 lanes per direction, 3/4-way junctions with left,
straight and right connectors, signals; AV2 bike lanes), ``traffic`` (lane routes with a branch
choice at every junction, lane changes, IDM car following, red lights, first-come-first-served
junction yielding), ``scene`` (focal vehicle approaching a junction, AV, traffic, parked cars,
pedestrians, cyclists, noise, sensor range), ``av1_writer`` / ``av2_writer`` (official formats),
``cli`` (``proin synth``).
"""
from __future__ import annotations

import errno
import math
import numbers
import shutil
import uuid
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from pathlib import Path

import numpy as np

from proin_pyg.files import remove_stale_temporaries, temporary_name

from . import av1_writer, av2_writer
from .output import STAGING, check_owned, disk_full_error, replace_generated, tree_bytes
from .roads import RoadNetwork, build_grid_network
from .scene import SceneSpec, approach_lanes, simulate_scene

__all__ = ["generate", "check_args", "split_counts", "split_folder", "FORMATS"]

FORMATS = ("av1", "av2")
DEFAULT_SPLITS: Mapping[str, float] = {"train": 0.8, "val": 0.1, "test": 0.1}
_FORMAT_CODE = {"av1": 1, "av2": 2}
_CITY_STREAM = 2**31
#: the smallest city grid that builds (a scene also needs a junction well inside the city)
MIN_CITY_GRID = 2
#: focal agents start on lanes ending at a junction this far (m) inside the city's bounding box
_APPROACH_MARGIN = 150.0


def split_folder(fmt: str, split: str) -> str:
    """Folder name of a split (AV1 calls the test split ``test_obs``)."""
    return "test_obs" if (fmt == "av1" and split == "test") else split


_folder = split_folder


def _spec(fmt: str) -> SceneSpec:
    """Scenario shape of a format (AV1: 20 + 30 steps; AV2: 50 + 60 steps, vulnerable road users)."""
    if fmt == "av1":
        return SceneSpec(num_hist=20, num_future=30, agents=(20, 75))
    return SceneSpec(num_hist=50, num_future=60, agents=(15, 60), vulnerable=True,
                     view_radius=av2_writer.MAP_RADIUS - 5.0)


@lru_cache(maxsize=4)
def _network(fmt: str, seed: int, grid: int) -> tuple[RoadNetwork, np.ndarray]:
    """The city of a dataset (cached per process) and its focal-agent approach lanes."""
    rng = np.random.default_rng([seed, _FORMAT_CODE[fmt], _CITY_STREAM])
    origin = (float(rng.uniform(300.0, 3000.0)), float(rng.uniform(300.0, 3000.0)))
    rotation = 0.0 if fmt == "av1" else float(rng.uniform(-np.pi, np.pi))
    bikes = 0.0 if fmt == "av1" else 0.4  # AV2 maps have BIKE lanes, AV1 maps none
    net = build_grid_network(rng, grid, grid, origin=origin, rotation=rotation, bike_lane_prob=bikes)
    return net, approach_lanes(net, _APPROACH_MARGIN)


def split_counts(num_scenes: int, splits: Mapping[str, float]) -> dict[str, int]:
    """Distribute ``num_scenes`` over splits by fraction (largest remainder, order kept)."""
    total = sum(splits.values())
    raw = {k: num_scenes * v / total for k, v in splits.items()}
    counts = {k: int(np.floor(v)) for k, v in raw.items()}
    rest = num_scenes - sum(counts.values())
    for k in sorted(raw, key=lambda k: counts[k] - raw[k])[:rest]:
        counts[k] += 1
    return counts


def _scene_rng(fmt: str, seed: int, index: int) -> np.random.Generator:
    """The generator of one scene: depends only on (seed, format, scene index)."""
    return np.random.default_rng([seed, _FORMAT_CODE[fmt], index])


def _write_one(job: tuple[str, str, int, int, str, str]) -> str:
    """Generate and write scene ``index`` (a top-level function so worker processes can run it)."""
    fmt, out_dir, seed, grid, split, index_s = job
    index = int(index_s)
    net, approaches = _network(fmt, seed, grid)
    spec = _spec(fmt)
    rng = _scene_rng(fmt, seed, index)
    scene = simulate_scene(net, rng, spec, approaches)
    steps = spec.num_hist if split == "test" else spec.num_steps
    root = Path(out_dir) / _folder(fmt, split)
    if fmt == "av1":
        path = root / "data" / f"{index + 1}.csv"
        av1_writer.write_scene(scene, path, rng, steps)
        return str(path)
    scenario_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    ids = np.arange(len(net.lanes)) + 10_000_000 * (1 + seed % 97)
    av2_writer.write_scenario(scene, net, root / scenario_id, scenario_id, spec.num_hist, steps, ids, rng)
    return str(root / scenario_id)


def generate(
    format: str,
    out_dir: str | Path,
    num_scenes: int,
    seed: int = 0,
    splits: Mapping[str, float] | None = None,
    workers: int = 1,
    city_grid: int = 14,
    progress: Callable[[int], None] | None = None,
) -> list[Path]:
    """Generate ``num_scenes`` scenarios in the official layout of ``format``.

    Args:
        format: ``"av1"`` or ``"av2"``.
        out_dir: dataset root (created if missing).
        num_scenes: total number of scenes, spread over ``splits``.
        seed: dataset seed; the same arguments give identical files.
        splits: split name -> fraction, names among ``train``, ``val``, ``test`` (AV1 writes
            ``test`` as ``test_obs``). Default 0.8 / 0.1 / 0.1.
        workers: processes to use (1 = in this process). Output does not depend on it.
        city_grid: junctions per side of the generated city grid.
        progress: called with the number of scenes finished after each scene.

    Returns:
        Paths of the written scenes (AV1 CSV files, AV2 scenario folders), in scene order.

    Raises:
        ValueError: a bad argument (:func:`check_args`), before anything is written.
        FileExistsError: ``out_dir`` holds a file that generation did not write (it is named).
        LinkedPathError: ``out_dir`` holds a symbolic link (it is named).
        NoSpaceError: the disk filled up (an ``OSError`` with ``ENOSPC`` naming ``out_dir`` and
            the bytes needed); the partial output is removed, ``out_dir`` left as it was.
    """
    splits = check_args(format, num_scenes, seed, splits, city_grid)
    out = Path(out_dir)
    check_owned(out)  # before any work: refuse a folder with files of others
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out, folders=(STAGING,))
    staged = temporary_name(out / STAGING)
    staged.mkdir()
    done = [0]

    def tick(n: int) -> None:
        done[0] = n
        if progress:
            progress(n)

    try:
        written = _generate_into(staged, format, num_scenes, seed, splits, workers, city_grid, tick)
        args = {"format": format, "num_scenes": num_scenes, "seed": seed, "splits": splits,
                "city_grid": city_grid}
        replace_generated(out, staged, args)
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        sizes = tree_bytes(staged), tree_bytes(staged / "map_files")
        shutil.rmtree(staged, ignore_errors=True)
        raise disk_full_error(out, staged, err, done[0], num_scenes, *sizes) from err
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    return [out / Path(p).relative_to(staged) for p in written]


def check_args(format: str, num_scenes: int, seed: int = 0, splits: Mapping[str, float] | None = None,
               city_grid: int = 14, city: bool = True) -> dict[str, float]:
    """The splits of a generation (``splits`` or the default) after checking every argument.

    With ``city`` it also builds the city (cached) and checks that it has a junction where scenes
    can start. Messages name the argument and its ``proin synth`` option, and say what to set.

    Raises:
        ValueError: in one line, for the first bad argument.
    """
    if format not in FORMATS:
        raise ValueError(f"format (--format) must be one of {FORMATS}, got {format!r}")
    if isinstance(num_scenes, bool) or not isinstance(num_scenes, numbers.Integral) or num_scenes < 1:
        raise ValueError(f"num_scenes (--scenes) must be a whole number of scenes, at least 1; got {num_scenes!r}")
    splits = dict(DEFAULT_SPLITS if splits is None else splits)
    unknown = set(splits) - {"train", "val", "test"}
    if unknown:
        raise ValueError(f"splits (--splits): unknown split names {sorted(unknown)}; use train, val, test")
    bad = {k: v for k, v in splits.items()
           if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v < 0}
    if bad:
        raise ValueError(f"splits (--splits): fractions must be finite numbers >= 0, got {bad}; "
                         "e.g. train=0.8,val=0.1,test=0.1")
    if sum(splits.values()) <= 0:
        raise ValueError(f"splits (--splits): at least one fraction must be above 0, got {splits}; "
                         "e.g. train=0.8,val=0.1,test=0.1")
    if isinstance(city_grid, bool) or not isinstance(city_grid, numbers.Integral) or city_grid < MIN_CITY_GRID:
        raise ValueError(f"city_grid (--city-grid) must be a whole number of junctions per side, at "
                         f"least {MIN_CITY_GRID} (default 14); got {city_grid!r}")
    if city and not len(_network(format, seed, city_grid)[1]):
        raise ValueError(f"city_grid (--city-grid) {city_grid} with seed {seed} gives a city without a "
                         f"junction {_APPROACH_MARGIN:.0f} m inside it, where scenes start: use a larger "
                         "city grid (default 14)")
    return splits


def _generate_into(out: Path, format: str, num_scenes: int, seed: int, splits: Mapping[str, float],
                   workers: int, city_grid: int, progress: Callable[[int], None] | None) -> list[str]:
    """Write the dataset under the (new, empty) folder ``out``."""
    if format == "av1":
        av1_writer.write_map(_network(format, seed, city_grid)[0], out / "map_files")
    jobs, index = [], 0
    for split, count in split_counts(num_scenes, splits).items():
        folder = out / _folder(format, split) / ("data" if format == "av1" else "")
        folder.mkdir(parents=True, exist_ok=True)
        for _ in range(count):
            jobs.append((format, str(out), seed, city_grid, split, str(index)))
            index += 1
    return _run(jobs, workers, progress)


def _run(jobs: list[tuple[str, str, int, int, str, str]], workers: int,
         progress: Callable[[int], None] | None) -> list[str]:
    """Run the jobs in this process or in ``workers`` processes, reporting progress."""
    results = []
    if workers <= 1:
        mapped = map(_write_one, jobs)
        for done, path in enumerate(mapped, 1):
            results.append(path)
            if progress:
                progress(done)
        return results
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for done, path in enumerate(pool.map(_write_one, jobs, chunksize=8), 1):
            results.append(path)
            if progress:
                progress(done)
    return results
