"""Forecasts for raw scenario files with a checkpoint, without building a processed dataset.

    proin forecast --ckpt model.ckpt --scenario data/argoverse1/val/data/2645.csv \
        --map-dir data/argoverse1/map_files --out 2645.json --plot 2645.png
    proin forecast --ckpt model.ckpt --scenario data/argoverse2/test/<scenario_id>/ --out out.json

An AV1 scenario is a CSV (its city map is read from ``--map-dir``); an AV2 scenario is a folder with
its parquet and map JSON. A scenario that cannot be read or predicted is reported and the others
go on; the exit code is 1 when any failed. A folder of AV1 CSVs or of AV2 scenario folders, and a
scenario of the other dataset than the checkpoint's, are such failures, each one line saying what
to give instead. Outputs that would overwrite an input (the checkpoint, a scenario, a map), the JSON
and PNG on one path, and a file name that is an existing folder (or, for several scenarios, a
folder name that is a file) are refused before the checkpoint is loaded, naming the path. The JSON
holds the focal agent's K trajectories in the city frame with their probabilities
(:mod:`proin_pyg.io.json_writer`). An ``--out`` ending in ``.parquet`` is instead one Argoverse 2
submission file for all the scenarios (AV2 checkpoints; :mod:`proin_pyg.io.av2_parquet`).

A multi-agent checkpoint (``ProInModule(multi_agent=True)``, e.g. the joint decoder of
conf/av2_multi.yaml) forecasts every scored agent's worlds, as its ``lightning predict`` does
(:func:`proin_pyg.forecasts_worlds.world_forecasts`): the scene keeps every scored agent (the
crop widens to the farthest one + 50 m, the ``keep_scored`` default), world k is mode k of every
scored agent, and its one probability is shared by all of them. The JSON and the parquet then hold
every scored track with the K world probabilities, in the layout of the multi-agent submission
(:func:`proin_pyg.io.prediction_writer.entry_rows`; the parquet's worlds ranked and ties
separated, :func:`proin_pyg.io.av2_parquet.rank_worlds`), and ``--plot`` draws the worlds
(:func:`proin_pyg.viz.plot_worlds`).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import Batch

from proin_pyg.data import (Argoverse1Dataset, Argoverse2Dataset, InteractionGraph, ScenarioDataset,
                            build_av1_scene, build_av2_scene)
from proin_pyg.data.errors import ScenarioError
from proin_pyg.data.scene import ScenarioGraph
from proin_pyg.files import output_file
from proin_pyg.forecasts import constant_velocity_fallback, focal_forecasts
from proin_pyg.forecasts_worlds import scene_worlds, world_forecasts
from proin_pyg.io.av2_parquet import write_av2_parquet
from proin_pyg.io.json_writer import write_scenario_json
from proin_pyg.io.prediction_writer import Entry, entry_agents, entry_rows
from proin_pyg.module import ProInModule


#: the formats ``proin forecast`` reads: an AV1 CSV file, an AV2 scenario folder
FORMATS: dict[str, type[ScenarioDataset]] = {"av1": Argoverse1Dataset, "av2": Argoverse2Dataset}
_SCENE_ARGS = ("hist_steps", "future_steps", "lane_attr_dim", "num_agent_types")  #: what a format fixes


def _format_args(cls: type[ScenarioDataset]) -> tuple[int, int, int, int]:
    """The network arguments of :data:`_SCENE_ARGS` that the scenes of dataset ``cls`` fix."""
    return cls.num_hist, cls.num_future, len(cls.lane_feature_names), cls.num_agent_types


def network_format(network_args: dict[str, Any]) -> str | None:
    """The format (``av1`` / ``av2``) whose scenes fit a network with these arguments (history and
    future lengths, lane attribute and agent type counts); ``None`` if no format does."""
    given = tuple(network_args.get(key, 0 if key == "num_agent_types" else None) for key in _SCENE_ARGS)
    return next((name for name, cls in FORMATS.items() if _format_args(cls) == given), None)


def scenario_format(path: str | os.PathLike[str]) -> str:
    """``av1`` (a CSV file) or ``av2`` (a scenario folder), from the path alone; ``ValueError``
    saying what to give instead for a folder of AV1 CSVs, a folder of AV2 scenario folders, an AV2
    parquet file, or anything else."""
    path = Path(path)
    if path.is_dir():
        if next(path.glob("scenario_*.parquet"), None) is not None:
            return "av2"
        csvs = sum(1 for _ in path.glob("*.csv"))
        if csvs:
            raise ValueError(f"{path} is a folder of {csvs} AV1 CSV files, not one scenario: give the files "
                             f"themselves (--scenario {os.path.join(path, '*.csv')}) with --map-dir")
        inner = sum(1 for p in path.iterdir() if p.is_dir() and next(p.glob("scenario_*.parquet"), None))
        if inner:
            raise ValueError(f"{path} holds {inner} AV2 scenario folders, not one scenario: give the "
                             f"folders themselves (--scenario {os.path.join(path, '*')})")
        return "av2"  # the reader names what is missing
    if path.suffix.lower() == ".csv":
        return "av1"
    if path.suffix.lower() == ".parquet":
        raise ValueError(f"{path}: an AV2 scenario is given by its folder (--scenario {path.parent}), "
                         "which also holds its map")
    raise ValueError(f"{path}: expected an AV1 .csv file or an AV2 scenario folder")


def load_scenario(path: str | os.PathLike[str], map_dir: str | os.PathLike[str] | None,
                  network_args: dict[str, Any], ckpt: str | os.PathLike[str] = "the checkpoint",
                  keep_scored: bool = False) -> ScenarioGraph:
    """Build the scene graph of one raw scenario with the network's history, future and dilations
    (``keep_scored``: keeping every scored agent, the multi-agent task); ``ValueError`` saying what
    to do when the path or the network (checkpoint ``ckpt``) does not fit (:func:`scenario_format`,
    :func:`network_format`)."""
    path = Path(path)
    given, expected = scenario_format(path), network_format(network_args)
    if expected is not None and given != expected:
        what = {"av1": "an AV1 scenario (CSV file)", "av2": "an AV2 scenario (folder)"}
        fixed = ", ".join(f"{key} {network_args.get(key, 0)}" for key in _SCENE_ARGS)
        raise ValueError(f"{path}: {what[given]}, but the checkpoint {ckpt} is an {expected.upper()} model "
                         f"({fixed}): give it {expected.upper()} scenarios, or use a checkpoint trained "
                         f"on {given.upper()}")
    kwargs = dict(num_hist=network_args.get("hist_steps", 20), num_future=network_args.get("future_steps", 30),
                  dilations=network_args.get("dilations", [1, 2, 4]))
    if keep_scored:
        kwargs["keep_scored"] = True
    if given == "av2":
        return build_av2_scene(path, **kwargs)
    if map_dir is None:
        raise ValueError(f"{path}: an AV1 scenario needs --map-dir (the folder with the city maps)")
    return build_av1_scene(path, map_dir, **kwargs)


def _duplicate_name(paths: list[str]) -> tuple[str, str, str] | None:
    """(name, first path, second path) of two scenarios with the same id (CSV stem / folder name)."""
    seen: dict[str, str] = {}
    for path in paths:
        p = Path(path)
        name = p.name if p.is_dir() else p.stem
        if name in seen:
            return name, seen[name], path
        seen[name] = path
    return None


def forecast_scenario(module: ProInModule, scene: ScenarioGraph, transform: InteractionGraph
                      ) -> tuple[dict[str, Any], Batch, Tensor, Tensor]:
    """The focal forecast of one scene (a non-finite one replaced by constant velocity); for a
    multi-agent module (``module.multi_agent``) the worlds of every scored agent.

    Returns:
        ``{'scenario_id', 'city', 'track_id', 'traj' [K, F, 2] city frame, 'prob' [K],
        'fallback' (bool: replaced)}``, the one-scene batch, and the focal forecast in the scene
        frame (traj [K, F, 2], prob [K]). Multi-agent: ``track_id`` the A scored track ids,
        ``traj`` [A, K, F, 2], ``prob`` [K] the world probabilities; in the scene frame every
        agent's traj [N, K, F, 2] and the world probabilities [K].
    """
    batch = Batch.from_data_list([transform(scene)])
    with torch.inference_mode():
        traj, prob = module.predict_modes(batch)
    if module.multi_agent:
        worlds = world_forecasts(batch, traj, prob)
        scene_traj, scene_prob, _ = scene_worlds(batch, traj, prob)
        entry = {key: value[0] for key, value in worlds.items() if key != "worlds"}
        return entry, batch, scene_traj, scene_prob[0]
    out = focal_forecasts(batch, traj, prob)
    focal = batch["agent"].is_focal
    scene_traj, scene_prob, _ = constant_velocity_fallback(batch, traj[focal], prob[focal])
    return {key: value[0] for key, value in out.items()}, batch, scene_traj[0], scene_prob[0]


def main_forecast(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="proin forecast", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="checkpoint written by proin/lightning fit")
    parser.add_argument("--scenario", required=True, nargs="+", help="AV1 CSV files or AV2 scenario folders")
    parser.add_argument("--map-dir", default=None, help="AV1 map_files folder")
    parser.add_argument("--out", default=None, help="JSON file (one scenario) or folder (several)")
    parser.add_argument("--plot", default=None, help="PNG file (one scenario) or folder (several)")
    parser.add_argument("--delta", type=float, default=6.0, help="dynamic-range margin δ in metres")
    args = parser.parse_args(argv)
    duplicate = _duplicate_name(args.scenario)
    if duplicate:
        parser.error(f"two scenarios have the name {duplicate[0]!r} (their outputs would overwrite "
                     f"each other): {duplicate[1]} and {duplicate[2]}")
    problem = _output_problem(args)
    if problem:
        parser.error(problem)
    module = ProInModule.load(args.ckpt)
    net_args = getattr(module.model, "init_args", {})
    parquet: list[Entry] | None = [] if _parquet(args.out) else None
    if parquet is not None and network_format(net_args) != "av2":
        parser.error(f"--out {args.out}: a .parquet output is the Argoverse 2 submission; the checkpoint "
                     f"{args.ckpt} is not an AV2 model: give a .json file or folder")
    transform = InteractionGraph(delta=args.delta)
    several = len(args.scenario) > 1
    failed: list[tuple[str, str]] = []
    written: dict[str, str] = {}  # scenario id -> the path whose outputs carry it
    for path in args.scenario:
        try:
            _forecast_one(module, path, args, net_args, transform, several, written, parquet)
        except Exception as err:  # one bad scenario must not stop the others
            problem = str(err) if isinstance(err, (ScenarioError, ValueError, OSError)) \
                else f"{type(err).__name__}: {err}"
            failed.append((path, problem))
            print(f"{path}: failed: {problem}", file=sys.stderr)
    if parquet:
        write_av2_parquet(args.out, entry_rows(parquet, module.multi_agent), worlds=module.multi_agent)
        print(f"wrote {len(parquet)} scenarios to {args.out}")
    if failed:
        print(f"proin forecast: {len(failed)} of {len(args.scenario)} scenarios failed:", file=sys.stderr)
        for path, problem in failed:  # a problem that names its path is not prefixed twice
            print(f"  {problem}" if problem.startswith(path) else f"  {path}: {problem}", file=sys.stderr)
        return 1
    return 0


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (existing: the same inode; else the same resolved path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def _parquet(out: str | None) -> bool:
    """Whether ``--out`` names one AV2 submission parquet (for all the scenarios)."""
    return out is not None and Path(out).suffix.lower() == ".parquet"


def _output_problem(args: argparse.Namespace) -> str | None:
    """Why ``--out`` / ``--plot`` would lose or garble a file, in one line naming the path; ``None``
    if they are fine. One scenario: each is a file, not an existing folder, not one of the inputs
    (checkpoint, scenario and its folder's files, maps), not both the same path. Several: each is a
    folder, not an existing file, except a ``.parquet`` ``--out``: one file for all of them, checked
    as for one scenario."""
    targets = [(option, Path(value), suffix) for option, value, suffix in
               (("--out", args.out, ".json"), ("--plot", args.plot, ".png")) if value]
    if len(args.scenario) > 1:
        if _parquet(args.out):
            for scenario in args.scenario:  # the one file must overwrite none of the inputs
                problem = _output_problem(argparse.Namespace(**{**vars(args), "scenario": [scenario],
                                                                 "plot": None}))
                if problem:
                    return problem
            targets = [t for t in targets if t[0] != "--out"]
        for option, target, _ in targets:
            if target.exists() and not target.is_dir():
                return (f"{option} {target} is an existing file; with {len(args.scenario)} scenarios "
                        f"{option} is the folder for their files")
        return None
    if len(targets) == 2 and _same_file(targets[0][1], targets[1][1]):
        return f"--out and --plot are both {targets[0][1]}: the PNG would replace the JSON; give two names"
    scenario = Path(args.scenario[0])
    inputs = [("the checkpoint", Path(args.ckpt)), ("the input scenario", scenario)]
    for folder, what in ((scenario, "a file of the input scenario"), (args.map_dir, "a map file")):
        if folder is not None and Path(folder).is_dir():
            inputs += [(what, p) for p in Path(folder).iterdir() if p.is_file()]
    for option, target, suffix in targets:
        if target.is_dir():
            name = scenario.name if scenario.is_dir() else scenario.stem
            return (f"{option} {target} is an existing folder; with one scenario {option} names the file to "
                    f"write, e.g. {target / (name + suffix)}")
        for what, source in inputs:
            if target.exists() and _same_file(target, source):
                return f"{option} {target} is {what} ({source}): writing it would overwrite that input"
    return None


def _forecast_one(module: ProInModule, path: str, args: argparse.Namespace, net_args: dict[str, Any],
                  transform: InteractionGraph, several: bool, written: dict[str, str],
                  parquet: list[Entry] | None = None) -> None:
    """Forecast one raw scenario and write its JSON / PNG (names checked to stay in their folder;
    a scenario id already written for another path is refused, naming both), or add its entry to
    ``parquet`` (the file written once all are forecast)."""
    worlds = module.multi_agent
    scene = load_scenario(path, args.map_dir, net_args, args.ckpt, keep_scored=worlds)
    sid = scene.scenario_id
    if sid in written:
        raise ValueError(f"scenario id {sid!r} was already forecast from {written[sid]}; its outputs "
                         "would overwrite those")
    written[sid] = path
    result, batch, scene_traj, scene_prob = forecast_scenario(module, scene, transform)
    entry: Entry = (sid, result["city"], result["track_id"], result["traj"].numpy(), result["prob"].numpy())
    if result["fallback"]:
        print(f"WARNING: {sid}: the network's forecast is not finite; "
              "using a constant-velocity forecast instead", file=sys.stderr)
    who = f"{len(entry[2])} scored tracks, world" if worlds else f"focal {entry[2]},"
    print(f"{sid}: {who} probabilities " + " ".join(f"{p:.2f}" for p in entry[4]))
    if parquet is not None:
        parquet.append(entry)
    elif args.out:
        out = output_file(args.out, sid, ".json", path) if several else Path(args.out)
        write_scenario_json(out, sid, entry[1], entry_agents(entry, worlds))
    if args.plot:
        from proin_pyg.viz import plot_scene, plot_worlds

        png = output_file(args.plot, sid, ".png", path) if several else Path(args.plot)
        (plot_worlds if worlds else plot_scene)(batch.get_example(0), scene_traj, scene_prob, path=png)
