"""Bad inputs and faults of docs/reliability.md: untrusted or corrupted checkpoints, file names from
data, runs where nothing can be evaluated, stage-dependent processing, loggers."""
from __future__ import annotations

import functools
import json
from pathlib import Path

import pytest
import torch

from proin_pyg.checkpoint_files import CheckpointError
from proin_pyg.cli import main
from proin_pyg.module import ProInModule

from conftest import DEMO_ARGS, REPO


class _Payload:
    """Unpickling this runs code (writes ``path``): what a hostile checkpoint carries."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return exec, (f"open({str(self.path)!r}, 'w').write('pwned')",)


def hostile_checkpoint(good: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A working checkpoint plus a pickled payload; returns (file, the payload's sentinel)."""
    ckpt = torch.load(good, weights_only=True)
    sentinel = tmp_path / "PWNED"
    ckpt["extra"] = _Payload(sentinel)
    path = tmp_path / "hostile.ckpt"
    torch.save(ckpt, path)
    return path, sentinel


# ---- item 2: checkpoints are read with weights_only=True ---------------------------------------


def test_every_project_checkpoint_loads_with_weights_only(cli_ckpt: Path) -> None:
    files = sorted(cli_ckpt.parent.glob("*.ckpt"))  # ModelCheckpoint's best and last, with hparams
    assert len(files) == 2
    for path in files:
        ckpt = torch.load(path, weights_only=True)
        assert "hyper_parameters" in ckpt and "optimizer_states" in ckpt and "proin_network" in ckpt
        assert not ProInModule.load(path).training


@pytest.mark.slow
def test_hostile_checkpoint_is_refused_before_it_runs(cli_ckpt: Path, tmp_path: Path,
                                                      generated_root: Path) -> None:
    path, sentinel = hostile_checkpoint(cli_ckpt, tmp_path)
    with pytest.raises(CheckpointError, match=r"hostile\.ckpt: refused"):
        ProInModule.load(path)
    csv = next((generated_root / "val" / "data").glob("*.csv"))
    with pytest.raises(CheckpointError, match="refused"):
        main(["forecast", "--ckpt", str(path), "--scenario", str(csv),
              "--map-dir", str(generated_root / "map_files")])
    with pytest.raises(CheckpointError, match="refused"):  # Lightning's own load, via the CLI
        main(["test", "-c", str(REPO / "conf" / "demo.yaml"), "--data.init_args.root", str(generated_root),
              *DEMO_ARGS, "--ckpt_path", str(path), "--trainer.logger", "false"])
    assert not sentinel.exists()


