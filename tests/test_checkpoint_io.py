"""Issue 23 item 6: a kill during a checkpoint save leaves the old ``last.ckpt`` whole and loadable,
and no orphan outside the checkpoint folder.

The fault as reported: the checkpoint folder on another file system than ``$TMPDIR``, a save killed
while the new checkpoint is written. A child process saves through the CheckpointIO that
conf/demo.yaml configures (Lightning's own when it names none), with renames across folders failing
as across file systems (EXDEV, so a move is a copy) and a SIGKILL once half of the new checkpoint's
bytes went into the checkpoint folder."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from conftest import REPO
from proin_pyg.checkpoint_io import AtomicCheckpointIO
from proin_pyg.module import ProInModule

CHILD = r'''
import builtins, errno, os, shutil, signal, sys
import torch
from jsonargparse import ArgumentParser
from lightning.pytorch.plugins.io import CheckpointIO

old, folder, size = sys.argv[1], os.path.dirname(os.path.abspath(sys.argv[1])), int(sys.argv[3])
parser = ArgumentParser()
parser.add_argument("--io", type=CheckpointIO)
io = parser.instantiate_classes(parser.parse_string(sys.argv[2])).io

def cross_device(real):  # folders on different file systems: no rename between them
    def rename(src, dst, *args, **kwargs):
        if os.path.dirname(os.path.abspath(src)) != os.path.dirname(os.path.abspath(dst)):
            raise OSError(errno.EXDEV, "Invalid cross-device link", src)
        return real(src, dst, *args, **kwargs)
    return rename
os.rename, os.replace = cross_device(os.rename), cross_device(os.replace)
shutil._USE_CP_SENDFILE = False  # copies through Python writes

real_open, written = builtins.open, [0]
class Killing:
    def __init__(self, f): self.f = f
    def write(self, data):
        room = size // 2 - written[0]
        if len(data) >= room:
            self.f.write(bytes(memoryview(data)[:max(room, 0)])); self.f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        written[0] += len(data)
        return self.f.write(data)
    def __getattr__(self, name): return getattr(self.f, name)
    def __enter__(self): return self
    def __exit__(self, *exc): return self.f.__exit__(*exc)
def open_(file, mode="r", *args, **kwargs):
    f = real_open(file, mode, *args, **kwargs)
    inside = isinstance(file, (str, os.PathLike)) and os.path.dirname(os.path.abspath(file)) == folder
    return Killing(f) if inside and ("w" in mode or "a" in mode) else f
builtins.open = open_

ckpt = torch.load(old, weights_only=True)
ckpt["extra"] = torch.zeros(size // 4)  # float32: about `size` bytes in all
io.save_checkpoint(ckpt, old)
'''


def _configured_io(config: Path) -> dict:
    """The CheckpointIO entry of a config file's ``trainer.plugins`` (Lightning's default when none)."""
    return _configured_io_of(yaml.safe_load(config.read_text()))


@pytest.mark.slow
def test_a_kill_during_a_save_keeps_last_ckpt(cli_ckpt: Path, tmp_path: Path) -> None:
    folder, tmpdir = tmp_path / "checkpoints", tmp_path / "TMPDIR"
    folder.mkdir()
    tmpdir.mkdir()
    last = folder / "last.ckpt"
    last.write_bytes(cli_ckpt.read_bytes())
    before = last.read_bytes()
    size = 8 * 2**20
    io = yaml.safe_dump({"io": _configured_io(REPO / "conf" / "demo.yaml")})
    env = {**os.environ, "TMPDIR": str(tmpdir), "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.run([sys.executable, "-c", CHILD, str(last), io, str(size)], env=env,
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == -9, child.stderr  # killed in the middle of the save
    assert last.read_bytes() == before, f"last.ckpt is {last.stat().st_size} of {len(before)} bytes"
    assert ProInModule.load(last) is not None
    assert not list(tmpdir.iterdir()), "an orphan temporary outside the checkpoint folder"
    orphans = [p for p in folder.iterdir() if p != last]
    assert len(orphans) == 1 and orphans[0].name.startswith(".tmp-last.ckpt.")  # the killed save's
    # the next save removes the dead writer's temporary and replaces last.ckpt whole
    ckpt = torch.load(last, weights_only=True)
    ckpt["epoch"] = 12345
    AtomicCheckpointIO().save_checkpoint(ckpt, last)
    assert sorted(folder.iterdir()) == [last]
    assert torch.load(last, weights_only=True)["epoch"] == 12345


def test_a_failed_save_leaves_the_old_checkpoint_and_no_temporary(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    last = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"epoch": 1, "w": torch.ones(3)}, last)
    before = last.read_bytes()
    real_save = torch.save

    def half_then_fail(obj, f, *args, **kwargs):  # writes part of the bytes, then the disk is full
        real_save(obj, f, *args, **kwargs)
        f.seek(f.tell() // 2)
        f.truncate()
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint({"epoch": 2, "w": torch.zeros(1000)}, last)
    assert last.read_bytes() == before and sorted(tmp_path.iterdir()) == [last]
    monkeypatch.undo()
    assert torch.load(last, weights_only=True)["epoch"] == 1


CONFIGS = [("av1.yaml",), ("av2.yaml",), ("demo.yaml",), ("av1.yaml", "av1_ensemble.yaml"),
           ("av2.yaml", "av2_ensemble.yaml"), ("demo.yaml", "bench run")]


@pytest.mark.slow
@pytest.mark.parametrize("configs", CONFIGS, ids=["+".join(c) for c in CONFIGS])
def test_every_config_saves_checkpoints_atomically(configs: tuple[str, ...], tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The trainer every config builds (and bench/table.py's run yaml) saves through AtomicCheckpointIO,
    and its checkpoint loads."""
    import json

    from test_config import build

    args = []
    for name in configs:
        if name == "bench run":
            from proin_pyg import tables as table

            text = table.run_yaml(tmp_path / "run", 0, "root", None)
            assert _configured_io_of(json.loads(text))["class_path"].endswith("AtomicCheckpointIO")
            (tmp_path / "run.yaml").write_text(text)
            args += ["-c", str(tmp_path / "run.yaml")]
        else:
            args += ["-c", str(REPO / "conf" / name)]
    cli = build(monkeypatch, tmp_path, *args)
    assert isinstance(cli.trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    cli.trainer.strategy.connect(cli.model)
    path = tmp_path / "ckpt" / "last.ckpt"
    cli.trainer.strategy.checkpoint_io.save_checkpoint(
        {"state_dict": cli.model.state_dict(), "proin_network": _network_record(cli.model)}, path)
    assert sorted(path.parent.iterdir()) == [path]
    loaded = ProInModule.load(path)
    assert loaded.state_dict().keys() == cli.model.state_dict().keys()


def _network_record(module: ProInModule) -> dict:
    record: dict = {}
    module.on_save_checkpoint(record)
    return record["proin_network"]


def _configured_io_of(config: dict) -> dict:
    plugins = (config.get("trainer") or {}).get("plugins") or []
    io = [p for p in plugins if "CheckpointIO" in str(p.get("class_path", ""))]
    return io[0] if io else {"class_path": "lightning.pytorch.plugins.io.TorchCheckpointIO"}
