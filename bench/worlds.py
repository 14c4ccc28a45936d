"""Joint vs marginal worlds on generated AV2-format scenes (issue 24, item 7), several seeds.

    python bench/worlds.py                       # seeds 0 and 1, ~2 minutes of a core per training
    python bench/worlds.py --seeds 0 1 2 --out bench/results/issue24-worlds.json
    python bench/worlds.py --cost                # CPU time of a training step on the real AV2 samples
    python bench/worlds.py --arms joint --seeds 0 1 2 --lr 1e-2 --steps 500 --scenes 100 --hidden 16 \
        --lr-drop 1 --stage2 1                   # the first, smaller recipe (bench/results/issue24-multi-agent)
    python bench/worlds.py --demo joint:0=runs/joint_s0 marginal:0=runs/marginal_s0 ...  # the full demo

By default the setting of tests/test_demo_multi.py: 200 generated scenes (data seed 0: 160 train,
20 val), scenes that keep every scored agent, hidden 32, ``zero_init_residual``, batch 8, one fixed
shuffled order of the train batches, one thread, Adam at 3e-3 for 600 steps, stage 2 (eq:reg_s2)
from step 210 (``--stage2 0.35``), 3e-4 from step 540 (``--lr-drop 0.9``); ``--scenes``,
``--hidden``, ``--lr``, ``--steps``, ``--stage2``, ``--lr-drop`` set another (a fraction of 1
turns that change off). Per seed (the torch seed
of the initialisation and of that order), three arms scored with the av2 world metrics at K = 6
(:func:`proin_pyg.metrics_multi.world_scores`) on the generated val split:

* ``joint``: the joint decoder (``ProIn(joint_worlds=True)``, :class:`~proin_pyg.losses.WorldLoss`);
* ``marginal``: the single-agent model (``ProIn()``, :class:`~proin_pyg.losses.ProInLoss`), its
  modes taken as worlds by index (world k = mode k of every scored agent, probability the scored
  agents' mean; :func:`proin_pyg.worlds.world_probabilities`);
* ``constant velocity``: every scored agent at its last velocity, one world (no training, no seed).

Prints a markdown table (per seed, the mean, each arm's difference from the constant-velocity
world, and the paired difference joint − marginal of each metric, :func:`proin_pyg.paired.paired`) and writes the figures as JSON (``--out``, atomically).

``--demo ARM:SEED=RUN ...``: the full multi-agent demo instead (``proin fit -c conf/demo.yaml -c
conf/demo_multi.yaml --seed_everything SEED``, for ``marginal`` with ``--model.init_args.model.init_args
.joint_worlds false --model.init_args.loss proin_pyg.losses.ProInLoss``): reads each run folder's
``test_metrics.json`` (what ``lightning test`` wrote after the fit) and scores the constant-velocity
world on the same generated val split (under ``--demo-data``, built with the runs' data settings from
their ``config.yaml``), then prints
the same table.

``--cost``: the process CPU time of one training step (forward + backward + Adam, one thread,
hidden 128, the paper's AV2 network) on the 16 real AV2 train samples in one batch, for the
single-agent model on its default 100 m crop, the single-agent model and the joint decoder on
``keep_scored`` scenes: what the multi-agent task costs beside the single-agent one (the second
fastest of 4 steps after a warm-up one).
"""
from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import torch
import yaml
from torch_geometric.loader import DataLoader

from proin_pyg.baselines import ConstantVelocity
from proin_pyg.data import ScenarioDataModule
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.files import atomic_write_text
from proin_pyg.losses import ProInLoss, WorldLoss
from proin_pyg.metrics_multi import world_scores
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn
from proin_pyg.paired import Paired, paired

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PROIN_SHARED_DATA", REPO.parent / "shared" / "data"))
METRICS = ("avgMinFDE_6", "avgMinADE_6", "actorMR_6", "avgBrierMinFDE_6")
ARMS = ("joint", "marginal")


def data(root: Path, num_scenes: int = 200) -> GeneratedDataModule:
    """The generated AV2 scenes of the slow test (data seed 0), processed under ``root``."""
    dm = GeneratedDataModule(format="av2", root=str(root / "gen"), num_scenes=num_scenes, seed=0, batch_size=8,
                             processed_root=str(root / "processed"), flip_p=0.0, mask_p=0.0,
                             test_split="val", dataset_kwargs={"keep_scored": True})
    dm.prepare_data()
    dm.setup("fit")
    return dm


