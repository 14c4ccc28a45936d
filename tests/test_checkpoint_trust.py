"""Issue 23 items 1, 2 and 13: a checkpoint builds only registered networks from plain arguments,
its hyper-parameters never beat the command line or choose output folders, and a checkpoint is
usable with the dataset's config alone (its network's shape comes from the checkpoint)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from proin_pyg.checkpoint_files import CheckpointError
from proin_pyg.execution import Execution
from proin_pyg.cli import main
from proin_pyg.module import ProInModule

from conftest import DEMO_ARGS, REPO

DEMO = str(REPO / "conf" / "demo.yaml")


def edited(good: Path, tmp_path: Path, name: str, edit) -> Path:
    """A copy of the project checkpoint ``good`` whose dict ``edit`` changed."""
    ckpt = torch.load(good, weights_only=True)
    edit(ckpt)
    path = tmp_path / name
    torch.save(ckpt, path)
    return path


def one_line(err: pytest.ExceptionInfo, path: Path) -> str:
    message = str(err.value)
    assert "\n" not in message and len(message) < 600, message
    assert str(path) in message
    return message


# ---- item 1: the network entry ------------------------------------------------------------------


@pytest.fixture
def target(tmp_path: Path) -> Path:
    """A file a hostile checkpoint tries to overwrite."""
    path = tmp_path / "victim.txt"
    path.write_text("the user's data")
    return path


def network_entry(class_path: str, **init_args):
    def edit(ckpt):
        ckpt["proin_network"] = {"class_path": class_path, "init_args": init_args}
    return edit


def test_a_function_as_network_class_is_refused_before_it_runs(cli_ckpt: Path, tmp_path: Path,
                                                               target: Path, generated_root: Path) -> None:
    path = edited(cli_ckpt, tmp_path, "writer.ckpt", network_entry(
        "proin_pyg.files.atomic_write_text", path=str(target), text="pwned"))
    with pytest.raises(CheckpointError, match="refused") as err:
        ProInModule.load(path)
    assert "proin_network" in one_line(err, path) and "atomic_write_text" in str(err.value)
    csv = next((generated_root / "val" / "data").glob("*.csv"))
    with pytest.raises(CheckpointError, match="refused"):
        main(["forecast", "--ckpt", str(path), "--scenario", str(csv),
              "--map-dir", str(generated_root / "map_files")])
    with pytest.raises(CheckpointError, match="refused"):
        main(["plot", "--ckpt", str(path), "--root", str(generated_root), "--out", str(tmp_path / "plots")])
    assert target.read_text() == "the user's data"


def test_a_subcommand_as_network_class_is_refused(cli_ckpt: Path, tmp_path: Path, target: Path) -> None:
    path = edited(cli_ckpt, tmp_path, "cli.ckpt", network_entry(
        "proin_pyg.cli.main", argv=["synth", "--root", str(tmp_path / "synth")]))
    with pytest.raises(CheckpointError, match="refused") as err:
        ProInModule.load(path)
    assert "proin_pyg.cli.main" in one_line(err, path)
    assert not (tmp_path / "synth").exists()


@pytest.mark.parametrize("layer", ["proin_pyg.files.atomic_write_text", "os.system", "torch.nn.Linear"])
def test_an_interaction_layer_that_is_not_registered_is_refused(cli_ckpt: Path, tmp_path: Path,
                                                                layer: str) -> None:
    """``interaction_layer`` is a class path the network imports and calls: from a checkpoint only a
    registered layer (InteractionConv, or one registered with register_interaction_layer)."""
    def edit(ckpt):
        ckpt["proin_network"]["init_args"]["interaction_layer"] = layer
    path = edited(cli_ckpt, tmp_path, "layer.ckpt", edit)
    with pytest.raises(CheckpointError, match="not a registered layer") as err:
        ProInModule.load(path)
    assert "interaction_layer" in one_line(err, path)


def test_a_registered_interaction_layer_loads(cli_ckpt: Path, tmp_path: Path) -> None:
    def edit_default(ckpt):
        ckpt["proin_network"]["init_args"]["interaction_layer"] = "proin_pyg.nn.interaction.InteractionConv"
    module = ProInModule.load(edited(cli_ckpt, tmp_path, "default.ckpt", edit_default))
    assert type(module.model.m2a_e.layers[0]).__name__.endswith("InteractionConv")


def test_a_config_class_path_that_is_not_a_module_is_not_called() -> None:
    from proin_pyg.nn.interaction import layer_factory

    with pytest.raises(ValueError, match="not a torch.nn.Module class"):
        layer_factory("proin_pyg.files.atomic_write_text")


@pytest.mark.parametrize("class_path", ["proin_pyg.nn.LaneConv", "torch.nn.Linear", "proin_pyg.nn.proin.nn.Linear",
                                        "os.system"])
def test_modules_that_are_not_registered_networks_are_refused(cli_ckpt: Path, tmp_path: Path,
                                                              class_path: str) -> None:
    path = edited(cli_ckpt, tmp_path, "other.ckpt", network_entry(class_path, in_features=1, out_features=1))
    with pytest.raises(CheckpointError, match="not a registered network class") as err:
        ProInModule.load(path)
    one_line(err, path)


@pytest.mark.parametrize("arg, value, problem", [
    ("unknown_arg", 1, "not an argument of ProIn"),
    ("checkpoint", True, "not an argument of ProIn"),  # an execution-like name outside the mapping
    ("kernels", {"class_path": "proin_pyg.cli.main"}, "names a class"),  # mapped, still checked
    ("hidden", {"class_path": "proin_pyg.files.atomic_write_text", "init_args": {}}, "names a class"),
    ("dilations", [1, {"_class_path": "proin_pyg.cli.main"}], "names a class"),
    ("hidden", torch.tensor(16), "not a plain value"),
])
def test_network_arguments_must_be_plain_and_known(cli_ckpt: Path, tmp_path: Path, arg: str, value,
                                                    problem: str) -> None:
    def edit(ckpt):
        ckpt["proin_network"]["init_args"][arg] = value
    path = edited(cli_ckpt, tmp_path, "args.ckpt", edit)
    with pytest.raises(CheckpointError, match=problem) as err:
        ProInModule.load(path)
    assert f"proin_network.init_args.{arg}" in one_line(err, path)


def test_weights_that_do_not_fit_give_one_line(cli_ckpt: Path, tmp_path: Path) -> None:
    def edit(ckpt):
        ckpt["proin_network"]["init_args"]["hidden"] = 8
    path = edited(cli_ckpt, tmp_path, "hidden8.ckpt", edit)
    with pytest.raises(CheckpointError, match="weights do not fit") as err:
        ProInModule.load(path)
    one_line(err, path)


# ---- item 2: the hyper-parameters ---------------------------------------------------------------


@pytest.mark.parametrize("key, value", [
    ("_class_path", "proin_pyg.files.atomic_write_text"),
    ("_instantiator", "proin_pyg.cli.main"),
    ("lr_schedule", {"class_path": "proin_pyg.cli.main"}),
])
def test_hyper_parameters_naming_other_classes_are_refused(cli_ckpt: Path, tmp_path: Path, target: Path,
                                                          generated_root: Path, key: str, value) -> None:
    def edit(ckpt):
        ckpt["hyper_parameters"][key] = value
    path = edited(cli_ckpt, tmp_path, "hparams.ckpt", edit)
    with pytest.raises(CheckpointError, match="refused") as err:
        ProInModule.load(path)
    assert f"hyper_parameters.{key}" in one_line(err, path)
    with pytest.raises(CheckpointError, match="refused"):
        ProInModule.load_from_checkpoint(path)
    with pytest.raises(CheckpointError, match="refused"):
        main(["test", "-c", DEMO, "--data.init_args.root", str(generated_root), *DEMO_ARGS,
              "--ckpt_path", str(path), "--trainer.logger", "false"])
    assert target.read_text() == "the user's data"


def test_load_takes_no_path_from_the_checkpoint(cli_ckpt: Path, tmp_path: Path) -> None:
    def edit(ckpt):
        ckpt["hyper_parameters"]["metrics_dir"] = str(tmp_path / "elsewhere")
    path = edited(cli_ckpt, tmp_path, "paths.ckpt", edit)
    assert ProInModule.load(path).metrics_dir is None


def test_every_checkpoint_the_demo_writes_loads(cli_ckpt: Path) -> None:
    files = sorted(cli_ckpt.parent.glob("*.ckpt"))
    assert len(files) == 2
    for path in files:
        module = ProInModule.load(path)
        assert type(module.model).__name__ == "ProIn" and not module.training
        ProInModule.load_from_checkpoint(path, model=module.model)


# ---- item 2 / 13: --ckpt_path against the config and the command line ---------------------------

#: DEMO_ARGS without the network's hidden size (a new user types only the data's options)
DATA_ARGS = [a for i, a in enumerate(DEMO_ARGS) if a != "--model.init_args.model.init_args.hidden"
             and (i == 0 or DEMO_ARGS[i - 1] != "--model.init_args.model.init_args.hidden")]


@pytest.fixture
def caught(monkeypatch: pytest.MonkeyPatch) -> dict:
    """Trainer.fit/test/predict record the model and ckpt_path they are given instead of running."""
    import functools

    import lightning.pytorch as pl

    seen: dict = {}
    for name in ("fit", "test", "predict"):
        def spy(self, model=None, *args, _name=name, **kwargs):
            seen.update(fn=_name, model=model, ckpt_path=kwargs.get("ckpt_path"))
            return []
        # the CLI takes each subcommand's options from the method's signature: keep it
        monkeypatch.setattr(pl.Trainer, name, functools.wraps(getattr(pl.Trainer, name))(spy))
    return seen


def run(subcommand: str, generated_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, *args: str) -> None:
    monkeypatch.chdir(tmp_path)
    main([subcommand, "-c", DEMO, "--data.init_args.root", str(generated_root), *DATA_ARGS,
          "--trainer.logger", "false", *args])


@pytest.mark.slow
def test_typed_and_config_options_beat_the_checkpoint_and_paths_never_come_from_it(
        cli_ckpt: Path, tmp_path: Path, generated_root: Path, monkeypatch: pytest.MonkeyPatch, caught: dict) -> None:
    elsewhere = tmp_path / "elsewhere"

    def edit(ckpt):
        ckpt["hyper_parameters"].update(miss_threshold=0.5, metrics_dir=str(elsewhere), lr_schedule=[[0, 0.5]],
                                        stage2_start_epoch=99, test_plots=7)
    path = edited(cli_ckpt, tmp_path, "opinionated.ckpt", edit)
    run("test", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(path),
        "--model.init_args.miss_threshold", "100")
    module = caught["model"]
    assert module.hparams.miss_threshold == 100 and module.test_report.miss_threshold == 100
    assert module.metrics_dir is None  # the config's default: the logger's folder
    # conf/demo.yaml's own values, not the checkpoint's
    assert module.lr_schedule == [[0, 0.003], [6, 0.0003]] and module.stage2_start_epoch == 3
    assert module.hparams.test_plots == 3
    run("fit", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(path),
        "--model.init_args.lr_schedule", "[[0, 0.01]]", "--no_test_after_fit")
    assert caught["fn"] == "fit" and caught["model"].lr_schedule == [[0, 0.01]]
    assert caught["ckpt_path"] == str(path)
    assert not elsewhere.exists()


@pytest.mark.slow
def test_the_network_shape_comes_from_the_checkpoint_with_a_notice(
        cli_ckpt: Path, tmp_path: Path, generated_root: Path, monkeypatch: pytest.MonkeyPatch, caught: dict,
        capsys: pytest.CaptureFixture[str]) -> None:
    # cli_ckpt was trained with --model...hidden 16; conf/demo.yaml says 48
    run("test", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(cli_ckpt))
    net = caught["model"].model
    assert net.init_args["hidden"] == 16
    saved = torch.load(cli_ckpt, weights_only=True)["state_dict"]
    assert {k: v.shape for k, v in caught["model"].state_dict().items() if k in saved} == \
        {k: v.shape for k, v in saved.items()}
    notes = [line for line in capsys.readouterr().err.splitlines() if "hidden" in line]
    assert len(notes) == 1 and "48" in notes[0] and "16" in notes[0]
    # a runtime choice of the config is kept (same weights, another implementation)
    run("test", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(cli_ckpt),
        "--execution.kernels", "reference")
    assert caught["model"].model.kernels == "reference"


@pytest.mark.slow
@pytest.mark.parametrize("option", ["--model.init_args.model.init_args.hidden", "--model.model.hidden"])
def test_a_typed_network_shape_that_differs_from_the_checkpoint_is_refused(
        cli_ckpt: Path, tmp_path: Path, generated_root: Path, monkeypatch: pytest.MonkeyPatch, caught: dict,
        capsys: pytest.CaptureFixture[str], option: str) -> None:
    with pytest.raises(SystemExit):
        run("fit", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(cli_ckpt), option, "32")
    err = capsys.readouterr().err
    line = next(line for line in err.splitlines() if "hidden" in line)
    assert "32" in line and "16" in line and str(cli_ckpt) in line
    assert "size mismatch" not in err and "fn" not in caught
    run("fit", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(cli_ckpt), option, "16")  # same: fine
    assert caught["model"].model.init_args["hidden"] == 16


def test_ckpt_path_last_without_a_last_checkpoint_is_an_error(
        tmp_path: Path, generated_root: Path, monkeypatch: pytest.MonkeyPatch, caught: dict,
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        run("test", generated_root, tmp_path, monkeypatch, "--ckpt_path", "last")
    assert "no last.ckpt under runs/demo" in capsys.readouterr().err and "fn" not in caught
    with pytest.raises(SystemExit):
        run("test", generated_root, tmp_path, monkeypatch, "--ckpt_path", str(tmp_path / "nope.ckpt"))
    assert "nope.ckpt: no such checkpoint file" in capsys.readouterr().err and "fn" not in caught


@pytest.mark.slow
def test_ckpt_path_last_is_the_newest_last_checkpoint_of_the_run(
        cli_ckpt: Path, tmp_path: Path, generated_root: Path, monkeypatch: pytest.MonkeyPatch, caught: dict) -> None:
    import os
    import shutil

    older = tmp_path / "runs" / "demo" / "logs" / "version_0" / "checkpoints" / "last.ckpt"
    newer = tmp_path / "runs" / "demo" / "checkpoints" / "last-v1.ckpt"
    for i, p in enumerate((older, newer)):
        p.parent.mkdir(parents=True)
        shutil.copy(cli_ckpt, p)
        os.utime(p, (1e9 + i, 1e9 + i))
    run("test", generated_root, tmp_path, monkeypatch, "--ckpt_path", "last")
    assert caught["ckpt_path"] == str(Path("runs/demo/checkpoints/last-v1.ckpt"))
    assert caught["model"].model.init_args["hidden"] == 16


@pytest.mark.slow
def test_a_checkpoint_tests_with_the_dataset_config_alone(cli_ckpt: Path, tmp_path: Path, generated_root: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Item 13: trained with --model...hidden 16, tested with conf/demo.yaml (hidden 48) untouched."""
    import json

    monkeypatch.chdir(tmp_path)
    main(["test", "-c", DEMO, "--data.init_args.root", str(generated_root), *DATA_ARGS, "--ckpt_path", str(cli_ckpt)])
    metrics = json.loads(next(tmp_path.glob("runs/demo/logs/version_*/test_metrics.json")).read_text())
    assert metrics["test_minFDE_6"] is not None


