"""How ``--ckpt_path`` meets the config: the rule of :class:`proin_pyg.cli.ProInCLI`.

* The **network's shape** (every constructor argument of the checkpoint's ``proin_network`` but the
  runtime ones of :data:`proin_pyg.registry.RUNTIME_ARGS` and the data-fixed ones, which the data
  section sets and the module checks) comes from the checkpoint. A ``-c`` file (or a default) that
  says otherwise is overridden with a one-line notice naming the key, the config's value and the
  checkpoint's; a value typed on the command line that differs is refused, naming both.
* **Evaluation and training options** (``miss_threshold``, ``lr_schedule``, loss weights, ...) and
  **paths** (``metrics_dir``, ...) come from the config and the command line only: the checkpoint's
  hyper-parameters are checked (:func:`proin_pyg.registry.check_hyper_parameters`) and never applied.
* ``--ckpt_path last`` is the newest ``last.ckpt`` (or ``last-vN.ckpt``) of the run folders
  (:func:`find_last`); none is an error, never a run with fresh weights.
"""
from __future__ import annotations

import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jsonargparse import Namespace

from proin_pyg.checkpoint_files import read_checkpoint
from proin_pyg.network_fit import DATA_FIXED_ARGS, same_value
from proin_pyg.registry import NETWORKS, RUNTIME_ARGS, check_hyper_parameters, network_class

NETWORK = "model.init_args.model"  #: the network inside ProInModule, in the parsed config
LAST = re.compile(r"last(-v\d+)?\.ckpt")
#: Lightning's own ``ckpt_path`` words, resolved by the trainer
LIGHTNING_WORDS = ("best", "hpc")


def typed_options(args: Sequence[str]) -> set[str]:
    """Dotted option names typed in ``args``, with every ``init_args`` step dropped:
    ``--model.init_args.model.init_args.hidden=64`` and ``--model.model.hidden 64`` both give
    ``'model.model.hidden'``."""
    names = set()
    for token in args:
        if isinstance(token, str) and token.startswith("--"):
            parts = token[2:].split("=", 1)[0].split(".")
            names.add(".".join(p for p in parts if p != "init_args"))
    return names


def find_last(config: Namespace) -> Path | None:
    """The newest ``last.ckpt`` / ``last-vN.ckpt`` under the config's ``ModelCheckpoint`` folders
    and ``trainer.default_root_dir`` (searched with its subfolders; ``lightning_logs`` if unset)."""
    folders = [Path(d) for d in model_checkpoint_dirs(config)]
    roots = [Path(config.get("trainer.default_root_dir") or "lightning_logs")]
    found = [p for d in folders if d.is_dir() for p in d.iterdir() if LAST.fullmatch(p.name)]
    for root in roots:
        for folder, _, files in os.walk(root):
            found += [Path(folder) / f for f in files if LAST.fullmatch(f)]
    found = [p for p in found if p.is_file()]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def search_places(config: Namespace) -> str:
    """Where :func:`find_last` looks, in words."""
    places = [*model_checkpoint_dirs(config), config.get("trainer.default_root_dir") or "lightning_logs"]
    return ", ".join(dict.fromkeys(str(p) for p in places))


def model_checkpoint_dirs(config: Namespace) -> list[str]:
    """The ``dirpath`` of every ``ModelCheckpoint`` callback of the config (where fit saves)."""
    callbacks = config.get("trainer.callbacks") or []
    return [cb.init_args.dirpath for cb in callbacks if isinstance(cb, Namespace)
            and str(cb.get("class_path", "")).endswith("ModelCheckpoint")
            and cb.get("init_args") is not None and cb.init_args.get("dirpath")]


def resolve_ckpt_path(config: Namespace, error: Any) -> str | None:
    """``config.ckpt_path`` made a file path (``last`` resolved), or None when unset or a word
    the trainer resolves (``best``, ``hpc``, ``registry...``); ``error(msg)`` for a missing one."""
    path = config.get("ckpt_path")
    if path is None or path in LIGHTNING_WORDS or str(path).startswith("registry"):
        return None
    if path == "last":
        found = find_last(config)
        if found is None:
            error(f"--ckpt_path last: no last.ckpt under {search_places(config)}. Train first "
                  "(fit writes last.ckpt after every epoch) or give the checkpoint's path")
        config["ckpt_path"] = path = str(found)
        print(f"--ckpt_path last: {path}", file=sys.stderr)
    if not os.path.isfile(path):
        error(f"--ckpt_path {path}: no such checkpoint file")
    return str(path)


