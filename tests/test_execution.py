"""One execution-options object (issue 27, item 2): ``Execution`` is applied after construction
(backend through ``set_backend``, checkpointed stages, the process's allocator and worker hook),
ProIn's ``init_args`` come from its signature, and configs and checkpoints written before it, which
set ``kernels`` / ``checkpoint_stages`` / ``chunk_edges`` among the network's arguments, still work."""
from __future__ import annotations

import inspect
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml

from graphs import random_scene
from proin_pyg import memory
from proin_pyg.checkpoint_files import CheckpointError
from proin_pyg.execution import (Execution, ExecutionOptionWarning, migrate_argv, migrate_config,
                                 split_network_args)
from proin_pyg.module import ProInModule
from proin_pyg.nn import InteractionConv, ProIn
from proin_pyg.nn.kernels import FusedInteractionConv, FusedLaneConv, backend_of
from proin_pyg.nn.proin import STAGES
from proin_pyg.registry import network_class

REPO = Path(__file__).resolve().parents[1]
OLD = REPO / "tests" / "fixtures" / "old_checkpoint"
OLD_CKPT = OLD / "proin_74b218b.ckpt"  #: written by the commit before the change (README there)
#: what that commit's ProIn took besides the paper's hyper-parameters, as the fixture holds them
OLD_EXECUTION = dict(kernels="reference", checkpoint_stages=["a2a", "m2a_m"], chunk_edges=1024)


def _one_warning(caught: list[warnings.WarningMessage]) -> str:
    moved = [w for w in caught if issubclass(w.category, ExecutionOptionWarning)]
    assert len(moved) == 1, [str(w.message) for w in caught]
    assert issubclass(moved[0].category, DeprecationWarning)
    message = str(moved[0].message)
    assert "\n" not in message and "execution" in message
    return message


# ---- init_args from the signature ------------------------------------------------------------
def test_init_args_are_the_signatures_parameters_as_bound() -> None:
    net = ProIn(hidden=16, dilations=(1, 2), num_heads=2, detach_scores=True)
    names = [n for n in inspect.signature(ProIn).parameters]
    assert list(net.init_args) == names
    assert not {"kernels", "checkpoint_stages", "chunk_edges"} & set(names)  # how it runs: not here
    assert net.init_args["hidden"] == 16 and net.init_args["num_heads"] == 2
    assert net.init_args["dilations"] == [1, 2]  # a plain list for the checkpoint
    assert net.init_args["detach_scores"] == "all"  # the old boolean, read as its mode
    assert net.init_args["num_modes"] == 6 and net.init_args["interaction_layer"] is None  # defaults
    rebuilt = ProIn(**net.init_args)
    assert rebuilt.init_args == net.init_args
    rebuilt.load_state_dict(net.state_dict())  # strict: the same network


# ---- applying the options ----------------------------------------------------------------------
def test_kernels_are_applied_through_set_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    import proin_pyg.execution as execution

    seen = []
    original = execution.set_backend
    monkeypatch.setattr(execution, "set_backend", lambda m, b: seen.append(b) or original(m, b))
    module = ProInModule(ProIn(hidden=16))  # a LightningModule holding the network
    Execution(kernels="fused").apply(module)
    assert seen == ["fused"] and module.model.kernels == "fused"
    convs = [m for m in module.modules() if isinstance(m, InteractionConv)]
    assert convs and all(type(m) is FusedInteractionConv and backend_of(m) == "fused" for m in convs)
    assert any(isinstance(m, FusedLaneConv) for m in module.modules())
    Execution(kernels="reference").apply(module)
    assert all(type(m) is InteractionConv for m in module.modules() if isinstance(m, InteractionConv))
    with pytest.raises(ValueError, match="kernels"):
        Execution(kernels="fast")


