"""Lightning data module over the Argoverse datasets (LightningCLI-friendly: simple init types).

Example YAML (``data:`` section of a LightningCLI config)::

    data:
      class_path: proin_pyg.data.ScenarioDataModule
      init_args:
        dataset_class: Argoverse1Dataset
        root: data/argoverse1
        batch_size: 32
        num_workers: 4
        flip_p: 0.3
        mask_p: 0.3
"""
from __future__ import annotations

import importlib
import inspect
import os
import random
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

import lightning as L
import torch
from torch.utils.data import DataLoader, Sampler
from torch_geometric.transforms import BaseTransform, Compose

from proin_pyg.timing import phase

from .collate import collate_scenes
from .datasets import Argoverse1Dataset, Argoverse2Dataset, ScenarioDataset
from .processing import SKIPPED_FILE, capped_workers
from .sampler import BudgetBatchSampler
from .scene_builder import SceneLimits
from .transforms import AddModeNodes, InteractionGraph, RandomFlip, RandomHistoryMask


def run_seed() -> int:
    """The seed of ``seed_everything`` (``PL_GLOBAL_SEED``; 0 when none was set)."""
    return int(os.environ.get("PL_GLOBAL_SEED", "0"))


class EpochRandomSampler(Sampler[int]):
    """A shuffling sampler whose order depends only on the run's seed and the epoch.

    The order is drawn from a generator of its own seeded with ``PL_GLOBAL_SEED + epoch``, so no
    other consumer of the global RNG changes it. The epoch is ``epoch_fn()`` when given (read from
    the trainer: right also for the first epoch of a resumed run, whose iterator, and with workers
    its indices, Lightning creates before it calls ``set_epoch``), else the last ``set_epoch`` value.
    """

    def __init__(self, num_samples: int, epoch_fn: Callable[[], int] | None = None) -> None:
        self.num_samples = num_samples
        self.epoch = 0
        self.epoch_fn = epoch_fn

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[int]:
        epoch = self.epoch if self.epoch_fn is None else self.epoch_fn()
        generator = torch.Generator().manual_seed(run_seed() + epoch)
        yield from torch.randperm(self.num_samples, generator=generator).tolist()


class EpochWorkerInit:
    """``worker_init_fn`` of the loaders: seeds torch, numpy and ``random`` in each worker from
    (run seed, epoch, global rank, worker id).

    It replaces both PyTorch's seeding (a base seed drawn from the loader's generator, which a
    resumed run restarts) and Lightning's (which keeps that base seed), so the augmentation of an
    epoch is the same in a resumed run as in an uninterrupted one. ``state_fn`` gives
    (epoch, global rank) when the workers start: read in the worker (fork) or when the loader
    pickles this object for a spawned worker. With ``persistent_workers`` the workers keep their
    first epoch's seeding for the whole run, so that guarantee then holds only without resuming.

    ``hooks`` (picklable callables without arguments) run first in each worker: the command line
    hands in :func:`proin_pyg.memory.release_free_heap`, which drops the free heap a forked worker
    inherits, so each worker holds what it uses rather than a copy of the trainer's freed
    activations (:meth:`ScenarioDataModule.add_worker_hook`).
    """

    def __init__(self, state_fn: Callable[[], tuple[int, int]],
                 hooks: Sequence[Callable[[], object]] = ()) -> None:
        self.state_fn = state_fn
        self.hooks = tuple(hooks)
        self.state: tuple[int, int, int] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"state_fn": None, "hooks": self.hooks, "state": (run_seed(), *self.state_fn())}

    def __call__(self, worker_id: int) -> None:
        for hook in self.hooks:
            hook()
        seed, epoch, rank = self.state or (run_seed(), *self.state_fn())
        seeds = np.random.SeedSequence([seed, epoch, rank, worker_id]).generate_state(3, dtype=np.uint64)
        torch.manual_seed(int(seeds[0]))
        random.seed(int(seeds[1]))
        np.random.seed(int(seeds[2] % (1 << 32)))


_DATASETS: dict[str, type[ScenarioDataset]] = {
    "Argoverse1Dataset": Argoverse1Dataset, "argoverse1": Argoverse1Dataset, "av1": Argoverse1Dataset,
    "Argoverse2Dataset": Argoverse2Dataset, "argoverse2": Argoverse2Dataset, "av2": Argoverse2Dataset,
}


