"""Command line: ``proin`` and ``lightning`` (the same LightningCLI), plus a few tools.

``proin fit|validate|test|predict -c conf/<name>.yaml`` run Lightning; the model and the data are
chosen in the YAML by ``class_path``. ``proin synth ...`` generates scenarios in the official
formats, ``proin plot ...`` draws predictions and attention maps of a checkpoint, ``proin forecast ...``
predicts raw scenario files (AV1 CSV + maps, AV2 folder) with a checkpoint, ``proin malloc
jemalloc|tcmalloc`` prints the environment that runs a command with that allocator, ``proin
export ...`` writes a checkpoint as ONNX (docs/export.md). ``proin --help``
lists them all, one line each (:data:`COMMAND_HELP`).
"""
from __future__ import annotations

import functools
import importlib
import inspect
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lightning.pytorch import LightningDataModule, LightningModule
from jsonargparse import ActionYesNo, Namespace
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from proin_pyg import timing
from proin_pyg.cli_checkpoint import (NETWORK, apply_checkpoint_network, move_outputs, pop_option,
                                      resolve_ckpt_path, typed_options)
from proin_pyg.execution import EXECUTION, Execution, ExecutionOptionWarning, migrate_argv, migrate_config
from proin_pyg.network_fit import DATA_FIXED_ARGS, network_mismatches


def _class_of(class_path: str) -> type:
    module, _, name = class_path.rpartition(".")
    return getattr(importlib.import_module(module), name)


def network_arg_from_data(key: str, data: Any, network: Any) -> Any:
    """``link_arguments`` rule: the network's ``key`` is what the data module fixes.

    ``data`` and ``network`` are the parsed ``class_path`` / ``init_args`` namespaces. The data module
    is built (cheap: it reads nothing before ``setup``) and asked :meth:`network_args`; a network
    value set in the config that differs from both the data's and the network's default is an
    error (a config sets each value once, in the data section), the default gives way silently.
    Data modules without ``network_args`` and networks without ``key`` keep their own value.
    """
    given = network.init_args.get(key) if network is not None and "init_args" in network else None
    if data is None or network is None or "class_path" not in data:
        return given
    module = _class_of(data.class_path)(**dict(data.get("init_args") or {}))
    fixed = module.network_args() if callable(getattr(module, "network_args", None)) else {}
    if key not in fixed:
        return given
    default = inspect.signature(_class_of(network.class_path)).parameters.get(key)
    if given is not None and network_mismatches({key: given}, {key: fixed[key]}) and \
            (default is None or network_mismatches({key: given}, {key: default.default})):
        raise ValueError(f"{NETWORK}.init_args.{key} = {given!r} disagrees with the data "
                         f"({data.class_path}): {fixed[key]!r}. The network takes {key} from the data "
                         "section: set it there, once")
    return fixed[key]