def train_arm(dm: GeneratedDataModule, arm: str, seed: int, steps: int, hidden: int = 32, lr: float = 3e-3,
              drop: float = 0.9, stage2: float = 0.35) -> ProInModule:
    """``steps`` Adam steps at ``lr`` of the arm's network from torch seed ``seed`` (module docstring):
    the learning rate falls to ``lr / 10`` from step ``int(drop * steps)`` and the loss is the second
    stage's from step ``int(stage2 * steps)`` (a fraction of 1 or more: never)."""
    torch.manual_seed(seed)
    joint = arm == "joint"
    net = ProIn(**dm.network_args(), hidden=hidden, joint_worlds=joint, zero_init_residual=True)
    module = ProInModule(net, loss=WorldLoss() if joint else ProInLoss(), multi_agent=True, stage2_start_epoch=1)
    opt = torch.optim.Adam(module.parameters(), lr=lr)
    train = list(DataLoader(dm.dataset("train"), batch_size=8, shuffle=True))  # one order, every epoch
    module.train()
    for step in range(steps):
        if step == int(drop * steps):
            for group in opt.param_groups:
                group["lr"] = lr / 10
        if step == int(stage2 * steps):
            module.stage2_start_epoch = 0  # no Trainer: the epoch stays 0, so stage 2 starts here
        opt.zero_grad()
        module.training_step(train[step % len(train)], 0).backward()
        opt.step()
    return module.eval()


