"""How a network runs, apart from what it is: one options object, applied after construction.

:class:`Execution` gathers the options that change speed and memory but never a weight or an
output: the layer backend (``kernels``), activation checkpointing (``checkpoint_stages``,
``chunk_edges``) and the allocator / heap options of the process (``keep_freed_memory``,
``trim_worker_heap``). The network constructors take the paper's hyper-parameters only; the
configs set these in a section of their own (``execution:``, added by :class:`proin_pyg.cli.ProInCLI`;
``conf/lean.yaml`` is an overlay of it; docs/performance.md says why a section, not a callback).

``Execution(...).apply(module)`` runs every network inside ``module`` (a :class:`ProIn`, a
LightningModule holding one, ...) that way; ``Execution(...).apply_run(trainer, datamodule)`` sets
up the process and hands the data module its loader-worker hook.

Configs and checkpoints written before this object existed set ``kernels``, ``checkpoint_stages`` and
``chunk_edges`` among the network's ``init_args``. Those names, and only those
(:data:`DEPRECATED_NETWORK_ARGS`), are read into the execution options with a one-line
:class:`DeprecationWarning` (:func:`split_network_args`, :func:`migrate_config`, :func:`migrate_argv`).
"""
from __future__ import annotations

import dataclasses
import importlib
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

from torch import nn

from proin_pyg.nn.interaction import RenamedOptionWarning
from proin_pyg.nn.kernels import check_kernels, set_backend
from proin_pyg.nn.proin import STAGES, ProIn

__all__ = ["DEPRECATED_NETWORK_ARGS", "EXECUTION", "Execution", "ExecutionOptionWarning", "migrate_argv",
           "migrate_config", "network_execution", "set_recompute", "split_network_args"]

EXECUTION = "execution"  #: the config section (top-level key) of the execution options
NETWORK_PATH = ("model", "init_args", "model", "init_args")  #: the network's init_args in a config

class ExecutionOptionWarning(DeprecationWarning):
    """A former network argument (or top-level option) read into the execution options."""


# shown once per place (a DeprecationWarning outside __main__ is hidden by default)
warnings.filterwarnings("default", category=ExecutionOptionWarning)

#: network class -> its former constructor arguments that are execution options now (same names)
DEPRECATED_NETWORK_ARGS: dict[type[nn.Module], tuple[str, ...]] = {
    ProIn: ("kernels", "checkpoint_stages", "chunk_edges"),
}


