"""Issue 23 items 10-12: user slips that would lose or garble output are refused before any work,
naming the path; unclear errors of ``proin forecast`` / ``proin plot`` become one line saying
what to do; a dead writer's temporary beside a submission is removed by the next run."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from torch.utils.data import DataLoader

from proin_pyg import files
from proin_pyg.cli import main
from proin_pyg.io.prediction_writer import SubmissionWriter

from test_predict import AV1_NET, AV2_NET, checkpoint

CSV = "3700"  # a forecasting_sample CSV of city PIT


def dead_pid() -> int:
    """The pid of a process that has exited (reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def temporary_of(dest: Path, pid: int, host: str = files._HOST) -> Path:
    """A temporary name as :func:`proin_pyg.files.atomic_path` gives it, for writer ``pid``."""
    return dest.with_name(f"{files.TEMP_PREFIX}{dest.name}.{host}.{pid}.0123abcd")


def forecast_refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``proin forecast`` with a checkpoint that does not exist (so any loading would fail
    differently): it must stop with a usage error; returns the error line."""
    with pytest.raises(SystemExit) as info:
        main(["forecast", *argv])
    assert info.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("proin forecast: error:")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture()
def csv(av1_root: Path, tmp_path: Path) -> Path:
    path = tmp_path / "in" / f"{CSV}.csv"
    path.parent.mkdir()
    shutil.copy(av1_root / "forecasting_sample" / "data" / f"{CSV}.csv", path)
    return path


# ---- item 10: slips that would lose or garble output ----------------------------------------------


def test_forecast_refuses_out_equal_to_an_input_before_loading(csv: Path, av1_root: Path, av2_root: Path,
                                                               tmp_path: Path, capsys) -> None:
    ckpt = tmp_path / "model.ckpt"
    ckpt.write_bytes(b"not read: the refusal comes first")
    before = csv.read_bytes(), ckpt.read_bytes()
    maps = ["--map-dir", str(av1_root / "map_files")]
    line = forecast_refused(["--ckpt", str(ckpt), "--scenario", str(csv), *maps, "--out", str(csv)], capsys)
    assert str(csv) in line and "input" in line
    # the same file by another spelling, the checkpoint, and the PNG
    other = f"{tmp_path}/in/../in/{CSV}.csv"
    line = forecast_refused(["--ckpt", str(ckpt), "--scenario", str(csv), *maps, "--out", other], capsys)
    assert str(csv) in line or other in line
    line = forecast_refused(["--ckpt", str(ckpt), "--scenario", str(csv), *maps, "--out", str(ckpt)], capsys)
    assert str(ckpt) in line and "checkpoint" in line
    line = forecast_refused(["--ckpt", str(ckpt), "--scenario", str(csv), *maps, "--plot", str(csv)], capsys)
    assert str(csv) in line
    assert (csv.read_bytes(), ckpt.read_bytes()) == before
    own_maps = tmp_path / "maps"  # a map file (a copy: the shared samples are never at risk)
    own_maps.mkdir()
    xml = shutil.copy(next((av1_root / "map_files").glob("*.xml")), own_maps)
    line = forecast_refused(["--ckpt", str(ckpt), "--scenario", str(csv), "--map-dir", str(own_maps),
                             "--out", str(xml)], capsys)
    assert f"{xml} is a map file" in line
    scene = tmp_path / "scene"  # an AV2 scenario folder: its map JSON
    shutil.copytree(sorted((av2_root / "test").iterdir())[0], scene)
    map_json = next(scene.glob("log_map_archive_*.json"))
    line = forecast_refused(["--ckpt", str(ckpt), "--scenario", str(scene), "--out", str(map_json)], capsys)
    assert f"{map_json} is a file of the input scenario" in line


def test_forecast_refuses_out_and_plot_on_one_path(csv: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "result"
    line = forecast_refused(["--ckpt", str(tmp_path / "missing.ckpt"), "--scenario", str(csv),
                             "--map-dir", "maps", "--out", str(out), "--plot", str(out)], capsys)
    assert str(out) in line and "--out" in line and "--plot" in line
    assert not out.exists()


def test_forecast_refuses_out_an_existing_folder_naming_it(csv: Path, tmp_path: Path, capsys) -> None:
    folder = tmp_path / "outdir"
    folder.mkdir()
    for option in ("--out", "--plot"):
        line = forecast_refused(["--ckpt", str(tmp_path / "missing.ckpt"), "--scenario", str(csv),
                                 "--map-dir", "maps", option, str(folder)], capsys)
        assert str(folder) in line and "folder" in line and files.TEMP_PREFIX not in line
        assert str(folder / f"{CSV}.json") in line or str(folder / f"{CSV}.png") in line  # the way out
    assert list(folder.iterdir()) == []


def test_forecast_refuses_out_an_existing_file_for_several_scenarios(csv: Path, tmp_path: Path,
                                                                     capsys) -> None:
    second = csv.with_name("3861.csv")
    shutil.copy(csv, second)
    taken = tmp_path / "notes.txt"
    taken.write_text("mine")
    line = forecast_refused(["--ckpt", str(tmp_path / "missing.ckpt"), "--scenario", str(csv), str(second),
                             "--map-dir", "maps", "--out", str(taken)], capsys)
    assert str(taken) in line and "folder" in line
    assert taken.read_text() == "mine"


class CountingModule(pl.LightningModule):
    """Counts its predict steps (none may run when the writer refuses its output)."""

    def __init__(self) -> None:
        super().__init__()
        self.steps = 0
        self.weight = torch.nn.Parameter(torch.zeros(()))

    def predict_step(self, batch, batch_idx):
        self.steps += 1
        return {}


def predict_with(writer: SubmissionWriter) -> CountingModule:
    module = CountingModule()
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False,
                         enable_model_summary=False, callbacks=[writer])
    try:
        trainer.predict(module, dataloaders=DataLoader(torch.zeros(8, 1), batch_size=2),
                        return_predictions=False)
    finally:
        assert module.steps == 0
    return module


def test_submission_writer_refuses_an_output_folder_before_any_batch(tmp_path: Path) -> None:
    folder = tmp_path / "sub.h5"
    folder.mkdir()
    with pytest.raises(ValueError, match=f"{folder}: .*is an existing folder"):
        predict_with(SubmissionWriter("av1", str(folder)))
    taken = tmp_path / "json"
    taken.write_text("mine")
    with pytest.raises(ValueError, match=f"{taken}: .*json_dir.*not a folder"):
        predict_with(SubmissionWriter("av1", str(tmp_path / "s.h5"), json_dir=str(taken)))
    assert taken.read_text() == "mine" and list(folder.iterdir()) == []


# ---- item 11: unclear errors ------------------------------------------------------------------


def forecast_failure(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``proin forecast``; it must fail (rc 1): the one problem line of its summary."""
    assert main(["forecast", *argv]) == 1
    err = capsys.readouterr().err
    problems = [line for line in err.splitlines() if line.startswith("  ")]
    assert len(problems) == 1, err
    return problems[0]


def test_forecast_on_a_folder_of_av1_csvs_says_to_give_the_files(av1_root: Path, tmp_path: Path,
                                                                 capsys) -> None:
    ckpt = checkpoint(tmp_path, AV1_NET, "av1.ckpt")
    folder = av1_root / "forecasting_sample" / "data"
    count = len(list(folder.glob("*.csv")))
    line = forecast_failure(["--ckpt", str(ckpt), "--scenario", str(folder),
                             "--map-dir", str(av1_root / "map_files")], capsys)
    assert str(folder) in line and f"{count} AV1 CSV files" in line and "parquet" not in line
    assert os.path.join(str(folder), "*.csv") in line  # what to type instead


def test_forecast_on_a_folder_of_av2_scenarios_says_to_give_the_scenario_folders(
        av2_root: Path, tmp_path: Path, capsys) -> None:
    ckpt = checkpoint(tmp_path, AV2_NET, "av2.ckpt")
    folder = av2_root / "train"
    count = sum(1 for p in folder.iterdir() if list(p.glob("scenario_*.parquet")))
    line = forecast_failure(["--ckpt", str(ckpt), "--scenario", str(folder)], capsys)
    assert str(folder) in line and f"{count} AV2 scenario folders" in line
    assert os.path.join(str(folder), "*") in line
    parquet = next(next(folder.iterdir()).glob("scenario_*.parquet"))
    line = forecast_failure(["--ckpt", str(ckpt), "--scenario", str(parquet)], capsys)
    assert str(parquet) in line and f"by its folder (--scenario {parquet.parent})" in line


def test_forecast_names_the_checkpoint_and_input_formats_when_they_differ(av1_root: Path, av2_root: Path,
                                                                         tmp_path: Path, capsys) -> None:
    av1_ckpt, av2_ckpt = checkpoint(tmp_path, AV1_NET, "av1.ckpt"), checkpoint(tmp_path, AV2_NET, "av2.ckpt")
    folder = sorted((av2_root / "test").iterdir())[0]
    line = forecast_failure(["--ckpt", str(av1_ckpt), "--scenario", str(folder)], capsys)
    assert str(folder) in line and "an AV2 scenario" in line and f"checkpoint {av1_ckpt} is an AV1" in line
    csv = av1_root / "forecasting_sample" / "data" / f"{CSV}.csv"
    line = forecast_failure(["--ckpt", str(av2_ckpt), "--scenario", str(csv),
                             "--map-dir", str(av1_root / "map_files")], capsys)
    assert str(csv) in line and "an AV1 scenario" in line and f"checkpoint {av2_ckpt} is an AV2" in line


@pytest.mark.parametrize("num", ["0", "-3"])
def test_plot_refuses_a_number_of_scenes_below_one(num: str, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["plot", "--ckpt", str(tmp_path / "missing.ckpt"), "--root", str(tmp_path), "--num", num])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --num: must be an integer >= 1, got {num}" in err


# ---- item 12: a dead writer's temporary beside a submission -----------------------------------------


def test_submission_writer_removes_only_its_own_dead_temporaries(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "s.h5"
    out.parent.mkdir()
    dead = temporary_of(out, dead_pid())  # a crash mid-write left this
    live = temporary_of(out, os.getpid())  # a running writer's in-flight file
    foreign = temporary_of(out, 12345, host="another-host")  # its owner cannot be checked from here
    other_dead = temporary_of(out.with_name("other.h5"), dead_pid())  # not this writer's file
    users = out.parent / ".tmp-notes"  # the user's own
    for path in (dead, live, foreign, other_dead, users):
        path.write_bytes(b"x")
    old = time.time() - 10 * 3600
    for path in (foreign, users):
        os.utime(path, (old, old))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False)
    SubmissionWriter("av1", str(out)).setup(trainer, CountingModule(), "predict")  # a run starts
    left = sorted(p.name for p in out.parent.iterdir())
    assert left == sorted(p.name for p in (live, foreign, other_dead, users))