def resolve_dataset_class(name: str) -> type[ScenarioDataset]:
    """``Argoverse1Dataset`` / ``av1`` / ``argoverse1`` (likewise AV2) or a dotted ``module.Class``."""
    if name in _DATASETS:
        return _DATASETS[name]
    module, _, attr = name.rpartition(".")
    if not module:
        raise ValueError(f"unknown dataset class {name!r}; use one of {sorted(_DATASETS)} "
                         "or a dotted path module.Class")
    cls = getattr(importlib.import_module(module), attr)
    if not (isinstance(cls, type) and issubclass(cls, ScenarioDataset)):
        raise TypeError(f"{name} is not a ScenarioDataset subclass")
    return cls


#: the dataset arguments the data module sets itself (``dataset_kwargs`` cannot)
MODULE_DATASET_ARGS = ("root", "split", "transform", "dilations", "crop", "num_workers", "subset",
                       "strict", "processed_root", "max_agents", "max_lane_nodes", "max_relation_edges")


def _extra_kwargs(cls: type[ScenarioDataset], dataset_kwargs: dict[str, Any] | None,
                  map_dir: str | None) -> dict[str, Any]:
    """``dataset_kwargs`` checked against ``cls``'s signature, with the ``map_dir`` shorthand in it
    (when ``cls`` takes ``map_dir``; the data module then passes ``map_dir=None``, the class's
    default, when none is set, as it always did for AV1).

    Raises:
        ValueError: a key the data module sets itself, one ``cls`` does not take, or ``map_dir``
            given both ways with different values.
    """
    extra = dict(dataset_kwargs or {})
    params = inspect.signature(cls).parameters
    if "map_dir" in params:
        if map_dir is not None and extra.get("map_dir", map_dir) != map_dir:
            raise ValueError(f"map_dir={map_dir!r} and dataset_kwargs.map_dir="
                             f"{extra['map_dir']!r} disagree: set it once")
        extra.setdefault("map_dir", map_dir)
    takes_any = any(p.kind is p.VAR_KEYWORD for p in params.values())
    for key in extra:
        if key in MODULE_DATASET_ARGS:
            raise ValueError(f"dataset_kwargs.{key}: the data module sets {key} itself; use its "
                             f"own argument (data.init_args.{key})")
        if key not in params and not takes_any:
            raise ValueError(f"dataset_kwargs.{key}: {cls.__name__} takes no argument {key!r} "
                             f"(it takes {', '.join(n for n in params if n not in MODULE_DATASET_ARGS)})")
    return extra