@dataclass
class Execution:
    """How the network and the process run; no option changes a weight or an output.

    Attributes:
        kernels: the layer backend (:func:`proin_pyg.nn.kernels.set_backend`): ``"auto"`` (fused on
            CPU, reference elsewhere), ``"reference"`` (plain PyG layers) or ``"fused"``.
        checkpoint_stages: interaction stages (:data:`proin_pyg.nn.proin.STAGES`: ``a2l``,
            ``m2a_e``, ``a2a``, ``m2a_s``, ``m2a_m``) whose per-edge activations are recomputed in
            the backward pass instead of kept (activation checkpointing: same values and
            gradients, less memory, more compute).
        chunk_edges: edges per checkpointed range of those stages (smaller: less memory).
        keep_freed_memory: CPU jobs: glibc's malloc keeps freed blocks for reuse
            (:func:`proin_pyg.memory.tune_cpu_allocator`; faster, more resident memory).
        trim_worker_heap: each forked loader worker first drops the free heap it inherits
            (:func:`proin_pyg.memory.release_free_heap`), handed to the data module's
            ``add_worker_hook``.
    """

    kernels: str = "auto"
    checkpoint_stages: list[str] = field(default_factory=list)
    chunk_edges: int = 32768
    keep_freed_memory: bool = False
    trim_worker_heap: bool = True

    def __post_init__(self) -> None:
        check_kernels(self.kernels)
        if isinstance(self.checkpoint_stages, str):
            raise ValueError(f"checkpoint_stages is a list of stage names, not {self.checkpoint_stages!r}")
        self.checkpoint_stages = list(self.checkpoint_stages)
        unknown = set(self.checkpoint_stages) - set(STAGES)
        if unknown:
            raise ValueError(f"unknown checkpoint_stages {sorted(unknown)}; choose from {STAGES}")
        if int(self.chunk_edges) < 1:
            raise ValueError(f"chunk_edges must be >= 1, got {self.chunk_edges}")
        self.chunk_edges = int(self.chunk_edges)

    def apply(self, module: nn.Module) -> nn.Module:
        """Run ``module`` this way, in place: every layer on ``kernels``
        (:func:`~proin_pyg.nn.kernels.set_backend`) and, in every network inside it with
        interaction stages (``stage_blocks()``), each layer of the stages named by
        ``checkpoint_stages`` checkpointed in ranges of ``chunk_edges`` (its ``recompute`` set), the
        others not. A layer without a ``recompute`` attribute (an interaction layer of your own that
        does not offer it) is left as it is; one with the former name ``checkpoint`` instead gets
        that set (a :class:`~proin_pyg.nn.interaction.RenamedOptionWarning`). Parameters and
        ``state_dict`` do not change. Returns ``module``."""
        set_backend(module, self.kernels)
        for net in module.modules():
            stages = getattr(net, "stage_blocks", None)
            if not callable(stages):
                continue
            for name, blocks in stages().items():
                for block in blocks:
                    for layer in block.modules():
                        set_recompute(layer, name in self.checkpoint_stages, self.chunk_edges)
            if isinstance(net, ProIn):
                net.kernels = self.kernels
            net.execution = dataclasses.replace(self)
        return module

    def apply_run(self, trainer: Any = None, datamodule: Any = None) -> None:
        """Set up the process for a run: hand ``datamodule`` (one with ``add_worker_hook``) the
        worker-start trim of the free heap (``trim_worker_heap``), and with
        ``keep_freed_memory`` tune the allocator on a CPU job (the trainer's root device)."""
        from proin_pyg import memory

        add = getattr(datamodule, "add_worker_hook", None)
        if self.trim_worker_heap and callable(add):
            add(memory.release_free_heap)
        if self.keep_freed_memory and trainer is not None:
            memory.tune_cpu_allocator(trainer.strategy.root_device)


def set_recompute(layer: nn.Module, recompute: bool, chunk_edges: int) -> None:
    """``layer.recompute`` and ``layer.chunk_edges`` set, on a layer that has both; a layer of your
    own with the former name ``checkpoint`` (and ``chunk_edges``) gets that set, with one
    :class:`~proin_pyg.nn.interaction.RenamedOptionWarning`; any other layer is left as it is."""
    if not hasattr(layer, "chunk_edges"):
        return
    if hasattr(layer, "recompute"):
        layer.recompute = recompute
    elif hasattr(layer, "checkpoint"):
        warnings.warn(f"{type(layer).__name__}.checkpoint is read as the former name of recompute; "
                      "rename the attribute", RenamedOptionWarning, stacklevel=3)
        layer.checkpoint = recompute
    else:
        return
    layer.chunk_edges = chunk_edges


def _deprecated(cls: type, names: Sequence[str], where: str) -> None:
    warnings.warn(f"{where}: {', '.join(names)} of {cls.__name__} are execution options now; set them "
                  f"in the '{EXECUTION}:' section (proin_pyg.execution.Execution)", ExecutionOptionWarning,
                  stacklevel=3)