def test_resuming_a_network_of_another_size_is_one_line_saying_what_to_do() -> None:
    """Item 11: through the Trainer API (the CLI refuses or replaces the value before)."""
    from proin_pyg.nn import ProIn

    trained = ProInModule(ProIn(hidden=16))
    checkpoint: dict = {"state_dict": trained.state_dict()}
    trained.on_save_checkpoint(checkpoint)
    with pytest.raises(ValueError, match=r"another shape") as err:
        ProInModule(ProIn(hidden=8)).on_load_checkpoint(checkpoint)
    message = str(err.value)
    assert "\n" not in message and "hidden: this run 8, checkpoint 16" in message and "size mismatch" not in message
    ProInModule(Execution(kernels="reference").apply(ProIn(hidden=16))).on_load_checkpoint(checkpoint)  # fine


# ---- item 12 / 13: where outputs go, and saying so -----------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("config", ["av1.yaml", "demo.yaml"])
def test_default_root_dir_moves_every_output(config: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lightning.pytorch import LightningDataModule, LightningModule
    from lightning.pytorch.callbacks import ModelCheckpoint

    from proin_pyg.cli import ProInCLI
    from proin_pyg.io.prediction_writer import SubmissionWriter

    monkeypatch.chdir(tmp_path)
    moved = str(tmp_path / "elsewhere")
    cli = ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                   run=False, args=["-c", str(REPO / "conf" / config), f"--trainer.default_root_dir={moved}"],
                   auto_configure_optimizers=False)
    trainer = cli.trainer
    assert trainer.default_root_dir == moved
    assert trainer.loggers and all(Path(lg.save_dir) == Path(moved) for lg in trainer.loggers)
    for cb in trainer.callbacks:
        if isinstance(cb, ModelCheckpoint) and cb.dirpath is not None:
            assert Path(cb.dirpath).is_relative_to(moved), cb.dirpath
        if isinstance(cb, SubmissionWriter):
            assert Path(cb.output).is_relative_to(moved), cb.output
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_fit_test_and_predict_say_where_their_outputs_went(tmp_path: Path, generated_root: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    common = ["-c", DEMO, "--data.init_args.root", str(generated_root), *DEMO_ARGS, "--trainer.limit_test_batches", "1",
              "--trainer.limit_predict_batches", "1"]
    writer = ('[{"class_path": "proin_pyg.io.prediction_writer.SubmissionWriter", '
              '"init_args": {"format": "av1", "output": "runs/demo/sub.h5"}}]')
    main(["fit", *common, "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "1",
          "--trainer.limit_val_batches", "1"])
    out = capsys.readouterr().out
    said = dict(line.strip().split(": ", 1) for line in out.split("fit: outputs\n")[1].splitlines() if ": " in line)
    last = Path(said["checkpoint (latest)"])
    assert last.name == "last.ckpt" and last.is_file()
    assert Path(said["checkpoint (best by val_brier_minFDE_6)"]).is_file()
    assert Path(said["test metrics"]).is_file() and Path(said["logs"]).is_dir()
    main(["test", *common, "--ckpt_path", str(last)])
    out = capsys.readouterr().out.split("test: outputs\n")[1]
    assert Path(out.split("test metrics: ")[1].split()[0]).is_file()
    main(["predict", *common, "--ckpt_path", str(last), "--trainer.callbacks+", writer])
    out = capsys.readouterr().out.split("predict: outputs\n")[1]
    assert "submission: runs/demo/sub.h5" in out and (tmp_path / "runs/demo/sub.h5").is_file()


def _config_sets() -> list[list[str]]:
    conf = REPO / "conf"
    sets = [["av1.yaml"], ["av2.yaml"], ["demo.yaml"], ["av1.yaml", "av1_ensemble.yaml"],
            ["av2.yaml", "av2_ensemble.yaml"], ["av1.yaml", "lean.yaml"]]
    sets += [["av1.yaml", f"{p.parent.name}/{p.name}"] for folder in ("ablation", "experiments")
             for p in sorted((conf / folder).glob("*.yaml"))]
    return sets


@pytest.mark.slow
@pytest.mark.parametrize("configs", _config_sets(), ids=lambda c: "+".join(c))
def test_the_checkpoint_of_every_config_loads(configs: list[str], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """What each config's network writes into a checkpoint passes the registry and loads back."""
    from lightning.pytorch import LightningDataModule, LightningModule

    from proin_pyg.cli import ProInCLI

    monkeypatch.chdir(tmp_path)
    args = [a for c in configs for a in ("-c", str(REPO / "conf" / c))]
    module = ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                      run=False, args=args, auto_configure_optimizers=False).model
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, tmp_path / "x.ckpt")
    loaded = ProInModule.load(tmp_path / "x.ckpt")
    assert type(loaded.model) is type(module.model)
    assert getattr(loaded.model, "init_args", {}) == getattr(module.model, "init_args", {})
