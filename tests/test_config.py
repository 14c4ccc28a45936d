"""Configs: the network's data-fixed arguments come from the data section, and disagreements between
network, data and checkpoint are clear errors."""
from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch import LightningDataModule, LightningModule

from graphs import random_scene
from proin_pyg.cli import ProInCLI
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.module import ProInModule
from proin_pyg.nn import ProIn

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"


def build(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, *args: str) -> ProInCLI:
    """The CLI of ``proin fit`` on ``args`` (configs and overrides), classes built, nothing run."""
    monkeypatch.chdir(tmp_path)  # loggers and callbacks of the configs point at runs/
    return ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True,
                    subclass_mode_data=True, run=False, args=list(args), auto_configure_optimizers=False)


# the values of each dataset, from the paper (§IV-A) and the formats (FORMATS.md), not from the code
AV1 = dict(hist_steps=20, future_steps=30, num_modes=6, lane_attr_dim=4, num_agent_types=0,
           dilations=[1, 2, 4])
AV2 = dict(hist_steps=50, future_steps=60, num_modes=6, lane_attr_dim=34, num_agent_types=10,
           dilations=[1, 2, 4, 8])


@pytest.mark.slow
@pytest.mark.parametrize("config, want", [("av1.yaml", AV1), ("av2.yaml", AV2), ("demo.yaml", AV1)])
def test_network_takes_the_data_fixed_arguments_from_the_data(config: str, want: dict,
                                                             monkeypatch: pytest.MonkeyPatch, tmp_path: Path
                                                             ) -> None:
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / config))
    got = cli.model.model.init_args
    assert {k: got[k] for k in want} == want


def test_dataset_kwargs_come_from_the_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / "av1.yaml"),
                "--data.init_args.dataset_kwargs={map_dir: /maps, log: false}")
    assert cli.datamodule.extra_dataset_kwargs == {"map_dir": "/maps", "log": False}


@pytest.mark.slow
def test_data_override_reaches_the_network(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / "av1.yaml"), "--data.init_args.dilations", "[1, 2]",
                "--data.init_args.num_modes", "3")
    net = cli.model.model
    assert net.init_args["dilations"] == [1, 2] and net.init_args["num_modes"] == 3
    assert net.relations == ["pre_1", "suc_1", "pre_2", "suc_2", "left", "right"]


def test_network_value_contradicting_the_data_is_an_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build(monkeypatch, tmp_path, "-c", str(CONF / "av2.yaml"),
              "--model.init_args.model.init_args.dilations", "[1, 2]")
    err = capsys.readouterr().err
    assert "init_args.dilations = [1, 2] disagrees with the data" in err and "[1, 2, 4, 8]" in err


def test_model_for_124_fed_data_with_dilation_8_names_the_relations() -> None:
    net = ProIn(hidden=16, dilations=(1, 2, 4))
    with pytest.raises(ValueError, match=r"relations pre_8, suc_8 the network has no weights for"):
        net(random_scene(4, 30, dilations=(1, 2, 4, 8)))
    wide = ProIn(hidden=16, dilations=(1, 2, 4, 8))
    with pytest.raises(ValueError, match=r"no pre_8, suc_8 edges"):
        wide(random_scene(4, 30, dilations=(1, 2, 4)))
    assert net(random_scene(4, 30, dilations=(1, 2, 4))).traj.shape == (1, 4, 6, 30, 2)


def test_network_built_for_other_data_fails_before_the_first_batch(generated_root: Path,
                                                                   tmp_path: Path) -> None:
    data = GeneratedDataModule(format="av1", root=str(generated_root), num_scenes=40, seed=3, batch_size=4,
                               train_split=None, test_split="val", dilations=[1, 2, 4, 8])
    module = ProInModule(ProIn(hidden=16, dilations=(1, 2, 4)))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False,
                         enable_model_summary=False, default_root_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"dilations: network \[1, 2, 4\], data \[1, 2, 4, 8\]"):
        trainer.validate(module, datamodule=data)