@pytest.mark.parametrize("kernels", ["reference", "fused"])
def test_a_stage_in_checkpoint_stages_is_checkpointed_and_only_it(kernels: str,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Every torch.utils.checkpoint call of a forward, counted: one per layer of each named stage
    (reference), one per range of chunk_edges edges (fused); none for the other stages."""
    import importlib

    calls: list[int] = []
    # the modules (the packages export functions of the same names)
    for name in ("proin_pyg.nn.interaction", "proin_pyg.nn.kernels.interaction"):
        where = importlib.import_module(name)

        def counted(fn, *args, _original=where.recompute_in_backward, **kwargs):  # noqa: ANN001, ANN202
            calls.append(1)
            return _original(fn, *args, **kwargs)
        monkeypatch.setattr(where, "recompute_in_backward", counted)
    torch.manual_seed(0)
    net = ProIn(hidden=16, a2a_layers=2).train()
    data = random_scene(6, 50)
    Execution(kernels=kernels, checkpoint_stages=["a2a"], chunk_edges=4).apply(net)
    assert [layer.recompute for layer in net.a2a.layers] == [True, True]
    others = [layer for name, blocks in net.stage_blocks().items() if name != "a2a"
              for block in blocks for layer in block.layers]
    assert others and not any(layer.recompute for layer in others)
    assert all(layer.chunk_edges == 4 for layer in net.a2a.layers)
    out = net(data)
    (out.traj.square().mean() + out.logits.square().mean()).backward()
    if kernels == "reference":
        assert len(calls) == 2  # one per layer of a2a
    else:  # several ranges of 4 edges per layer (a2a has many more edges)
        assert data["agent", "to", "agent"].edge_index.size(1) > 8 and len(calls) > 2
    calls.clear()
    Execution(kernels=kernels).apply(net)  # none named: nothing checkpointed
    net(data).traj.sum().backward()
    assert calls == [] and not any(layer.recompute for layer in net.a2a.layers)
    with pytest.raises(ValueError, match="m2a_x"):
        Execution(checkpoint_stages=["m2a_x"])


def test_the_run_options_go_to_the_data_module_and_the_allocator(monkeypatch: pytest.MonkeyPatch) -> None:
    hooks, tuned = [], []
    data = SimpleNamespace(add_worker_hook=hooks.append)
    trainer = SimpleNamespace(strategy=SimpleNamespace(root_device=torch.device("cpu")))
    monkeypatch.setattr(memory, "tune_cpu_allocator", tuned.append)
    Execution().apply_run(trainer, data)  # the defaults: trim the worker heap, leave glibc alone
    assert hooks == [memory.release_free_heap] and tuned == []
    Execution(keep_freed_memory=True, trim_worker_heap=False).apply_run(trainer, data)
    assert hooks == [memory.release_free_heap] and tuned == [torch.device("cpu")]


# ---- the old names: an explicit mapping, one warning -------------------------------------------
def test_old_network_arguments_are_read_into_the_execution_options() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        network, moved = split_network_args(ProIn, {"hidden": 16, **OLD_EXECUTION}, "old.yaml")
    assert "old.yaml" in _one_warning(caught)
    assert network == {"hidden": 16} and moved == OLD_EXECUTION
    assert split_network_args(ProIn, {"hidden": 16}) == ({"hidden": 16}, {})


def test_the_registry_accepts_the_old_names_only_through_the_mapping(tmp_path: Path) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cls, args = network_class({"class_path": "proin_pyg.nn.proin.ProIn",
                                   "init_args": {"hidden": 8, **OLD_EXECUTION}}, tmp_path / "x.ckpt")
    _one_warning(caught)
    assert cls is ProIn and args == {"hidden": 8}
    for spec in ({"class_path": "proin_pyg.nn.proin.ProIn", "init_args": {"checkpoint": True}},
                 {"class_path": "proin_pyg.baselines.ConstantVelocity", "init_args": {"kernels": "auto"}}):
        with pytest.raises(CheckpointError, match="is not an argument of"):
            network_class(spec, tmp_path / "x.ckpt")


def _old_config(tmp_path: Path) -> Path:
    """conf/demo.yaml as the commit before the change had it: kernels among the network's
    arguments, no execution section; and the old conf/lean.yaml overlay."""
    cfg = yaml.safe_load((REPO / "conf" / "demo.yaml").read_text())
    cfg.pop("execution")
    cfg["model"]["init_args"]["model"]["init_args"]["kernels"] = "reference"
    (tmp_path / "old_demo.yaml").write_text(yaml.safe_dump(cfg))
    (tmp_path / "old_lean.yaml").write_text(yaml.safe_dump(
        {"keep_freed_memory": True, "model": {"init_args": {"model": {"init_args": {
            "checkpoint_stages": list(STAGES), "chunk_edges": 2048}}}}}))
    return tmp_path


def test_old_configs_and_typed_options_are_migrated(tmp_path: Path) -> None:
    folder = _old_config(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        argv = migrate_argv(["fit", "-c", str(folder / "old_demo.yaml"), "-c", str(REPO / "conf" / "av1.yaml"),
                             "--model.model.chunk_edges=512",
                             "--model.init_args.model.init_args.hidden", "8"])
    assert len([w for w in caught if issubclass(w.category, ExecutionOptionWarning)]) == 2
    assert argv[3:] == ["-c", str(REPO / "conf" / "av1.yaml"), "--execution.chunk_edges=512",
                        "--model.init_args.model.init_args.hidden", "8"]  # the rest unchanged
    migrated = yaml.safe_load(argv[2])
    assert migrated["execution"] == {"kernels": "reference"}
    assert "kernels" not in migrated["model"]["init_args"]["model"]["init_args"]
    with pytest.warns(ExecutionOptionWarning):
        both = migrate_config({"execution": {"kernels": "fused"}, "model": {"init_args": {"model": {
            "init_args": {"kernels": "reference", "chunk_edges": 64}}}}}, "x.yaml")
    assert both["execution"] == {"kernels": "fused", "chunk_edges": 64}  # the section wins
    assert migrate_config({"model": {"init_args": {"model": {"init_args": {"hidden": 8}}}}}, "x") is None
    with pytest.warns(ExecutionOptionWarning):
        equals = migrate_argv([f"--config={folder / 'old_demo.yaml'}"])
    assert equals[0] == "--config" and yaml.safe_load(equals[1])["execution"] == {"kernels": "reference"}


def test_an_old_config_and_overlay_run_with_their_execution_options(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    from lightning.pytorch import LightningDataModule, LightningModule

    from proin_pyg.cli import ProInCLI

    monkeypatch.setattr(memory, "tune_cpu_allocator", lambda device: True)
    folder = _old_config(tmp_path)
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cli = ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True,
                       subclass_mode_data=True, run=False, auto_configure_optimizers=False,
                       args=["-c", str(folder / "old_demo.yaml"), "-c", str(folder / "old_lean.yaml"),
                             "--trainer.logger", "false", "--trainer.callbacks", "[]"])
    assert len([w for w in caught if issubclass(w.category, ExecutionOptionWarning)]) == 3
    assert cli.execution == Execution(kernels="reference", checkpoint_stages=list(STAGES), chunk_edges=2048,
                                      keep_freed_memory=True)
    net = cli.model.model
    assert net.kernels == "reference" and "kernels" not in net.init_args
    assert all(type(m) is InteractionConv and m.recompute and m.chunk_edges == 2048
               for m in net.modules() if isinstance(m, InteractionConv))


# ---- a checkpoint written before the change ------------------------------------------------------
def test_an_old_checkpoint_loads_and_forecasts_as_before() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = ProInModule.load(OLD_CKPT)
    assert str(OLD_CKPT) in _one_warning(caught)
    net = module.model
    assert net.init_args["hidden"] == 8 and not set(OLD_EXECUTION) & set(net.init_args)
    assert net.execution == Execution(**OLD_EXECUTION)  # read into the execution options
    assert net.kernels == "reference" and [m.recompute for m in net.a2a.layers] == [True]
    assert not any(m.recompute for m in net.m2a_e.layers)
    want = torch.load(OLD / "forecast_74b218b.pt", weights_only=True)  # that commit's forecast
    scene = want["scene"]
    with torch.no_grad():
        out = net(random_scene(scene["n"], scene["lanes"], seed=scene["seed"]))
    torch.testing.assert_close(out.traj, want["traj"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.prob, want["prob"], rtol=1e-5, atol=1e-6)
    # on any backend: the same forecast
    with torch.no_grad():
        torch.testing.assert_close(Execution(kernels="fused").apply(net)(
            random_scene(scene["n"], scene["lanes"], seed=scene["seed"])).traj, want["traj"],
            rtol=1e-4, atol=1e-4)
    # the module check of a resumed run accepts the old record
    ckpt = torch.load(OLD_CKPT, weights_only=True)
    ProInModule(ProIn(hidden=8, zero_init_residual=True, detach_scores="offsets")).on_load_checkpoint(ckpt)


@pytest.mark.slow
def test_an_old_checkpoint_resumes_training_from_the_command_line(generated_root: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from proin_pyg.cli import main

    monkeypatch.chdir(tmp_path)
    main(["fit", "-c", str(REPO / "conf" / "demo.yaml"), "--data.init_args.root", str(generated_root),
          "--data.init_args.num_scenes", "40", "--data.init_args.seed", "3",
          "--data.init_args.num_workers", "0",
          "--trainer.enable_progress_bar", "false", "--ckpt_path", str(OLD_CKPT),
          "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "1",
          "--trainer.limit_val_batches", "1",
          "--no_test_after_fit"])
    old = torch.load(OLD_CKPT, weights_only=True)
    new = torch.load(tmp_path / "runs" / "demo" / "checkpoints" / "last.ckpt", weights_only=True)
    assert new["epoch"] == old["epoch"] + 1 and new["global_step"] > old["global_step"]
    assert new["state_dict"].keys() == old["state_dict"].keys()
    kept = {k: v for k, v in old["proin_network"]["init_args"].items() if k not in OLD_EXECUTION}
    added = {k: v for k, v in new["proin_network"]["init_args"].items() if k not in kept}
    assert {k: new["proin_network"]["init_args"][k] for k in kept} == kept
    # arguments added since that commit (the joint decoder's) at their defaults
    defaults = {k: p.default for k, p in inspect.signature(ProIn.__init__).parameters.items()}
    assert added == {k: defaults[k] for k in added} and set(added) <= {"joint_worlds", "world_layers"}
    changed = [k for k in old["state_dict"] if not torch.equal(old["state_dict"][k], new["state_dict"][k])]
    assert changed  # it trained on from the old weights


def test_a_config_naming_a_proin_outside_the_package_imports_nothing(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A config's network class path is read only to find the former execution arguments: a module
    outside proin_pyg is never imported for it (importing runs its code), and nothing is moved."""
    (tmp_path / "foreign_net_module.py").write_text("raise RuntimeError('imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    config = {"model": {"init_args": {"model": {"class_path": "foreign_net_module.ProIn",
                                                "init_args": {"kernels": "reference"}}}}}
    assert migrate_config(config, "x.yaml") is None
    assert "foreign_net_module" not in sys.modules
