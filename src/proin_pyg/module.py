"""The Lightning module: two-stage training (§III-E, §IV-A), official metrics, predictions.

One run holds both stages: epochs ``[0, stage2_start_epoch)`` train with eq:L_1 + eq:cls, later
epochs with eq:reg_s2 + eq:cls. The learning rate follows ``lr_schedule`` (piecewise constant per
epoch, see :mod:`proin_pyg.schedule`). Checkpoints carry the epoch and the scheduler, so a resumed
run continues in the same stage at the same learning rate.
"""
from __future__ import annotations

import inspect
import logging
import os
from pathlib import Path
from typing import Any, Literal

import torch
from lightning.pytorch import LightningModule, seed_everything
from torch import Tensor
from torch_geometric.data import HeteroData
from torchmetrics import MetricCollection

from proin_pyg import report
from proin_pyg.checkpoint_files import CheckpointError, read_checkpoint, weights_mismatch
from proin_pyg.ensemble import FEATURES, ensemble_heads
from proin_pyg.execution import network_execution
from proin_pyg.finite_inputs import non_finite_inputs, sanitize_inputs
# the forecast helpers lived here: re-exported for ``from proin_pyg.module import ...``
from proin_pyg.forecasts import (constant_velocity_fallback, focal_forecasts, focal_predictions,  # noqa: F401
                                 focal_scenes)
from proin_pyg.forecasts_worlds import world_forecasts
from proin_pyg.losses import ProInLoss
from proin_pyg.metrics import BranchStats, forecasting_metric_collection, non_finite_forecasts
from proin_pyg.network_fit import DATA_FIXED_ARGS, network_mismatches
from proin_pyg.registry import RUNTIME_ARGS, check_hyper_parameters, init_args_problem, network_class
from proin_pyg.report import ScenarioReport
from proin_pyg.report_worlds import WorldReport, count_columns, merge_rows, world_columns
from proin_pyg.metrics_multi import world_inputs, world_metric_collection
from proin_pyg.worlds import num_scenes, scene_index, scored_agents
from proin_pyg.report import finite_or_none as _finite_or_none  # noqa: F401 (its former name)
from proin_pyg.scenario_names import scenario_names
from proin_pyg.schedule import PAPER_LR_SCHEDULE, PAPER_STAGE2_START, lr_at, validate_schedule

log = logging.getLogger(__name__)

#: constructor arguments that are paths: never taken from a checkpoint
PATH_HPARAMS = ("metrics_dir",)