def run(root: Path, seeds: list[int], steps: int, scenes: int = 200, hidden: int = 32, lr: float = 3e-3,
        drop: float = 0.9, stage2: float = 0.35, arms: tuple[str, ...] = ARMS) -> dict[str, Any]:
    """``{'setting', 'constant_velocity': {metric: value}, 'seeds': {seed: {arm: {metric: value}}}}``."""
    dm = data(root, scenes)
    val = list(DataLoader(dm.dataset("val"), batch_size=8))
    scored = sum(int(b["agent"].is_scored.sum()) for b in val)
    cv = world_scores(ProInModule(ConstantVelocity(future_steps=60), multi_agent=True).predict_modes, val)
    out: dict[str, Any] = {"setting": {"scenes": scenes, "val_scenes": len(dm.dataset("val")), "val_scored": scored,
                                       "hidden": hidden, "steps": steps, "lr": lr, "lr_drop": drop,
                                       "stage2": stage2, "batch": 8},
                           "constant_velocity": {m: cv[m] for m in METRICS}, "seeds": {}}
    for seed in seeds:
        for arm in arms:
            start = time.perf_counter()
            module = train_arm(dm, arm, seed, steps, hidden=hidden, lr=lr, drop=drop, stage2=stage2)
            scores = world_scores(module.predict_modes, val)
            row = {m: scores[m] for m in METRICS} | {"train_s": time.perf_counter() - start}
            out["seeds"].setdefault(str(seed), {})[arm] = row
            print(f"seed {seed} {arm}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()), flush=True)
    return out


#: the data settings of a run's config.yaml that decide its val scenes (read from every run, which
#: must agree; passed to :class:`GeneratedDataModule`, no other class, with ``--demo-data`` as root)
SCENE_KEYS = ("format", "num_scenes", "seed", "val_split", "dilations", "crop", "delta", "horizon", "a2a_radius",
              "a2l_radius", "num_modes", "a2a_self_loops", "max_agents", "max_lane_nodes", "max_relation_edges",
              "dataset_kwargs")


def demo_result(runs: list[str], data_root: Path) -> dict[str, Any]:
    """:func:`run`'s result for finished demo runs ``ARM:SEED=FOLDER`` (module docstring): each
    folder's one ``logs/version_*/test_metrics.json``, and the constant-velocity world on the val
    split of the scenes under ``data_root``, built with the runs' data settings (``config.yaml``)."""
    out: dict[str, Any] = {"setting": {"demo": "conf/demo.yaml + conf/demo_multi.yaml"}, "seeds": {}}
    scenes: dict[str, Any] | None = None
    for spec in runs:
        label, sep, folder = spec.partition("=")
        arm, _, seed = label.partition(":")
        if not sep or arm not in ARMS or not seed.isdigit():
            raise SystemExit(f"--demo {spec!r}: expected ARM:SEED=FOLDER with ARM in {ARMS}")
        found = sorted(Path(folder).glob("logs/version_*/test_metrics.json"))
        if len(found) != 1:
            raise SystemExit(f"--demo {spec!r}: expected one logs/version_*/test_metrics.json under {folder}, "
                             f"found {len(found)}")
        metrics = json.loads(found[0].read_text())
        missing = [m for m in METRICS if f"test_{m}" not in metrics]
        if missing:
            raise SystemExit(f"{found[0]}: no {', '.join('test_' + m for m in missing)} (not a multi-agent run?)")
        config = found[0].parent / "config.yaml"
        data = (yaml.safe_load(config.read_text()) or {}).get("data", {}).get("init_args", {})
        these = {k: data[k] for k in SCENE_KEYS if k in data}
        if scenes is not None and these != scenes:
            raise SystemExit(f"{config}: its data settings differ from the first run's: "
                             f"{ {k: v for k, v in these.items() if scenes.get(k) != v} }")
        scenes = these
        out["seeds"].setdefault(seed, {})[arm] = {m: float(metrics[f"test_{m}"]) for m in METRICS}
    assert scenes is not None  # argparse: at least one run
    dm = GeneratedDataModule(root=str(data_root), batch_size=16, flip_p=0.0, mask_p=0.0, **scenes)
    dm.prepare_data()
    val = list(DataLoader(dm.dataset(scenes.get("val_split", "val")), batch_size=16))
    cv = world_scores(ProInModule(ConstantVelocity(future_steps=60), multi_agent=True).predict_modes, val)
    out["setting"] |= {"scenes": scenes, "val_scenes": sum(b.num_graphs for b in val),
                       "val_scored": sum(int(b["agent"].is_scored.sum()) for b in val)}
    out["constant_velocity"] = {m: cv[m] for m in METRICS}
    return out


def table(result: dict[str, Any]) -> str:
    """The markdown table of :func:`run`'s result: per seed, mean, and (both arms run) the paired
    joint − marginal."""
    seeds = sorted(result["seeds"], key=int)
    lines = ["| generated val | " + " | ".join(METRICS) + " |", "|---" * (len(METRICS) + 1) + "|",
             "| constant-velocity world | " + " | ".join(f"{result['constant_velocity'][m]:.3f}" for m in METRICS)
             + " |"]
    arms = [arm for arm in ARMS if all(arm in result["seeds"][seed] for seed in seeds)]
    for arm in arms:
        for seed in seeds:
            lines.append(f"| {arm}, seed {seed} | "
                         + " | ".join(f"{result['seeds'][seed][arm][m]:.3f}" for m in METRICS) + " |")
        means = [sum(result["seeds"][s][arm][m] for s in seeds) / len(seeds) for m in METRICS]
        lines.append(f"| **{arm}, mean** | " + " | ".join(f"**{v:.3f}**" for v in means) + " |")
        if len(seeds) >= 2:  # the baseline has no seed: the difference per seed is the arm's spread
            vs_cv = [paired([result["seeds"][s][arm][m] - result["constant_velocity"][m] for s in seeds])
                     for m in METRICS]
            lines.append(f"| {arm} − constant velocity, {len(seeds)} seeds: mean ± sd [95 %]; verdict | "
                         + " | ".join(f"{p.mean:+.3f} ± {p.std:.3f} [{p.low:+.2f}, {p.high:+.2f}]; {_verdict(p)}"
                                      for p in vs_cv) + " |")
    if len(seeds) >= 2 and len(arms) == 2:
        diffs = [paired([result["seeds"][s]["joint"][m] - result["seeds"][s]["marginal"][m] for s in seeds])
                 for m in METRICS]
        lines.append(f"| joint − marginal, {len(seeds)} pairs: mean ± sd [95 %] | "
                     + " | ".join(f"{p.mean:+.3f} ± {p.std:.3f} [{p.low:+.2f}, {p.high:+.2f}]" for p in diffs) + " |")
        lines.append("| detectable at 80 % power; verdict | "
                     + " | ".join(_verdict(p) for p in diffs) + " |")
    return "\n".join(lines)


def step_costs(root: Path) -> list[tuple[str, int, int, float]]:
    """(arm, agents, lane nodes, CPU s per step) of the ``--cost`` arms (module docstring)."""
    out = []
    for arm, keep, joint in (("single-agent, 100 m crop", False, False),
                             ("single-agent, keep_scored", True, False), ("joint, keep_scored", True, True)):
        dm = ScenarioDataModule(dataset_class="Argoverse2Dataset", root=str(SHARED / "argoverse2"), batch_size=16,
                                dilations=[1, 2, 4, 8], processed_root=str(root / f"real{int(keep)}"), flip_p=0.0,
                                mask_p=0.0, process_workers=0, dataset_kwargs={"keep_scored": True} if keep else {})
        dm.setup("fit")
        batch = next(iter(DataLoader(dm.dataset("train"), batch_size=16)))
        torch.manual_seed(0)
        net = ProIn(**dm.network_args(), hidden=128, joint_worlds=joint)
        module = ProInModule(net, loss=WorldLoss() if joint else ProInLoss(), multi_agent=True)
        opt = torch.optim.Adam(module.parameters(), lr=1e-3)
        times = []
        for _ in range(5):
            start = time.process_time()
            opt.zero_grad()
            module.training_step(batch, 0).backward()
            opt.step()
            times.append(time.process_time() - start)
        out.append((arm, batch["agent"].num_nodes, batch["lane"].num_nodes, sorted(times[1:])[1]))
        print(f"{arm}: {out[-1][1]} agents, {out[-1][2]} lane nodes, {out[-1][3]:.3f} CPU s per step "
              f"of 16 scenes", flush=True)
    return out


def _verdict(p: Paired) -> str:
    """The detectable effect and the verdict of a paired summary; equal differences (sd 0, e.g. one
    discrete count repeated) give a zero-width interval, which determines nothing."""
    if p.std == 0.0:
        return "no spread (equal differences): no interval"
    return f"≥ {p.detectable:.2f}; " + ("undetermined" if p.low <= 0.0 <= p.high else p.verdict)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--scenes", type=int, default=200, help="generated scenes (train, val and test)")
    parser.add_argument("--hidden", type=int, default=32)
    parser.add_argument("--lr", type=float, default=3e-3, help="Adam's learning rate")
    parser.add_argument("--lr-drop", type=float, default=0.9,
                        help="fraction of the steps after which the learning rate is lr / 10 (1: never)")
    parser.add_argument("--stage2", type=float, default=0.35,
                        help="fraction of the steps after which the loss is stage 2's (1: never)")
    parser.add_argument("--arms", default=",".join(ARMS), help="comma-separated: joint, marginal")
    parser.add_argument("--root", type=Path, default=REPO / "data" / "bench" / "worlds",
                        help="where the generated scenes are written and processed")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "issue24-worlds.json")
    parser.add_argument("--cost", action="store_true", help="CPU time per training step on the real AV2 samples")
    parser.add_argument("--demo", nargs="+", metavar="ARM:SEED=RUN", default=None,
                        help="finished full-demo runs to tabulate against the constant-velocity world")
    parser.add_argument("--demo-data", type=Path, default=REPO / "data" / "synthetic" / "av2_multi",
                        help="the generated scenes the --demo runs were tested on")
    parser.add_argument("--report", action="store_true", help="print the table of the --out file, train nothing")
    args = parser.parse_args(argv)
    if args.report:
        print(table(json.loads(args.out.read_text())))
        return 0
    warnings.filterwarnings("ignore", message=".*self.trainer. reference")  # training_step's logs, no Trainer
    torch.set_num_threads(1)  # the setting of the slow test (tests/graphs.one_thread)
    if args.demo:
        result = demo_result(args.demo, args.demo_data)
        atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")
        print(table(result))
        print(f"wrote {args.out}")
        return 0
    if args.cost:
        costs = step_costs(args.root)
        for arm, _, _, seconds in costs:
            print(f"{arm}: {seconds / costs[0][3]:.2f}x the first arm's step")
        return 0
    arms = tuple(a for a in args.arms.split(",") if a)
    unknown = set(arms) - set(ARMS)
    if unknown:
        parser.error(f"--arms: unknown {sorted(unknown)}; choose from {', '.join(ARMS)}")
    result = run(args.root, args.seeds, args.steps, scenes=args.scenes, hidden=args.hidden, lr=args.lr,
                 drop=args.lr_drop, stage2=args.stage2, arms=arms)
    atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")
    print(table(result))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