_STAGE_SPLITS: dict[str | None, tuple[str, ...]] = {
    "fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("predict",)}


def _nonempty(dataset: ScenarioDataset, stage: str) -> ScenarioDataset:
    """``dataset``, or ``ValueError`` saying why a stage has nothing to work on."""
    if len(dataset) == 0:
        raise ValueError(f"{dataset.raw_dir}: no scene to {stage} on: every one of its "
                         f"{len(dataset.raw_file_names)} inputs was skipped as bad (reasons in "
                         f"{os.path.join(dataset.processed_dir, SKIPPED_FILE)})")
    return dataset


class ScenarioDataModule(L.LightningDataModule):
    """Train / val / test / predict loaders of one Argoverse dataset.

    Every split gets :class:`InteractionGraph` (interaction edges) and :class:`AddModeNodes`
    (``num_modes`` mode nodes per agent, which ProIn checks against its own K; 0 leaves them out,
    and ProIn works without them); the train split first gets :class:`RandomFlip` (p = ``flip_p``) and :class:`RandomHistoryMask`
    (p = ``mask_p``, first ``mask_fraction`` of the history), in that order.

    Args:
        dataset_class: ``Argoverse1Dataset`` / ``Argoverse2Dataset`` (aliases ``av1``, ``av2``) or a
            dotted path to a :class:`ScenarioDataset` subclass.
        root: dataset root (official layout).
        map_dir: shorthand for ``dataset_kwargs: {map_dir: ...}`` (AV1's map folder, default
            ``root/map_files``), passed only to a dataset class that takes ``map_dir`` (ignored for
            AV2, as before).
        dataset_kwargs: further keyword arguments of the dataset class, passed through unchanged
            (those of a new dataset, e.g. its map folder); the ones this module sets itself
            (root, split, transform, dilations, crop, ...) are refused here.
        batch_size: scenes per batch (all loaders).
        num_workers: DataLoader worker processes, at most the CPUs this process may use (the
            value is a cap: a config's 4 runs 2 on a 2-core machine).
        train_split / val_split / test_split / predict_split: split folder names; None disables
            that loader (predict defaults to the test split).
        train_subset / val_subset / test_subset / predict_subset: use only the first n scenes.
        dilations: lane ``pre_d`` / ``suc_d`` hops (None: the dataset's default).
        crop: half side (m) of the scene crop box.
        process_workers: processes used when a split is processed the first time (at most the
            usable CPUs, as ``num_workers``).
        strict: fail on the first bad input instead of skipping it.
        delta / horizon / a2a_radius / a2l_radius / a2a_self_loops: :class:`InteractionGraph`
            arguments (``a2a_self_loops``: keep each agent's own pair among the A2A edges).
        num_modes: :class:`AddModeNodes` K (0: no mode nodes).
        flip_p / mask_p / mask_fraction: train-only augmentation (ProIn: 0.3 / 0.3 / 0.3).
        pin_memory: page-locked batches (None: on when the trainer runs on CUDA, off elsewhere).
        persistent_workers: keep the loader workers between epochs (only with workers).
        processed_root: folder for processed files (default ``root/processed``), e.g. when the
            data root is read-only.
        max_agents / max_lane_nodes / max_relation_edges: size caps of one scene
            (:class:`~proin_pyg.data.scene.SceneLimits`); a scene beyond one is a counted skip.
        max_nodes / max_edges: token budget of one train / val batch
            (:class:`~proin_pyg.data.sampler.BudgetBatchSampler`; None: fixed ``batch_size``).
            Batches then hold at most ``batch_size`` scenes and at most ``max_nodes`` nodes
            (lane nodes + agents × (1 + ``num_modes``)) and ``max_edges`` edges (the stored lane
            edges + agents², the bound of the agent -> agent edges); a scene above the budget is
            a batch of its own. One device only. Test and predict keep ``batch_size``.

    Only the splits a stage uses are processed (fit: train + val; validate: val; test: test;
    predict: the predict split), so a leaderboard-only root holding just the test split serves
    ``predict``. A split left with no scene (every input skipped) is an error saying so.

    The network's data-dependent arguments come from here (:meth:`network_args`; the CLI links
    them, :class:`~proin_pyg.module.ProInModule` checks them), so a config sets each once.
    """

    def __init__(self, dataset_class: str = "Argoverse1Dataset", root: str = "data/argoverse1",
                 map_dir: str | None = None, batch_size: int = 32, num_workers: int = 0,
                 train_split: str | None = "train", val_split: str | None = "val",
                 test_split: str | None = "test", predict_split: str | None = None,
                 train_subset: int | None = None, val_subset: int | None = None,
                 test_subset: int | None = None, predict_subset: int | None = None,
                 dilations: list[int] | None = None, crop: float = 100.0, process_workers: int = 0,
                 strict: bool = False, delta: float = 6.0, horizon: int = 25,
                 a2a_radius: float = 100.0, a2l_radius: float = 7.0, num_modes: int = 6,
                 flip_p: float = 0.3, mask_p: float = 0.3, mask_fraction: float = 0.3,
                 pin_memory: bool | None = None, persistent_workers: bool = False,
                 processed_root: str | None = None, a2a_self_loops: bool = False,
                 max_agents: int = SceneLimits.max_agents,
                 max_lane_nodes: int = SceneLimits.max_lane_nodes,
                 max_relation_edges: int = SceneLimits.max_relation_edges,
                 max_nodes: int | None = None, max_edges: int | None = None,
                 dataset_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.dataset_cls = resolve_dataset_class(dataset_class)
        self.extra_dataset_kwargs = _extra_kwargs(self.dataset_cls, dataset_kwargs, map_dir)
        self.datasets: dict[str, ScenarioDataset] = {}
        #: called first in each loader worker (:class:`EpochWorkerInit`); see :meth:`add_worker_hook`
        self.worker_hooks: list[Callable[[], object]] = []

    def add_worker_hook(self, hook: Callable[[], object]) -> None:
        """Run ``hook()`` first in every loader worker this module starts (once per hook).

        The data module knows nothing of how the run executes: whatever configures execution
        hands its hooks in (the command line: :func:`proin_pyg.memory.release_free_heap`). A
        spawned worker gets the hook pickled: a module-level function.
        """
        if hook not in self.worker_hooks:
            self.worker_hooks.append(hook)

    def network_args(self) -> dict[str, Any]:
        """The network arguments the scenes of this module fix: history and future lengths, lane
        attribute columns, agent type vocabulary, LaneConv dilations and the number of modes
        (the names of :class:`~proin_pyg.nn.ProIn`'s arguments)."""
        hp, cls = self.hparams, self.dataset_cls
        args: dict[str, Any] = dict(
            hist_steps=cls.num_hist, future_steps=cls.num_future,
            lane_attr_dim=len(cls.lane_feature_names), num_agent_types=cls.num_agent_types,
            dilations=[int(d) for d in (hp.dilations or cls.default_dilations)])
        if "num_modes" in hp:
            args["num_modes"] = int(hp.num_modes)
        return args

    # ---- transforms ----------------------------------------------------------------------------

    def interaction_transforms(self) -> list[BaseTransform]:
        """:class:`InteractionGraph`, then :class:`AddModeNodes` when ``num_modes`` > 0."""
        hp = self.hparams
        steps: list[BaseTransform] = [InteractionGraph(delta=hp.delta, horizon=hp.horizon,
                                                       a2a_radius=hp.a2a_radius,
                                                       a2l_radius=hp.a2l_radius,
                                                       a2a_self_loops=hp.a2a_self_loops)]
        if hp.num_modes > 0:
            steps.append(AddModeNodes(hp.num_modes))
        return steps

    def interaction_transform(self) -> BaseTransform:
        return Compose(self.interaction_transforms())

    def train_transform(self) -> BaseTransform:
        hp = self.hparams
        return Compose([RandomFlip(hp.flip_p, self.dataset_cls.lane_feature_names),
                        RandomHistoryMask(hp.mask_p, hp.mask_fraction),
                        *self.interaction_transforms()])

    # ---- datasets ------------------------------------------------------------------------------

    def _split(self, stage: str) -> tuple[str | None, int | None]:
        hp = self.hparams
        if stage == "predict":
            return (hp.predict_split or hp.test_split), hp.predict_subset
        return hp[f"{stage}_split"], hp[f"{stage}_subset"]

    def dataset(self, stage: str) -> ScenarioDataset:
        """The dataset of ``stage`` (train / val / test / predict), built (processed) on first use."""
        if stage not in self.datasets:
            split, subset = self._split(stage)
            if split is None:
                raise ValueError(f"no split configured for {stage}")
            transform = self.train_transform() if stage == "train" else self.interaction_transform()
            with phase(self.trainer, "processing"):
                dataset = self.dataset_cls(**self._dataset_kwargs(split, subset, transform))
            self.datasets[stage] = _nonempty(dataset, stage)
        return self.datasets[stage]

    def _dataset_kwargs(self, split: str, subset: int | None, transform: BaseTransform
                        ) -> dict[str, Any]:
        hp = self.hparams
        kwargs: dict[str, Any] = dict(root=hp.root, split=split, transform=transform,
                                      dilations=hp.dilations, crop=hp.crop,
                                      num_workers=capped_workers(hp.process_workers), subset=subset,
                                      strict=hp.strict, processed_root=hp.processed_root)
        for key in ("max_agents", "max_lane_nodes", "max_relation_edges"):
            if key in hp:
                kwargs[key] = hp[key]
        return {**kwargs, **self.extra_dataset_kwargs}

    def _running_stage(self) -> str | None:
        """The trainer's stage (fit / validate / test / predict), None outside a trainer."""
        trainer = getattr(self, "trainer", None)
        fn = getattr(getattr(trainer, "state", None), "fn", None)
        return None if fn is None else str(getattr(fn, "value", fn))

    def prepare_data(self) -> None:
        """Process the splits of the running stage once (Lightning calls this on one process only);
        outside a trainer every configured split."""
        stage = self._running_stage()
        names = _STAGE_SPLITS.get(stage, ("train", "val", "test", "predict"))
        done = set()
        for name in names:
            split, subset = self._split(name)
            if split is not None and (split, subset) not in done:
                done.add((split, subset))
                with phase(self.trainer, "processing"):
                    self.dataset_cls(**self._dataset_kwargs(split, subset, None))

    def setup(self, stage: str | None = None) -> None:
        for name in _STAGE_SPLITS.get(stage, ("train", "val", "test")):
            if self._split(name)[0] is not None:
                self.dataset(name)

    # ---- loaders -------------------------------------------------------------------------------

    def _loader(self, stage: str, shuffle: bool) -> DataLoader:
        hp = self.hparams
        dataset = self.dataset(stage)
        workers = capped_workers(hp.num_workers)
        order = EpochRandomSampler(len(dataset), self._epoch) if shuffle else None
        batching: dict[str, Any] = dict(batch_size=hp.batch_size, sampler=order)
        if stage in ("train", "val") and (hp.get("max_nodes") or hp.get("max_edges")):
            batching = dict(batch_sampler=self.budget_sampler(dataset, order))
        # the loader's own generator keeps its base-seed draw off the global RNG; the workers are
        # seeded by EpochWorkerInit, the order by EpochRandomSampler (both from seed and epoch)
        return DataLoader(dataset, collate_fn=collate_scenes, **batching,
                          generator=torch.Generator().manual_seed(0),
                          num_workers=workers, pin_memory=self._pin_memory(),
                          persistent_workers=hp.persistent_workers and workers > 0,
                          worker_init_fn=self.worker_init() if workers > 0 else None)

    def worker_init(self) -> EpochWorkerInit:
        """The loaders' ``worker_init_fn``: seeding by (seed, epoch, rank, worker), then the
        :attr:`worker_hooks`."""
        return EpochWorkerInit(self._epoch_and_rank, self.worker_hooks)

    def budget_sampler(self, dataset: ScenarioDataset, order: Sampler[int] | None
                       ) -> BudgetBatchSampler:
        """The :class:`BudgetBatchSampler` of ``max_nodes`` / ``max_edges`` over ``dataset``
        (costs from its processed records: see the class docstring)."""
        hp = self.hparams
        trainer = getattr(self, "trainer", None)
        if trainer is not None and trainer.world_size > 1:
            raise ValueError("data.init_args.max_nodes / max_edges batch by a token budget on one "
                             f"device only; this run has {trainer.world_size}: unset them")
        sizes = dataset.sizes()
        agents, lanes, edges = sizes[:, 0], sizes[:, 1], sizes[:, 2]
        return BudgetBatchSampler(range(len(dataset)) if order is None else order,
                                  nodes=lanes + agents * (1 + max(hp.num_modes, 0)),
                                  edges=edges + agents * agents, max_nodes=hp.get("max_nodes"),
                                  max_edges=hp.get("max_edges"), max_scenes=hp.batch_size)

    def _pin_memory(self) -> bool:
        """``pin_memory`` as configured, else whether the trainer's device is a CUDA GPU."""
        if self.hparams.pin_memory is not None:
            return bool(self.hparams.pin_memory)
        trainer = getattr(self, "trainer", None)
        return trainer is not None and trainer.strategy.root_device.type == "cuda"

    def _epoch(self) -> int:
        """The epoch the next training iterator serves (0 outside a trainer).

        Lightning's own ``set_epoch`` value: the count of epochs whose batches were all processed.
        Unlike ``current_epoch`` it is already right when a run resumed from a checkpoint written
        at an epoch's end creates its first iterator.
        """
        if self.trainer is None:
            return 0
        return int(self.trainer.fit_loop.epoch_progress.current.processed)

    def _epoch_and_rank(self) -> tuple[int, int]:
        return self._epoch(), int(self.trainer.global_rank) if self.trainer is not None else 0

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("predict", shuffle=False)