class ProInModule(LightningModule):
    """Trains and evaluates a :class:`proin_pyg.nn.ProIn` network.

    Args:
        model: the network (YAML: ``class_path: proin_pyg.nn.ProIn`` with its ``init_args``), or a
            baseline such as :class:`proin_pyg.baselines.ConstantVelocity`.
        loss: loss weights (default: the paper's ε=0.2, η=2, ζ=8, ς=4, α=1, β=0.2).
        lr_schedule: ``[[start_epoch, lr], ...]``; default the paper's 1e-3/1e-4/1e-3/1e-4 at 0/32/34/80.
        stage2_start_epoch: first epoch of the second stage (paper: 34).
        supervise: ``"all"`` agents with a valid future (LaneGCN) or ``"focal"`` only.
        weight_decay: Adam weight decay (paper: none).
        miss_threshold: metres, for MR.
        metrics_dir: where ``test`` writes ``test_metrics.json``, ``test_per_scenario.csv`` and
            ``test_plots/`` (default: the logger's folder; :mod:`proin_pyg.report`).
        test_plots: the worst and the best scenes (by minFDE_6) that ``test`` plots (0: none).
        reseed_every_epoch: seed torch/numpy/random with ``seed_everything``'s seed + epoch at the
            start of each training epoch, so shuffling and augmentation of an epoch do not depend
            on what ran before it and a resumed run is identical to an uninterrupted one.
        ensemble_features: what the self-ensemble's k-means clusters (``num_heads > 1``): the
            forecasts' ``"endpoint"`` (default) or whole ``"trajectory"`` (:mod:`proin_pyg.ensemble`).
        multi_agent: also evaluate the Argoverse 2 multi-agent task (:mod:`proin_pyg.metrics_multi`):
            mode k of every scored agent is world k, with the scored agents' mean probability
            (:func:`proin_pyg.worlds.world_probabilities`; for the joint decoder its world
            probability). Logs ``val_avgMinFDE_6``, ... and ``test_avgMinADE_6``, ...
            (``test_metrics.json``) and adds the columns of :mod:`proin_pyg.report_worlds` to
            ``test_per_scenario.csv``; the focal agent's metrics stay beside them.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        loss: ProInLoss | None = None,
        lr_schedule: list[list[float]] | None = None,
        stage2_start_epoch: int = PAPER_STAGE2_START,
        supervise: Literal["all", "focal"] = "all",
        weight_decay: float = 0.0,
        miss_threshold: float = 2.0,
        metrics_dir: str | None = None,
        reseed_every_epoch: bool = True,
        test_plots: int = 3,
        ensemble_features: Literal["endpoint", "trajectory"] = "endpoint",
        multi_agent: bool = False,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["model", "loss"])
        self.lr_schedule = [list(r) for r in (lr_schedule or PAPER_LR_SCHEDULE)]
        validate_schedule(self.lr_schedule)
        self.model = model
        self.loss = loss if loss is not None else ProInLoss()
        self.stage2_start_epoch = stage2_start_epoch
        self.supervise = supervise
        self.weight_decay = weight_decay
        self.metrics_dir = metrics_dir
        self.reseed_every_epoch = reseed_every_epoch
        if ensemble_features not in FEATURES:
            raise ValueError(f"ensemble_features must be one of {FEATURES}, got {ensemble_features!r}")
        self.ensemble_features = ensemble_features
        self.val_metrics = forecasting_metric_collection(miss_threshold=miss_threshold).clone(prefix="val_")
        self.test_metrics = forecasting_metric_collection(miss_threshold=miss_threshold).clone(prefix="test_")
        self.test_branches = BranchStats(num_modes=int(getattr(model, "num_modes", 6)))
        self.test_report = ScenarioReport(miss_threshold, test_plots)
        self.multi_agent = bool(multi_agent)
        if self.multi_agent:
            self.val_worlds = world_metric_collection(miss_threshold=miss_threshold).clone(prefix="val_")
            self.test_worlds = world_metric_collection(miss_threshold=miss_threshold).clone(prefix="test_")
            self.test_world_report = WorldReport(miss_threshold)
        self.skipped_batches = 0
        #: focal agents with / without a complete future, bad batches, non-finite forecasts
        self._test_counts = [0, 0, 0, 0]
        #: training batches not yet checked for a skip: (bool [M + 1] device flags, what, scenarios)
        self._pending_skips: list[tuple[Tensor, list[str], list[str]]] = []

    # ------------------------------------------------------------------ network against data
    def setup(self, stage: str) -> None:
        """Refuse data whose scenes the network was not built for (history / future lengths, lane
        attributes, type vocabulary, dilations, modes): a clear error before the first batch."""
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        network_args = getattr(datamodule, "network_args", None)
        if callable(network_args):
            wrong = network_mismatches(getattr(self.model, "init_args", {}), network_args())
            if wrong:
                raise ValueError(f"the network does not fit the data ({type(datamodule).__name__}): "
                                 + "; ".join(wrong) + ". Build the network from the data's values "
                                 "(the CLI links them: set each once, in the data section)")

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint whose network was built with other data-fixed arguments than this
        one (a checkpoint for LaneConv(1, 2, 4) on data with LaneConv(1, 2, 4, 8) edges)."""
        saved = checkpoint.get("proin_network", {}).get("init_args", {})
        current = getattr(self.model, "init_args", {})
        wrong = network_mismatches(current, {k: saved[k] for k in DATA_FIXED_ARGS if k in saved},
                                   names=("this run", "checkpoint"))
        if wrong:
            raise ValueError("the checkpoint's network was built for other data than this run's: "
                             + "; ".join(wrong) + ". Use the data config the checkpoint was trained with")
        runtime = RUNTIME_ARGS.get(type(self.model), frozenset())
        shape = {k: v for k, v in saved.items() if k not in runtime and k not in DATA_FIXED_ARGS}
        wrong = network_mismatches(current, shape, names=("this run", "checkpoint"))
        if wrong:
            raise ValueError("the checkpoint's network has another shape than this run's: " + "; ".join(wrong)
                             + ". Build the network with the checkpoint's values (the CLI takes them from "
                             "--ckpt_path when the option is not typed; in Python: ProInModule.load)")
        old_bias = [k for k in checkpoint.get("state_dict", {}) if k.endswith("phi3.lin2.bias")]
        fitting = self._trainer is not None and self.trainer.state.fn == "fit"
        if old_bias and fitting and checkpoint.get("optimizer_states"):
            raise ValueError("the checkpoint was written before φ3's last Linear lost its bias (it never "
                             f"changed an output; {old_bias[0]}): its weights load for test, predict, "
                             "forecast and plot, but its optimizer state does not fit this network, so "
                             "training cannot resume from it")

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the network's class and constructor arguments so :meth:`load` needs no config."""
        cls = type(self.model)
        checkpoint["proin_network"] = {"class_path": f"{cls.__module__}.{cls.__qualname__}",
                                       "init_args": dict(getattr(self.model, "init_args", {}))}

    @classmethod
    def load(cls, path: str | os.PathLike[str], map_location: Any = "cpu") -> "ProInModule":
        """A module from a checkpoint alone (network rebuilt from the checkpoint), in eval mode.

        The file is read with ``torch.load(weights_only=True)`` (:mod:`proin_pyg.checkpoint_files`). The
        network is built only if its class is registered (:mod:`proin_pyg.registry`) and its
        arguments are plain values its signature names; the module's hyper-parameters are taken
        the same way, except paths (:data:`PATH_HPARAMS`: a checkpoint chooses no folder). The
        network runs on the default :class:`~proin_pyg.execution.Execution` (a checkpoint written
        before it existed: on the options its network arguments held; ``Execution(...).apply``
        changes them).

        Raises:
            CheckpointError: naming ``path``: refused (objects beyond tensors and plain values, a
                class or argument outside the registry), truncated/corrupted, not a proin_pyg
                checkpoint, or weights that do not fit (one line).
        """
        ckpt = read_checkpoint(path, map_location, require=("state_dict", "proin_network"))
        network_cls, init_args = network_class(ckpt["proin_network"], path)
        hparams = check_hyper_parameters(ckpt.get("hyper_parameters"), path)
        names = inspect.signature(cls.__init__).parameters
        hparams = {k: v for k, v in hparams.items()
                   if k in names and k not in ("self", "model", "loss") and k not in PATH_HPARAMS}
        problem = init_args_problem(cls, hparams, "hyper_parameters")
        if problem:
            raise CheckpointError(f"{path}: refused: {problem}")
        try:
            network = network_execution(network_cls, ckpt["proin_network"].get("init_args", {})).apply(
                network_cls(**init_args))
            module = cls(network, **hparams)
        except (TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: cannot build the network {ckpt['proin_network']['class_path']} "
                                  f"or its module from the checkpoint's arguments: {err}") from err
        state = ckpt["state_dict"]
        if not isinstance(state, dict) or any(not isinstance(v, torch.Tensor) for v in state.values()):
            raise CheckpointError(f"{path}: malformed 'state_dict': not a dict of tensors")
        try:
            module.load_state_dict(state)
        except (RuntimeError, TypeError, AttributeError) as err:
            raise CheckpointError(f"{path}: the weights do not fit {ckpt['proin_network']['class_path']}: "
                                  f"{weights_mismatch(module.state_dict(), state)}") from err
        return module.eval()

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path: Any, *args: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        """Lightning's loader, after a check that the checkpoint's hyper-parameters name only the
        project's module and Lightning's own instantiator (Lightning imports both from them)."""
        if isinstance(checkpoint_path, (str, os.PathLike)):
            check_hyper_parameters(read_checkpoint(checkpoint_path).get("hyper_parameters"), checkpoint_path)
        return super().load_from_checkpoint(checkpoint_path, *args, **kwargs)

    # ------------------------------------------------------------------ helpers
    @property
    def stage(self) -> int:
        """1 during the warm-up stage (eq:L_1), 2 afterwards (eq:reg_s2)."""
        return 1 if self.current_epoch < self.stage2_start_epoch else 2

    def forward(self, batch: HeteroData) -> Any:
        return self.model(batch)

    def predict_modes(self, batch: HeteroData) -> tuple[Tensor, Tensor]:
        """K trajectories and probabilities of every agent: traj [N, K, F, 2], prob [N, K].

        With several heads (self-ensemble, §IV-D) the H·K trajectories are clustered into K.
        """
        out = self.model(batch)
        if out.traj.shape[0] == 1:
            return out.traj[0], out.prob[0]
        return ensemble_heads(out.traj, out.prob, num_modes=out.traj.shape[2], features=self.ensemble_features)

    def _bad_batch(self, batch: HeteroData, where: str) -> bool:
        bad = non_finite_inputs(batch)
        if bad:
            self.skipped_batches += 1
            log.warning(
                "%s: skipped a batch with non-finite values in %s (scenarios %s); %d skipped so far",
                where, ", ".join(bad), ", ".join(scenario_names(batch)), self.skipped_batches,
            )
        return bool(bad)

    # ------------------------------------------------------------------ training
    def on_train_epoch_start(self) -> None:
        if self.reseed_every_epoch:
            base = int(os.environ.get("PL_GLOBAL_SEED", "0"))
            seed_everything(base + self.current_epoch, workers=True, verbose=False)
            os.environ["PL_GLOBAL_SEED"] = str(base)  # keep the run's own seed for later epochs

    def training_step(self, batch: HeteroData, batch_idx: int) -> Tensor:
        """The batch's loss; a zero loss that keeps the graph for a batch to skip.

        A batch with non-finite inputs or without a supervised agent is skipped without a host
        sync and without leaving one DDP rank out of the backward pass: the network runs on the
        batch with non-finite values zeroed (so every value and gradient stays finite), and the
        loss is replaced by 0 (every gradient is then exactly 0; Adam's moments still decay).
        Skips are counted and logged by name shortly after (:meth:`_report_skips`).
        """
        clean, bad_inputs, what = sanitize_inputs(batch)
        out = self.model(clean)
        agent = clean["agent"]
        supervised = agent.y_valid  # agents without a valid step are excluded by the loss itself
        if self.supervise == "focal":
            supervised = supervised & agent.is_focal.unsqueeze(1)
        terms: dict[str, Tensor] = {}
        worlds = ({"scene": scene_index(agent), "scored": scored_agents(agent),
                   "num_scenes": num_scenes(clean)} if getattr(self.loss, "world_level", False) else {})
        for h in range(out.traj.shape[0]):
            head_terms = self.loss(out.traj[h], out.prob[h], agent.y, supervised, stage=self.stage, **worlds)
            for name, value in head_terms.items():
                terms[name] = terms.get(name, 0.0) + value / out.traj.shape[0]
        flags = torch.cat([bad_inputs, ~supervised.any().reshape(1)])
        skip = flags.any()
        loss = torch.where(skip, torch.zeros_like(terms["loss"]), terms["loss"])
        self._pending_skips.append((flags, what, scenario_names(batch)))
        if len(self._pending_skips) >= 64:
            self._report_skips()
        bsz = batch.num_graphs if hasattr(batch, "num_graphs") else 1
        self.log_dict({f"train_{k}": v.detach() for k, v in terms.items() if k != "loss"}, batch_size=bsz)
        self.log("train_loss", loss.detach(), batch_size=bsz, prog_bar=True)
        self.log("stage", float(self.stage), batch_size=bsz)
        return loss

    def on_train_epoch_end(self) -> None:
        self._report_skips()

    def _report_skips(self) -> int:
        """Count and log (by scenario) the pending training batches that were skipped (one sync)."""
        if not self._pending_skips:
            return 0
        pending, self._pending_skips = self._pending_skips, []
        flags = torch.cat([f for f, _, _ in pending]).cpu().tolist()
        found = 0
        for flags_of, what, names in pending:
            mine, flags = flags[:len(what) + 1], flags[len(what) + 1:]
            if not any(mine):
                continue
            found += 1
            self.skipped_batches += 1
            causes = [w for w, bad in zip(what, mine) if bad] + (["no supervised agent"] if mine[-1] else [])
            reason = ", ".join(c if c == "no supervised agent" else f"non-finite values in {c}" for c in causes)
            log.warning("train: skipped a batch (%s; scenarios %s); %d skipped so far",
                        reason, ", ".join(names), self.skipped_batches)
        return found

    def configure_optimizers(self) -> Any:
        optimizer = torch.optim.Adam(self.parameters(), lr=1.0, weight_decay=self.weight_decay)
        schedule = self.lr_schedule
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: lr_at(epoch, schedule))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, batch: HeteroData, metrics: MetricCollection, where: str) -> None:
        if self._bad_batch(batch, where):
            self._test_counts[2] += where == "test"
            return
        traj, prob = self.predict_modes(batch)
        if self.multi_agent:
            self._evaluate_worlds(batch, traj, prob, where)
        traj, prob, y = focal_predictions(batch, traj, prob)
        valid = batch["agent"].y_valid[batch["agent"].is_focal].all(dim=1)
        if where == "test":
            scored = int(valid.sum())
            self._test_counts[0] += scored
            self._test_counts[1] += valid.numel() - scored
            self._test_counts[3] += int(non_finite_forecasts(traj[valid], prob[valid]).sum())
        if not bool(valid.any()):
            return
        metrics.update(traj[valid], prob[valid], y[valid])
        if where == "test":
            self.test_branches.update(traj[valid], prob[valid], y[valid])
            self.test_report.update(batch, focal_scenes(batch)[valid], traj[valid], prob[valid],
                                    y[valid])

    def _evaluate_worlds(self, batch: HeteroData, traj: Tensor, prob: Tensor, where: str) -> None:
        """Multi-agent metrics of the batch's scenes: traj [N, K, F, 2], prob [N, K] of all agents."""
        args = world_inputs(batch, traj, prob)
        (self.test_worlds if where == "test" else self.val_worlds).update(*args)
        if where == "test":
            self.test_world_report.update(batch, *args)

    def validation_step(self, batch: HeteroData, batch_idx: int) -> None:
        self._evaluate(batch, self.val_metrics, "val")

    def on_validation_epoch_end(self) -> None:
        self.log_dict(self.val_metrics.compute(), prog_bar=True)
        self.val_metrics.reset()
        if self.multi_agent:
            self.log_dict(self.val_worlds.compute())
            self.val_worlds.reset()

    def test_step(self, batch: HeteroData, batch_idx: int) -> None:
        self._evaluate(batch, self.test_metrics, "test")

    def on_test_epoch_start(self) -> None:
        self._test_counts = [0, 0, 0, 0]
        if self.multi_agent:
            self.test_worlds.reset()
            self.test_world_report.reset()

    def on_test_epoch_end(self) -> None:
        """Write ``test_metrics.json``, the per-scenario CSV and the plots (rank 0; :mod:`proin_pyg.report`).

        Raises:
            RuntimeError: no scene could be evaluated, or every forecast was non-finite (NaN or
                inf: broken weights, named by their checkpoint); nothing is written then.
        """
        counts = torch.tensor(self._test_counts, dtype=torch.long, device=self.device)
        scored, unscored, bad, broken = (int(c) for c in self.trainer.strategy.reduce(counts, reduce_op="sum"))
        counts_entry = report.test_counts(scored, unscored, broken, bad)
        if scored == 0 or broken == scored:
            self.test_metrics.reset()
            self.test_branches.reset()
            self.test_report.reset()
            note = report.no_metrics_note(scored, unscored, bad, self.trainer.ckpt_path)
            log.warning(note)
            if self.trainer.is_global_zero:
                report.write_metrics({"ground_truth": False, "note": note, **counts_entry},
                                     self._results_dir())
            return
        if broken:
            log.warning("test: %d of the %d forecasts are non-finite (NaN or inf): counted as misses and "
                        "left out of minADE / minFDE / brier-minFDE (non_finite in %s)", broken, scored,
                        report.CSV_NAME)
        values = self.test_metrics.compute()
        if self.multi_agent:
            values = {**values, **self.test_worlds.compute()}
            self.test_worlds.reset()
        self.log_dict(values)
        fde, hit = self.test_branches.compute()
        self.test_metrics.reset()
        self.test_branches.reset()
        rows = self.test_report.gathered_rows()  # every process takes part in the gather
        self.test_report.reset()
        extra: dict[str, Any] = {}
        if self.multi_agent:
            rows = merge_rows(rows, self.test_world_report.gathered_rows())
            self.test_world_report.reset()
            extra = {"extra_columns": world_columns(), "int_columns": count_columns(), "worlds": True}
        if self.trainer.is_global_zero:
            loaders = self.trainer.test_dataloaders
            loader = loaders[0] if isinstance(loaders, (list, tuple)) else loaders
            report.write_test_results(self._results_dir(), values, counts_entry, fde, hit, rows,
                                      self.model, loader, self.test_report.num_plots, self.device,
                                      self.trainer, **extra)

    def _results_dir(self) -> Path:
        """Where ``test`` writes: ``metrics_dir``, else the logger's folder, else ``.``."""
        return Path(self.metrics_dir or (self.logger.log_dir if self.logger and self.logger.log_dir else "."))

    def predict_step(self, batch: HeteroData, batch_idx: int) -> dict[str, Any]:
        """Focal-agent forecasts in the city frame: one entry per scene of the batch; with
        ``multi_agent`` every scored agent's worlds (:func:`proin_pyg.forecasts_worlds.world_forecasts`)."""
        if self.multi_agent:
            return world_forecasts(batch, *self.predict_modes(batch))
        return focal_forecasts(batch, *self.predict_modes(batch))


_focal_scenes = focal_scenes  #: its former private name