def split_network_args(cls: type, init_args: Mapping[str, Any], where: str = "init_args",
                       warn: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
    """``init_args`` of ``cls`` as (the network's arguments, the execution options among them).

    Only the names :data:`DEPRECATED_NETWORK_ARGS` lists for ``cls`` move (with one
    :class:`DeprecationWarning` naming ``where``); every other name stays, for the caller to check
    against the class's signature."""
    old = DEPRECATED_NETWORK_ARGS.get(cls, ()) if isinstance(cls, type) else ()
    network = {k: v for k, v in init_args.items() if k not in old}
    moved = {k: v for k, v in init_args.items() if k in old}
    if moved and warn:
        _deprecated(cls, sorted(moved), where)
    return network, moved


def network_execution(cls: type, init_args: Mapping[str, Any]) -> Execution:
    """The :class:`Execution` a checkpoint's network arguments imply: the defaults, with the
    former network arguments (``kernels``, ...) of a checkpoint written before this object read in.

    Raises:
        ValueError: one of them holds a value the options refuse (an unknown backend or stage).
    """
    _, moved = split_network_args(cls, init_args, warn=False)
    return Execution(**moved)


def migrate_config(config: Mapping[str, Any], where: str) -> Optional[dict[str, Any]]:
    """A copy of the parsed YAML ``config`` with the network's former execution arguments moved
    to its ``execution:`` section (one DeprecationWarning naming ``where``), or None when it sets none.
    A value the section already sets wins over the moved one."""
    node: Any = config
    for key in NETWORK_PATH[:-1]:
        node = node.get(key) if isinstance(node, Mapping) else None
    args = node.get("init_args") if isinstance(node, Mapping) else None
    if not isinstance(args, Mapping):
        return None
    cls = _network_class(node.get("class_path"))
    names = DEPRECATED_NETWORK_ARGS.get(cls, ()) if cls is not None else ()
    moved = {k: args[k] for k in names if k in args}
    if not moved:
        return None
    _deprecated(cls, sorted(moved), where)
    out = _copy(config)
    target = out
    for key in NETWORK_PATH:
        target = target[key]
    for key in moved:
        del target[key]
    section = out.get(EXECUTION) if isinstance(out.get(EXECUTION), dict) else {}
    out[EXECUTION] = {**moved, **section}
    return out


def migrate_argv(argv: Sequence[str]) -> list[str]:
    """Command-line arguments with the network's former execution options moved to ``execution``:
    a typed ``--model.init_args.model.init_args.kernels X`` (or ``--model.model.kernels=X``) becomes
    ``--execution.kernels X``, and a ``-c`` / ``--config`` file that sets them among the network's
    ``init_args`` is passed on as its migrated YAML text (:func:`migrate_config`). Files without
    them are passed on unchanged. Each move warns once (DeprecationWarning)."""
    import yaml

    names = sorted({n for old in DEPRECATED_NETWORK_ARGS.values() for n in old})
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in ("-c", "--config") and i + 1 < len(argv):
            value = argv[i + 1]
            migrated = None
            if os.path.isfile(value):
                with open(value, encoding="utf-8") as f:
                    loaded = yaml.safe_load(f)
                if isinstance(loaded, Mapping):
                    migrated = migrate_config(loaded, value)
            out += [token, value if migrated is None else yaml.safe_dump(migrated, sort_keys=False)]
            i += 2
            continue
        if isinstance(token, str) and token.startswith("--config="):
            out += migrate_argv(["--config", token.split("=", 1)[1]])
            i += 1
            continue
        if isinstance(token, str) and token.startswith("--"):
            option, eq, rest = token[2:].partition("=")
            parts = [p for p in option.split(".") if p != "init_args"]
            if len(parts) == 3 and parts[:2] == ["model", "model"] and parts[2] in names:
                warnings.warn(f"--{option}: {parts[2]} is an execution option now; type "
                              f"--{EXECUTION}.{parts[2]}", ExecutionOptionWarning, stacklevel=2)
                out.append(f"--{EXECUTION}.{parts[2]}{eq}{rest}")
                i += 1
                continue
        out.append(token)
        i += 1
    return out


def _network_class(class_path: Any) -> Optional[type]:
    """The class of :data:`DEPRECATED_NETWORK_ARGS` a config's network ``class_path`` names
    (``proin_pyg.nn.ProIn``, ``proin_pyg.nn.proin.ProIn``, ...; none given: an overlay of the
    default network, :class:`ProIn`), else None."""
    if class_path is None:
        return ProIn
    if not isinstance(class_path, str):
        return None
    module, _, name = class_path.rpartition(".")
    if not any(name == cls.__qualname__ for cls in DEPRECATED_NETWORK_ARGS):
        return None
    if module != "proin_pyg" and not module.startswith("proin_pyg."):
        return None  # the classes (and their re-exports) live in this package: import nothing else
    try:
        found = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None
    return found if found in DEPRECATED_NETWORK_ARGS else None


def _copy(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_copy(v) for v in value]
    return value