@pytest.mark.slow
def test_lightning_test_loads_a_project_checkpoint_with_weights_only(
        cli_ckpt: Path, generated_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import lightning.pytorch as pl

    seen: list[object] = []
    original = pl.Trainer.test

    @functools.wraps(original)
    def spy(self, *args, **kwargs):
        seen.append(kwargs.get("weights_only"))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(pl.Trainer, "test", spy)
    monkeypatch.chdir(tmp_path)
    main(["test", "-c", str(REPO / "conf" / "demo.yaml"), "--data.init_args.root", str(generated_root),
          *DEMO_ARGS, "--ckpt_path", str(cli_ckpt)])
    assert seen == [True]
    metrics = next(tmp_path.glob("runs/demo/logs/version_*/test_metrics.json"))
    assert "test_minFDE_6" in json.loads(metrics.read_text())


def _damaged(kind: str, good: Path, tmp_path: Path) -> Path:
    path = tmp_path / f"{kind}.ckpt"
    data = good.read_bytes()
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "no-state-dict":
        ckpt = torch.load(good, weights_only=True)
        del ckpt["state_dict"]
        torch.save(ckpt, path)
    elif kind == "wrong-weights":
        ckpt = torch.load(good, weights_only=True)
        ckpt["proin_network"]["init_args"]["hidden"] = 8
        torch.save(ckpt, path)
    elif kind == "not-a-dict":
        torch.save([1, 2, 3], path)
    return path


@pytest.mark.parametrize("kind, problem", [
    ("empty", "not a readable checkpoint"), ("truncated", "not a readable checkpoint"),
    ("no-state-dict", "missing 'state_dict'"), ("wrong-weights", "weights do not fit"),
    ("not-a-dict", "not a Lightning checkpoint")])
def test_corrupted_checkpoint_names_file_and_problem(cli_ckpt: Path, tmp_path: Path, kind: str,
                                                     problem: str) -> None:
    path = _damaged(kind, cli_ckpt, tmp_path)
    with pytest.raises(CheckpointError, match=f"{kind}.ckpt: .*{problem}"):
        ProInModule.load(path)


def test_corrupted_checkpoint_via_lightning_test(cli_ckpt: Path, tmp_path: Path, generated_root: Path) -> None:
    path = _damaged("truncated", cli_ckpt, tmp_path)
    with pytest.raises(CheckpointError, match="truncated.ckpt: not a readable checkpoint"):
        main(["test", "-c", str(REPO / "conf" / "demo.yaml"), "--data.init_args.root", str(generated_root),
              *DEMO_ARGS, "--ckpt_path", str(path), "--trainer.logger", "false"])


# ---- item 3: file names from data stay inside their folder --------------------------------------


def hostile_av2_scenario(av2_root: Path, tmp_path: Path, scenario_id: str) -> Path:
    """A copy of a real AV2 test scenario whose parquet says ``scenario_id``."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    src = sorted((av2_root / "test").iterdir())[0]
    folder = tmp_path / "scenarios" / "evil"
    shutil.copytree(src, folder)
    parquet = next(folder.glob("scenario_*.parquet"))
    table = pq.read_table(parquet)
    index = table.column_names.index("scenario_id")
    column = pa.array([scenario_id] * table.num_rows, table.schema.field(index).type)
    pq.write_table(table.set_column(index, "scenario_id", column), parquet)
    return folder


@pytest.mark.parametrize("bad", ["../../escaped", "/tmp/escaped-abs", "a/b", "..", "", ".hidden", "x\nx"])
def test_plain_name_rejects_paths_and_names_the_source(bad: str) -> None:
    from proin_pyg.files import output_file

    with pytest.raises(ValueError, match="scen.csv: scenario id .* not a plain file name"):
        output_file("out", bad, ".json", source="scen.csv")
    assert output_file("out", "0a1b2c3d-uuid_5", ".json") == Path("out/0a1b2c3d-uuid_5.json")


def test_reader_rejects_a_scenario_id_that_is_not_a_file_name(av2_root: Path, tmp_path: Path) -> None:
    from proin_pyg.data import ScenarioError, build_av2_scene

    folder = hostile_av2_scenario(av2_root, tmp_path, "../../escaped")
    # refused naming the parquet (as not matching its file name, which no plain name can escape)
    with pytest.raises(ScenarioError, match=r"scenario_.*\.parquet: scenario.id '\.\./\.\./escaped'"):
        build_av2_scene(folder)


def test_forecast_reports_a_bad_scenario_and_goes_on(av2_root: Path, tmp_path: Path, capsys) -> None:
    from test_predict import AV2_NET, checkpoint

    ckpt = checkpoint(tmp_path, AV2_NET, "av2.ckpt")
    evil = hostile_av2_scenario(av2_root, tmp_path, "../../escaped")
    good = sorted((av2_root / "test").iterdir())[0]
    missing = tmp_path / "no-such-scenario.csv"
    out = tmp_path / "run" / "out"
    rc = main(["forecast", "--ckpt", str(ckpt), "--scenario", str(evil), str(missing), str(good),
               "--out", str(out), "--plot", str(out)])
    assert rc == 1
    assert sorted(p.name for p in out.iterdir()) == [f"{good.name}.json", f"{good.name}.png"]
    err = capsys.readouterr().err
    assert "2 of 3 scenarios failed" in err and "escaped" in err and str(missing) in err
    assert not list(tmp_path.rglob("escaped*"))


def test_forecast_refuses_a_scenario_id_it_already_wrote(av2_root: Path, tmp_path: Path, capsys) -> None:
    import shutil

    from test_predict import AV2_NET, checkpoint

    ckpt = checkpoint(tmp_path, AV2_NET, "av2.ckpt")
    good = sorted((av2_root / "test").iterdir())[0]
    copy = tmp_path / "elsewhere" / "copy_of_it"  # another folder name, the same scenario inside
    shutil.copytree(good, copy)
    out = tmp_path / "out"
    rc = main(["forecast", "--ckpt", str(ckpt), "--scenario", str(good), str(copy), "--out", str(out)])
    assert rc == 1
    assert [p.name for p in out.iterdir()] == [f"{good.name}.json"]
    err = capsys.readouterr().err
    assert "1 of 2 scenarios failed" in err and f"was already forecast from {good}" in err


def test_submission_json_names_are_checked_before_any_file_is_written(tmp_path: Path) -> None:
    import numpy as np

    from proin_pyg.io.prediction_writer import SubmissionWriter

    writer = SubmissionWriter("av2", str(tmp_path / "sub" / "s.parquet"), json_dir=str(tmp_path / "json"))
    traj, prob = np.zeros((6, 60, 2)), np.full(6, 1 / 6)
    with pytest.raises(ValueError, match="not a plain file name"):
        writer._write([("ok", "PIT", "1", traj, prob), ("../../escaped", "PIT", "2", traj, prob)])
    assert not (tmp_path / "sub").exists() and not (tmp_path / "json").exists()
    assert not list(tmp_path.rglob("escaped*"))


# ---- item 12: smaller ones ----------------------------------------------------------------------


def _tree(root: Path) -> dict[str, int]:
    return {p.relative_to(root).as_posix(): p.stat().st_mtime_ns for p in root.rglob("*")}


def test_processed_root_leaves_the_data_root_untouched(generated_root: Path, tmp_path: Path) -> None:
    from proin_pyg.data import Argoverse1Dataset
    from proin_pyg.data.generated import GeneratedDataModule

    before = _tree(generated_root)
    ds = Argoverse1Dataset(generated_root, "val", processed_root=tmp_path / "cache", log=False)
    assert Path(ds.processed_dir).parent == tmp_path / "cache" and len(ds) == 4
    assert _tree(generated_root) == before  # nothing written under the (read-only) data root
    dm = GeneratedDataModule(format="av1", root=str(generated_root), num_scenes=40, seed=3,
                             processed_root=str(tmp_path / "cache2"), test_split="val")
    dm.setup("test")
    assert Path(dm.dataset("test").processed_dir).parent == tmp_path / "cache2"
    assert _tree(generated_root) == before
    default = Argoverse1Dataset(generated_root, "val", log=False)
    assert Path(default.processed_dir).parent == generated_root / "processed"


def _trainer(tmp_path: Path):
    import lightning.pytorch as pl

    return pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path))


def _dm(root: Path, **kw):
    from proin_pyg.data.generated import GeneratedDataModule

    args = dict(format="av1", root=str(root), num_scenes=40, seed=3, batch_size=4, num_workers=0)
    return GeneratedDataModule(**{**args, **kw})


def test_test_on_a_split_without_futures_says_so_in_valid_json(generated_root: Path, tmp_path: Path,
                                                               caplog) -> None:
    from proin_pyg.nn import ProIn
    from test_training import SMALL

    module = ProInModule(ProIn(**SMALL), metrics_dir=str(tmp_path))
    with caplog.at_level("WARNING", logger="proin_pyg.module"):
        _trainer(tmp_path).test(module, datamodule=_dm(generated_root, test_split="test_obs"))
    text = (tmp_path / "test_metrics.json").read_text()
    metrics = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in test_metrics.json"))
    assert metrics["ground_truth"] is False and metrics["focal_agents_without_ground_truth"] == 4
    assert "no ground truth" in metrics["note"] and "no ground truth" in caplog.text


def test_test_where_every_batch_was_skipped_is_an_error(generated_root: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import proin_pyg.module as module_mod
    from proin_pyg.nn import ProIn
    from test_training import SMALL

    monkeypatch.setattr(module_mod, "non_finite_inputs", lambda batch: ["agent.x"])  # every batch bad
    module = ProInModule(ProIn(**SMALL), metrics_dir=str(tmp_path))
    with pytest.raises(RuntimeError, match="no scene could be evaluated: all 1 batches were skipped"):
        _trainer(tmp_path).test(module, datamodule=_dm(generated_root, test_split="val"))
    assert not (tmp_path / "test_metrics.json").exists()


def test_test_where_every_input_was_skipped_is_an_error(generated_root: Path, tmp_path: Path) -> None:
    import shutil

    from proin_pyg.data import ScenarioDataModule
    from proin_pyg.nn import ProIn
    from test_training import SMALL

    root = tmp_path / "root"
    shutil.copytree(generated_root / "map_files", root / "map_files")
    (root / "test_obs" / "data").mkdir(parents=True)
    for name in ("1", "2"):
        (root / "test_obs" / "data" / f"{name}.csv").write_text("TIMESTAMP,TRACK_ID\n1,x\n")
    dm = ScenarioDataModule(root=str(root), test_split="test_obs", batch_size=2)
    with pytest.raises(ValueError, match=r"no scene to test on: every one of its 2 inputs was skipped.*skipped\.json"):
        _trainer(tmp_path).test(ProInModule(ProIn(**SMALL)), datamodule=dm)


def test_lightning_test_with_the_constant_velocity_baseline(generated_root: Path, tmp_path: Path) -> None:
    from proin_pyg.baselines import ConstantVelocity

    module = ProInModule(ConstantVelocity(), metrics_dir=str(tmp_path))
    _trainer(tmp_path).test(module, datamodule=_dm(generated_root, test_split="val"))
    metrics = json.loads((tmp_path / "test_metrics.json").read_text())
    assert metrics["branch_hit_rate"] == [1.0] and len(metrics["branch_fde"]) == 1
    assert metrics["test_minFDE_1"] == pytest.approx(metrics["branch_fde"][0], rel=1e-5)


@pytest.mark.slow
def test_stages_process_only_their_splits(generated_root: Path, tmp_path: Path) -> None:
    """fit: train + val; predict on a leaderboard-only root (just the test split) works."""
    import shutil

    from proin_pyg.data import ScenarioDataModule
    from proin_pyg.nn import ProIn
    from test_training import SMALL

    full = tmp_path / "full"
    shutil.copytree(generated_root, full, ignore=shutil.ignore_patterns("processed"))
    dm = ScenarioDataModule(root=str(full), batch_size=4, test_split="test_obs")
    t = _trainer(tmp_path)
    t.fit_loop.max_epochs, t.limit_train_batches, t.limit_val_batches = 1, 1, 1
    t.fit(ProInModule(ProIn(**SMALL)), datamodule=dm)
    assert sorted(p.name.split("-")[0] for p in (full / "processed").iterdir()) == ["train", "val"]

    board = tmp_path / "board"  # what a leaderboard download holds: the test split and the maps
    shutil.copytree(generated_root / "test_obs", board / "test_obs")
    shutil.copytree(generated_root / "map_files", board / "map_files")
    dm = ScenarioDataModule(root=str(board), batch_size=4, predict_split="test_obs")
    out = _trainer(tmp_path).predict(ProInModule(ProIn(**SMALL)), datamodule=dm)
    assert sum(len(b["scenario_id"]) for b in out) == 4
    assert sorted(p.name.split("-")[0] for p in (board / "processed").iterdir()) == ["test_obs"]


def test_a_city_name_with_glob_characters_selects_no_map(av1_root: Path, tmp_path: Path) -> None:
    import pandas as pd

    from proin_pyg.data import ScenarioError, build_av1_scene

    frame = pd.read_csv(av1_root / "forecasting_sample" / "data" / "2645.csv")
    for city in ("P*", "[MP]I[AT]", "?IA"):
        csv = tmp_path / "2645.csv"
        frame.assign(CITY_NAME=city).to_csv(csv, index=False)
        with pytest.raises(ScenarioError, match=r"expected one vector map for city .*found 0"):
            build_av1_scene(csv, av1_root / "map_files")