def apply_checkpoint_network(config: Namespace, path: str, typed: set[str], error: Any) -> list[str]:
    """Check the checkpoint file at ``path`` and give ``config`` its network (the module's rule above).

    Args:
        config: the subcommand's parsed config (changed in place).
        typed: the options typed on the command line (:func:`typed_options`).
        error: called with a one-line message to refuse (the parser's ``error``).
    Returns:
        the notices printed (one line per overridden key).
    Raises:
        CheckpointError: the file is refused (:mod:`proin_pyg.registry`) or unreadable.
    """
    ckpt = read_checkpoint(path)
    check_hyper_parameters(ckpt.get("hyper_parameters"), path)
    if "proin_network" not in ckpt or config.get(NETWORK) is None:
        return []
    cls, saved = network_class(ckpt["proin_network"], path)
    network = config[NETWORK]
    here = NETWORKS.get(network.get("class_path"))
    notices, refused = [], []
    if here is not cls:
        entry = f"{NETWORK}.class_path"
        if "model.model" in typed or "model.model.class_path" in typed:
            refused.append(f"{entry}: typed {network.get('class_path')}, checkpoint {ckpt['proin_network']['class_path']}")
        else:
            notices.append(f"{entry}: the config's {network.get('class_path')} replaced by the checkpoint's "
                           f"{ckpt['proin_network']['class_path']}")
            network.class_path = f"{cls.__module__}.{cls.__qualname__}"
            network.init_args = Namespace()
    init_args = network.get("init_args") or Namespace()
    for key, value in saved.items():
        if key in RUNTIME_ARGS.get(cls, ()) or key in DATA_FIXED_ARGS:
            continue
        current = init_args.get(key)
        if key in init_args and same_value(current, value):
            continue
        if f"model.model.{key}" in typed:
            refused.append(f"--{NETWORK}.init_args.{key} {current!r} typed, checkpoint {value!r}")
            continue
        if key in init_args:
            notices.append(f"{NETWORK}.init_args.{key}: the config's {current!r} replaced by the checkpoint's "
                           f"{value!r}")
        init_args[key] = value
    network.init_args = init_args
    if refused:
        error(f"{path}: the network's shape comes from the checkpoint, and the command line asks for "
              f"another: {'; '.join(refused)}. Drop the option, or give a checkpoint trained with it")
    for notice in notices:
        print(f"note: {notice} (--ckpt_path {path}: the network's shape comes from the checkpoint)",
              file=sys.stderr)
    return notices


#: the former names (``checkpoint`` said neither which callback nor what is taken from the file)
checkpoint_dirpaths = model_checkpoint_dirs
apply_checkpoint = apply_checkpoint_network

#: init_args of loggers, callbacks and the module that name where outputs go
OUTPUT_KEYS = ("save_dir", "dirpath", "output", "json_dir", "metrics_dir")


def pop_option(args: list[str], name: str) -> tuple[str | None, list[str]]:
    """The last value typed for ``--name`` (``--name X`` or ``--name=X``) and ``args`` without it."""
    value, rest, i = None, [], 0
    while i < len(args):
        token = args[i]
        if token == f"--{name}" and i + 1 < len(args):
            value, i = args[i + 1], i + 2
            continue
        if isinstance(token, str) and token.startswith(f"--{name}="):
            value = token.split("=", 1)[1]
        else:
            rest.append(token)
        i += 1
    return value, rest


def move_outputs(config: Namespace, root: str) -> list[str]:
    """Set ``trainer.default_root_dir`` to ``root`` and move every output path of the config's
    loggers, callbacks and module that lies under the old one (the configs write all their
    outputs under it) to the same place under ``root``.

    Returns:
        the moved entries, ``'old -> new'``.
    """
    old = config.get("trainer.default_root_dir")
    config["trainer.default_root_dir"] = root
    if not old:
        return []
    old_path = Path(os.path.normpath(old))
    moved = []
    loggers = config.get("trainer.logger")
    entries = [*(loggers if isinstance(loggers, list) else [loggers]), *(config.get("trainer.callbacks") or []),
               config.get("model")]
    for entry in entries:
        init_args = entry.get("init_args") if isinstance(entry, Namespace) else None
        if not isinstance(init_args, Namespace):
            continue
        for key in OUTPUT_KEYS:
            value = init_args.get(key)
            if not isinstance(value, str):
                continue
            path = Path(os.path.normpath(value))
            if path == old_path or old_path in path.parents:
                init_args[key] = str(Path(root) / path.relative_to(old_path))
                moved.append(f"{value} -> {init_args[key]}")
    return moved