class ProInCLI(LightningCLI):
    """LightningCLI with the model and the data module chosen by ``class_path``.

    Adds ``test_after_fit`` (YAML ``test_after_fit: true`` or ``--test_after_fit``): after ``fit``,
    run ``test`` with the best checkpoint, which writes ``test_metrics.json``. Checkpoints given
    with ``--ckpt_path`` are read with ``weights_only=True`` (the default of ``--weights_only``
    here) and checked first, so a refused or corrupted file is an error naming it
    (:func:`proin_pyg.checkpoint_files.read_checkpoint`, :mod:`proin_pyg.registry`). Only the network's
    shape is taken from such a checkpoint; options and paths come from the config and the command
    line (:mod:`proin_pyg.cli_checkpoint`). A typed ``--trainer.default_root_dir`` moves the
    outputs the configs put under theirs; ``fit``, ``test`` and ``predict`` end by listing them.

    Links the network's data-fixed arguments (:data:`~proin_pyg.network_fit.DATA_FIXED_ARGS`: history and
    future lengths, lane attributes, type vocabulary, dilations, modes) to the data module's
    ``network_args()`` (:func:`network_arg_from_data`), so a config sets each once, in ``data``.
    """

    def _prepare_subcommand_parser(self, klass: type, subcommand: str, **kwargs: Any) -> LightningArgumentParser:
        parser = super()._prepare_subcommand_parser(klass, subcommand, **kwargs)
        if "weights_only" in self._subcommand_method_arguments.get(subcommand, ()):
            parser.set_defaults(weights_only=True)
        return parser

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        # remember what was typed: with --ckpt_path a typed network value is refused, a -c one replaced
        if isinstance(args, (dict, Namespace)):
            self._typed: set[str] = set()
            if isinstance(args, dict):
                args = migrate_config(args, "args") or args
            return super().parse_arguments(parser, args)
        argv = migrate_argv(list(sys.argv[1:] if args is None else args))
        self._typed = typed_options(argv)
        # a typed --trainer.default_root_dir moves every output the configs put under theirs
        root, argv = pop_option(argv, "trainer.default_root_dir")
        self.config = parser.parse_args(argv)
        if root is not None:
            subcommand = self.config.get("subcommand")
            move_outputs(self.config[subcommand] if subcommand else self.config, root)

    def _parse_ckpt_path(self) -> None:
        # Lightning would merge the checkpoint's hyper-parameters over the config here (beating
        # what was typed, choosing paths, importing their _class_path). Instead: the file is read
        # with weights_only=True and checked (refused, corrupted: an error naming it), and only
        # the network's shape is taken from it (proin_pyg.cli_checkpoint).
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        config = self.config[subcommand]
        path = resolve_ckpt_path(config, self.parser.error)
        if path is not None:
            apply_checkpoint_network(config, path, getattr(self, "_typed", set()), self.parser.error)

    def after_instantiate_classes(self) -> None:
        share_log_version(getattr(self.trainer, "loggers", []))

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_argument("--test_after_fit", action=ActionYesNo, nargs="?", default=False,
                            help="after fit, test the best checkpoint (writes test_metrics.json)")
        # how the network and the process run (proin_pyg.execution; conf/lean.yaml is an overlay)
        parser.add_class_arguments(Execution, EXECUTION, instantiate=False,
                                   help="how the network runs: backend, activation checkpointing, allocator")
        parser.add_argument("--keep_freed_memory", action=ActionYesNo, nargs="?", default=None,
                            help="deprecated: execution.keep_freed_memory")
        for key in DATA_FIXED_ARGS:
            rule = functools.partial(network_arg_from_data, key)
            rule.__name__ = f"{key} of the data module"  # type: ignore[attr-defined]  # --help shows it
            parser.link_arguments(("data", NETWORK), f"{NETWORK}.init_args.{key}", compute_fn=rule,
                                  apply_on="parse")

    def instantiate_classes(self) -> None:
        super().instantiate_classes()
        config = self.config[self.subcommand] if self.subcommand else self.config
        self.execution = execution_of(config)
        self.execution.apply(self.model)
        self.execution.apply_run(self.trainer, self.datamodule)

    def after_fit(self) -> None:
        if self.config[self.subcommand].get("test_after_fit"):
            best = getattr(self.trainer.checkpoint_callback, "best_model_path", "")
            self.trainer.test(self.model, datamodule=self.datamodule, ckpt_path=best or None, weights_only=True)
        self._print_outputs("fit")

    def after_test(self) -> None:
        self._print_outputs("test")

    def after_predict(self) -> None:
        self._print_outputs("predict")

    def _print_outputs(self, subcommand: str) -> None:
        timing.report(self.trainer)  # where the time went (a RunTimer callback configured: conf/demo.yaml)
        if self.trainer.is_global_zero:
            lines = output_lines(self.trainer, self.model, subcommand)
            print(f"\n{subcommand}: outputs\n" + "\n".join(f"  {line}" for line in lines))


def execution_of(config: Namespace) -> Execution:
    """The parsed ``execution`` section as :class:`~proin_pyg.execution.Execution`; the former
    top-level ``keep_freed_memory`` (a DeprecationWarning) fills in its field."""
    section = config.get(EXECUTION)
    fields = dict(vars(section)) if isinstance(section, Namespace) else dict(section or {})
    if config.get("keep_freed_memory") is not None:
        warnings.warn("keep_freed_memory is an execution option now: set execution.keep_freed_memory",
                      ExecutionOptionWarning, stacklevel=2)
        fields["keep_freed_memory"] = bool(config.get("keep_freed_memory"))
    return Execution(**fields)


def hand_worker_hooks(datamodule: Any) -> None:
    """Hand the data module the loader-worker hooks of the default execution (the trim of the
    free heap a forked worker inherits): ``Execution().apply_run(datamodule=datamodule)``."""
    Execution().apply_run(datamodule=datamodule)


def output_lines(trainer: Any, module: Any, subcommand: str) -> list[str]:
    """Where a run's outputs went, one ``what: path`` line each: checkpoints (fit), test metrics
    (test, or fit with ``test_after_fit``), the leaderboard file (predict), logs."""
    lines = []
    if subcommand == "fit":
        for cb in trainer.checkpoint_callbacks:
            path = (getattr(cb, "best_model_path", "") or getattr(cb, "last_model_path", "")
                    or getattr(cb, "_last_checkpoint_saved", ""))  # no monitor: the file it wrote last
            if path:
                what = f"best by {cb.monitor}" if getattr(cb, "monitor", None) else "latest"
                lines.append(f"checkpoint ({what}): {path}")
    results = getattr(module, "_results_dir", None)
    if subcommand in ("fit", "test") and callable(results):
        metrics = Path(results()) / "test_metrics.json"
        if metrics.is_file():
            lines.append(f"test metrics: {metrics}")
    if subcommand == "predict":
        from proin_pyg.io.prediction_writer import SubmissionWriter

        for cb in trainer.callbacks:
            if isinstance(cb, SubmissionWriter):
                lines.append(f"submission: {cb.output}")
                if cb.json_dir:
                    lines.append(f"submission JSON files: {cb.json_dir}")
    if trainer.loggers and trainer.log_dir:
        if (Path(trainer.log_dir) / timing.TIMING_FILE).is_file():
            lines.append(f"timing: {Path(trainer.log_dir) / timing.TIMING_FILE}")
        lines.append(f"logs: {trainer.log_dir}")
    return lines or ["none (no checkpoint callback, logger or writer is configured)"]