def test_checkpoint_for_other_dilations_is_refused_by_name(tmp_path: Path) -> None:
    trained = ProInModule(ProIn(hidden=16, dilations=(1, 2, 4)))
    checkpoint: dict = {"state_dict": trained.state_dict()}
    trained.on_save_checkpoint(checkpoint)
    here = ProInModule(ProIn(hidden=16, dilations=(1, 2, 4, 8)))
    with pytest.raises(ValueError, match=r"dilations: this run \[1, 2, 4, 8\], checkpoint \[1, 2, 4\]"):
        here.on_load_checkpoint(checkpoint)
    ProInModule(ProIn(hidden=16, dilations=(1, 2, 4))).on_load_checkpoint(checkpoint)  # same: accepted


def test_lightning_checks_the_checkpoint_before_loading_its_weights(generated_root: Path,
                                                                    tmp_path: Path) -> None:
    """Through ``trainer.validate(ckpt_path=...)``: the named error, not a state_dict size mismatch."""
    trained = ProInModule(ProIn(hidden=16, dilations=(1, 2, 4)))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False,
                         enable_model_summary=False, default_root_dir=str(tmp_path))
    trainer.strategy.connect(trained)
    path = tmp_path / "av1.ckpt"
    trainer.save_checkpoint(path)
    assert torch.load(path, weights_only=False)["proin_network"]["init_args"]["dilations"] == [1, 2, 4]
    data = GeneratedDataModule(format="av1", root=str(generated_root), num_scenes=40, seed=3, batch_size=4,
                               train_split=None, test_split="val", dilations=[1, 2, 4, 8])
    with pytest.raises(ValueError, match=r"checkpoint's network was built for other data"):
        trainer.validate(ProInModule(ProIn(hidden=16, dilations=(1, 2, 4, 8))), datamodule=data,
                         ckpt_path=str(path))


# ---- every table row one config away ------------------------------------------------------------

#: Table I of the paper: row -> (M2A_e, A2A, M2A_s, M2A_m) ticks
TABLE_I = {"one_stage": (1, 1, 0, 0), "wo_m2a_m": (1, 1, 1, 0), "wo_m2a_s": (1, 1, 0, 1),
           "wo_a2a": (1, 0, 1, 1), "wo_m2a_e": (0, 1, 1, 1), "full": (1, 1, 1, 1)}
#: Table II of the paper with §IV-B's weights: row -> (alpha, beta)
TABLE_II = {"loss_neither": (0.0, 0.0), "loss_allocation": (0.2, 0.0), "loss_endpoint": (0.0, 0.2),
            "loss_both": (1.0, 0.2)}


def test_conf_ablation_holds_exactly_the_rows_of_tables_i_and_ii() -> None:
    assert sorted(p.stem for p in (CONF / "ablation").glob("*.yaml")) == sorted([*TABLE_I, *TABLE_II])


@pytest.mark.slow
@pytest.mark.parametrize("dataset", ["av1", "av2"])
@pytest.mark.parametrize("row", [*TABLE_I, *TABLE_II])
def test_every_row_composes_with_the_dataset_configs(row: str, dataset: str,
                                                     monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                "-c", str(CONF / "ablation" / f"{row}.yaml"))
    net, loss = cli.model.model, cli.model.loss
    stages = (net.m2a_e, net.a2a, net.m2a_s, net.decoders[0].m2a_m)
    assert tuple(int(s is not None) for s in stages) == TABLE_I.get(row, (1, 1, 1, 1))
    assert (loss.alpha, loss.beta) == TABLE_II.get(row, (1.0, 0.2))
    assert net.init_args == {**net.init_args, **(AV1 if dataset == "av1" else AV2)}  # and the dataset's


@pytest.mark.slow
@pytest.mark.parametrize("dataset", ["av1", "av2"])
def test_experiment_overlays_compose_with_the_dataset_configs(dataset: str, monkeypatch: pytest.MonkeyPatch,
                                                              tmp_path: Path) -> None:
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                "-c", str(CONF / "experiments" / "two_layers_per_stage.yaml"))
    args = cli.model.model.init_args
    assert (args["m2a_layers"], args["a2a_layers"], args["a2m_layers"]) == (2, 2, 1)
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                "-c", str(CONF / "experiments" / "cls_brier_over_agents.yaml"))
    assert cli.model.loss.brier_norm == "N" and (cli.model.loss.alpha, cli.model.loss.eta) == (1.0, 2.0)
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                "-c", str(CONF / "experiments" / "a2a_self_loops.yaml"))
    graph = cli.datamodule.interaction_transforms()[0]
    assert graph.a2a_self_loops is True and graph.a2a_radius == 100.0
    # the dataset configs detach the score head's offsets (issue 26); the overlays give the three arms
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"))
    assert [decoder.detach_scores for decoder in cli.model.model.decoders] == ["offsets"]
    for arm in ("none", "offsets", "all"):
        cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                    "-c", str(CONF / "experiments" / f"detach_scores_{arm}.yaml"))
        assert cli.model.model.init_args["detach_scores"] == arm
        assert [decoder.detach_scores for decoder in cli.model.model.decoders] == [arm]
    # an older config's boolean still reads
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                "--model.init_args.model.init_args.detach_scores", "true")
    assert [decoder.detach_scores for decoder in cli.model.model.decoders] == ["all"]


