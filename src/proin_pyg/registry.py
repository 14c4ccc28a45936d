"""What a checkpoint may name: the network classes it may build and the module its hyper-parameters
may name, with plain constructor arguments only.

A checkpoint is data, not code. ``torch.load(weights_only=True)`` (:mod:`proin_pyg.checkpoint_files`)
keeps pickled objects out, but a checkpoint still *names* things: the network class of its
``proin_network`` entry, and the ``_class_path`` / ``_instantiator`` of its ``hyper_parameters``
(what Lightning imports and calls). Only the names of this module are accepted:

* :data:`NETWORKS`: the network classes (``torch.nn.Module`` subclasses) a checkpoint may build,
  under the name ``on_save_checkpoint`` writes (``module.qualname``) and the configs' short one;
* :data:`MODULES`: the LightningModule classes its hyper-parameters may name;
* constructor arguments that the class's signature names, each a plain value (None, bool, int,
  float, str, or lists / str-keyed dicts of those) and never a nested ``class_path``;
* :data:`LAYERS`: the interaction layers a network's ``interaction_layer`` may name (a class path
  is imported and called: only registered ``torch.nn.Module`` classes).

Anything else is a :class:`~proin_pyg.checkpoint_files.CheckpointError` naming the file and the entry,
raised before any class is called. A network of your own is added with :func:`register_network`
(code you run, not a file you load).
"""
from __future__ import annotations

import inspect
import os
from collections.abc import Collection, Mapping
from typing import Any

import torch

from proin_pyg.baselines import ConstantVelocity
from proin_pyg.checkpoint_files import CheckpointError
from proin_pyg.execution import split_network_args
from proin_pyg.nn.interaction import InteractionConv
from proin_pyg.nn.proin import ProIn

#: class path -> network class that a checkpoint may build
NETWORKS: dict[str, type[torch.nn.Module]] = {}

#: class paths that a checkpoint's hyper-parameters may name as their ``_class_path``
MODULES: frozenset[str] = frozenset({"proin_pyg.module.ProInModule"})

#: the only ``_instantiator`` Lightning may import from a checkpoint's hyper-parameters
INSTANTIATORS: frozenset[str] = frozenset({"lightning.pytorch.cli.instantiate_module"})

#: class path -> interaction layer class that a checkpoint's ``interaction_layer`` may name
LAYERS: dict[str, type[torch.nn.Module]] = {}

#: network arguments whose string value is a class path, and the registry it must be found in
CLASS_PATH_ARGS: dict[str, dict[str, type[torch.nn.Module]]] = {"interaction_layer": LAYERS}

#: arguments of a network that choose how it runs, not its weights (the config may change them)
RUNTIME_ARGS: dict[type[torch.nn.Module], frozenset[str]] = {}

#: keys whose presence in a value means "build this class": never accepted from a checkpoint
CLASS_KEYS = frozenset({"class_path", "_class_path", "init_args", "dict_kwargs", "_instantiator"})


def register_network(cls: type[torch.nn.Module], *aliases: str, runtime: tuple[str, ...] = ()) -> None:
    """Let checkpoints build ``cls`` (under ``module.qualname`` and ``aliases``).

    Args:
        runtime: constructor arguments that do not change the weights (kernels, memory options):
            with ``--ckpt_path`` they may come from the config instead of the checkpoint.
    """
    if not (isinstance(cls, type) and issubclass(cls, torch.nn.Module)):
        raise TypeError(f"only torch.nn.Module subclasses can be registered as networks, not {cls!r}")
    for name in (f"{cls.__module__}.{cls.__qualname__}", *aliases):
        NETWORKS[name] = cls
    RUNTIME_ARGS[cls] = frozenset(runtime)


def register_interaction_layer(cls: type[torch.nn.Module], *aliases: str) -> None:
    """Let checkpoints name ``cls`` as their network's ``interaction_layer`` (under
    ``module.qualname`` and ``aliases``): import the module that defines your layer and call this
    before loading a checkpoint trained with it."""
    if not (isinstance(cls, type) and issubclass(cls, torch.nn.Module)):
        raise TypeError(f"only torch.nn.Module subclasses can be registered as layers, not {cls!r}")
    for name in (f"{cls.__module__}.{cls.__qualname__}", *aliases):
        LAYERS[name] = cls


register_interaction_layer(InteractionConv, "proin_pyg.nn.InteractionConv")
register_network(ProIn, "proin_pyg.nn.ProIn", runtime=("return_attention",))
register_network(ConstantVelocity)