def share_log_version(loggers: Sequence[Any]) -> None:
    """Loggers writing under one ``save_dir/name`` with no version set share one ``version_N``
    folder (the first's next free one), instead of one folder each (CSV + TensorBoard)."""
    groups: dict[str, list[Any]] = {}
    for logger in loggers:
        if getattr(logger, "_version", 0) is None and getattr(logger, "root_dir", None):
            groups.setdefault(os.path.abspath(logger.root_dir), []).append(logger)
    for group in groups.values():
        if len(group) > 1:
            version = group[0].version
            for logger in group:
                logger._version = version


#: ``proin <tool>`` -> its entry point (module, function), imported only when used
TOOLS: dict[str, tuple[str, str]] = {
    "synth": ("proin_pyg.data.synthetic.cli", "main_synth"),
    "plot": ("proin_pyg.plot_cli", "main_plot"),
    "forecast": ("proin_pyg.forecast", "main_forecast"),
    "malloc": ("proin_pyg.memory", "main_malloc"),
    "table": ("proin_pyg.tables", "main"),
    "ensemble-heads": ("proin_pyg.ensemble_report", "main"),
    "curve": ("proin_pyg.curves", "main"),
    "export": ("proin_pyg.export_cli", "main_export"),
}


#: one line per subcommand, for ``proin --help`` (Lightning's four first, then the tools)
COMMAND_HELP: dict[str, str] = {
    "fit": "train a model from a YAML config (-c conf/<name>.yaml), optionally then test it",
    "validate": "one evaluation epoch on the validation split (val_* metrics)",
    "test": "evaluate a checkpoint: test_metrics.json, test_per_scenario.csv, worst/best plots",
    "predict": "write the leaderboard file (AV1 h5 / AV2 parquet) of a checkpoint",
    "forecast": "forecasts of a checkpoint for raw scenario files (AV1 CSV, AV2 folder): JSON + PNG",
    "plot": "plots of a checkpoint's forecasts and M2A attention maps (Fig. 4)",
    "synth": "generate scenarios in the official AV1 / AV2 file formats",
    "malloc": "print the environment that runs a command with jemalloc or tcmalloc",
    "table": "the paper's tables: rows x seeds as resumable runs, mean ± std, paired intervals",
    "ensemble-heads": "a self-ensemble checkpoint's heads alone against their k-means ensemble",
    "curve": "validation metrics per epoch of run folders, and the epoch each curve settles",
    "export": "a checkpoint as ONNX (model.onnx + model.json), checked in onnxruntime",
}


def help_text(prog: str = "proin") -> str:
    """The top-level help: every subcommand with one line."""
    lightning = [name for name in LightningCLI.subcommands() if name in COMMAND_HELP]
    tools = [name for name in TOOLS if name in COMMAND_HELP]
    width = max(len(name) for name in COMMAND_HELP)
    lines = [f"usage: {prog} <command> [options]    ({prog} <command> --help: its options)", "",
             "ProIn motion forecasting on PyTorch Geometric and Lightning.", "",
             "Lightning commands (configured by YAML: -c CONFIG, --print_config):"]
    lines += [f"  {name:<{width}}  {COMMAND_HELP[name]}" for name in lightning]
    lines += ["", "Tools:"]
    lines += [f"  {name:<{width}}  {COMMAND_HELP[name]}" for name in tools]
    return "\n".join(lines) + "\n"


def run_tool(name: str, argv: Sequence[str]) -> int:
    module, function = TOOLS[name]
    return int(getattr(importlib.import_module(module), function)(list(argv)) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``proin`` and ``lightning`` console scripts."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in TOOLS:
        return run_tool(args[0], args[1:])
    if not args or args[0] in ("-h", "--help"):
        prog = "lightning" if Path(sys.argv[0]).name == "lightning" else "proin"
        print(help_text(prog), end="", file=sys.stdout if args else sys.stderr)
        return 0 if args else 2  # no command: a usage error, as argparse has it
    ProInCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        args=None if argv is None else args,  # None: LightningCLI reads sys.argv itself
        auto_configure_optimizers=False,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