@pytest.mark.parametrize("dataset", ["av1", "av2"])
def test_ensemble_configs_give_eight_heads_and_their_own_run_folder(dataset: str,
                                                                  monkeypatch: pytest.MonkeyPatch,
                                                                  tmp_path: Path) -> None:
    cli = build(monkeypatch, tmp_path, "-c", str(CONF / f"{dataset}.yaml"),
                "-c", str(CONF / f"{dataset}_ensemble.yaml"))
    assert cli.model.model.num_heads == 8 and len(cli.model.model.decoders) == 8
    assert cli.trainer.default_root_dir.endswith(f"runs/{dataset}_ensemble")
    writer = [c for c in cli.trainer.callbacks if type(c).__name__ == "SubmissionWriter"]
    assert [w.output for w in writer] == [f"runs/{dataset}_ensemble/submission/proin_{dataset}_ensemble."
                                          + ("h5" if dataset == "av1" else "parquet")]
    assert {k: cli.model.model.init_args[k] for k in AV1} == (AV1 if dataset == "av1" else AV2)


def test_multi_agent_overlay_gives_the_joint_decoder_world_loss_and_scored_scenes(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from proin_pyg.losses import WorldLoss
    from proin_pyg.nn.joint import JointDecoder

    cli = build(monkeypatch, tmp_path, "-c", str(CONF / "av2.yaml"), "-c", str(CONF / "av2_multi.yaml"))
    assert cli.model.model.init_args["joint_worlds"] is True and cli.model.multi_agent is True
    assert all(isinstance(d, JointDecoder) for d in cli.model.model.decoders)
    assert isinstance(cli.model.loss, WorldLoss) and cli.model.loss.beta == 0.2
    assert cli.datamodule.extra_dataset_kwargs == {"keep_scored": True, "scored_margin": 50.0}
    assert {k: cli.model.model.init_args[k] for k in AV2} == AV2
    assert cli.trainer.default_root_dir.endswith("runs/av2_multi")
    writer = [c for c in cli.trainer.callbacks if type(c).__name__ == "SubmissionWriter"]
    assert [(w.format, w.output) for w in writer] == [
        ("av2", "runs/av2_multi/submission/proin_av2_multi.parquet")]
    monitors = [c.monitor for c in cli.trainer.callbacks if type(c).__name__ == "ModelCheckpoint"]
    assert monitors == ["val_avgBrierMinFDE_6", None]


def test_multi_agent_demo_overlay_gives_the_joint_decoder_on_generated_av2(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from proin_pyg.losses import WorldLoss

    cli = build(monkeypatch, tmp_path, "-c", str(CONF / "demo.yaml"), "-c", str(CONF / "demo_multi.yaml"))
    assert cli.model.model.init_args["joint_worlds"] is True and cli.model.multi_agent is True
    assert isinstance(cli.model.loss, WorldLoss)
    assert cli.datamodule.format == "av2" and cli.datamodule.hparams.root == "data/synthetic/av2_multi"
    assert cli.datamodule.extra_dataset_kwargs == {"keep_scored": True, "scored_margin": 50.0}
    assert {k: cli.model.model.init_args[k] for k in AV2} == AV2
    writer = [c for c in cli.trainer.callbacks if type(c).__name__ == "SubmissionWriter"]
    assert [(w.format, w.output) for w in writer] == [
        ("av2", "runs/demo_multi/submission/demo_multi.parquet")]
    assert cli.trainer.default_root_dir.endswith("runs/demo_multi")