def plain_value_problem(value: Any, where: str) -> str | None:
    """Why ``value`` is not a plain JSON-like value (or holds a ``class_path``), or None."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return None
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            problem = plain_value_problem(item, f"{where}[{i}]")
            if problem:
                return problem
        return None
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str):
                return f"{where} has a key {key!r} that is not a string"
            if key in CLASS_KEYS:
                return f"{where}.{key} names a class to build (not accepted from a checkpoint)"
            problem = plain_value_problem(item, f"{where}.{key}")
            if problem:
                return problem
        return None
    return f"{where} is a {type(value).__name__}, not a plain value"


def network_class(spec: Any, path: str | os.PathLike[str]) -> tuple[type[torch.nn.Module], dict[str, Any]]:
    """The registered class and checked constructor arguments of a ``proin_network`` entry.

    Args:
        spec: ``{'class_path': str, 'init_args': {name: plain value}}`` as read from ``path``.

    Returns:
        the class and its arguments, without the former network arguments that are execution
        options now (:data:`proin_pyg.execution.DEPRECATED_NETWORK_ARGS`, read with a
        DeprecationWarning; :func:`proin_pyg.execution.network_execution` gives them): those, and
        no other name outside the class's signature, are accepted.
    Raises:
        CheckpointError: naming ``path`` and the entry (one line): not a dict, a class outside
            :data:`NETWORKS`, an argument the class does not take, or a value that is not plain.
    """
    if not isinstance(spec, Mapping) or not isinstance(spec.get("class_path"), str):
        raise CheckpointError(f"{path}: malformed 'proin_network' entry: need a dict with a 'class_path' "
                              f"string, got a {type(spec).__name__}")
    class_path = spec["class_path"]
    cls = NETWORKS.get(class_path)
    if cls is None or not issubclass(cls, torch.nn.Module):
        raise CheckpointError(f"{path}: refused: 'proin_network' names {class_path[:200]!r}, which is not "
                              f"a registered network class (known: {', '.join(sorted(NETWORKS))})")
    init_args = spec.get("init_args", {})
    if not isinstance(init_args, Mapping):
        raise CheckpointError(f"{path}: malformed 'proin_network' entry: 'init_args' is a "
                              f"{type(init_args).__name__}, not a dict")
    init_args, moved = split_network_args(cls, init_args, f"{path}: proin_network.init_args")
    problem = init_args_problem(cls, {**init_args, **moved}, "proin_network.init_args", allowed=moved)
    if problem:
        raise CheckpointError(f"{path}: refused: {problem}")
    return cls, init_args


def init_args_problem(cls: type, init_args: Mapping[str, Any], where: str,
                      allowed: Collection[str] = ()) -> str | None:
    """Why ``init_args`` cannot be passed to ``cls``: a name its signature lacks (but those of
    ``allowed``: the explicit deprecation mapping), or a value that is not plain
    (:func:`plain_value_problem`); None if they can."""
    params = inspect.signature(cls).parameters
    named = {n for n, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    named |= set(allowed)
    for key, value in init_args.items():
        if not isinstance(key, str) or key not in named:
            return f"{where}.{str(key)[:80]} is not an argument of {cls.__name__}"
        problem = plain_value_problem(value, f"{where}.{key}")
        if problem:
            return problem
        known = CLASS_PATH_ARGS.get(key)
        if known is not None and value is not None and value not in known:
            return (f"{where}.{key} names {str(value)[:120]!r}, not a registered layer (known: "
                    f"{', '.join(sorted(known))}; a layer of your own: proin_pyg.registry."
                    "register_interaction_layer before loading)")
    return None


def check_hyper_parameters(hparams: Any, path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's ``hyper_parameters`` if they name only :data:`MODULES` / :data:`INSTANTIATORS`
    and hold only plain values (no nested ``class_path``).

    Raises:
        CheckpointError: naming ``path`` and the entry, in one line.
    """
    if hparams is None:
        return {}
    if not isinstance(hparams, Mapping):
        raise CheckpointError(f"{path}: malformed 'hyper_parameters': a {type(hparams).__name__}, not a dict")
    for key, allowed in (("_class_path", MODULES), ("_instantiator", INSTANTIATORS)):
        value = hparams.get(key)
        if value is not None and value not in allowed:
            raise CheckpointError(f"{path}: refused: hyper_parameters.{key} names {str(value)[:200]!r}, "
                                  f"which is not one of {', '.join(sorted(allowed))}")
    for key, value in hparams.items():
        if key in ("_class_path", "_instantiator"):
            continue
        problem = plain_value_problem(value, f"hyper_parameters.{key}")
        if problem:
            raise CheckpointError(f"{path}: refused: {problem}")
    return dict(hparams)
