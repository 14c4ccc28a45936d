"""Allocator helpers (proin_pyg.memory), `proin malloc` and the lean config overlay."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from proin_pyg import memory
from proin_pyg.memory import find_malloc_library, keep_freed_memory, main_malloc, malloc_env, malloc_in_use

REPO = Path(__file__).resolve().parents[1]
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def test_keep_freed_memory_leaves_a_users_glibc_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert keep_freed_memory() is False
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=1048576")
    assert keep_freed_memory() is False
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1")  # no threshold: ours applies
    if GLIBC:
        assert keep_freed_memory(256 << 20) is True
    monkeypatch.setattr(memory, "malloc_in_use", lambda: "jemalloc")  # another allocator: hands off
    assert keep_freed_memory(256 << 20) is False


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only on glibc Linux")
def test_malloc_in_use_is_glibc_without_a_preload() -> None:
    assert malloc_in_use() == "glibc"


def test_malloc_env_puts_the_library_first_and_sets_jemalloc_decay(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(memory, "find_malloc_library", lambda name: f"/opt/lib/lib{name}.so")
    env = malloc_env("jemalloc", {"LD_PRELOAD": "/x/libfoo.so:/opt/lib/libjemalloc.so"})
    assert env["LD_PRELOAD"] == "/opt/lib/libjemalloc.so:/x/libfoo.so"  # first, not twice
    assert env["MALLOC_CONF"] == "dirty_decay_ms:-1,muzzy_decay_ms:-1"
    assert malloc_env("tcmalloc", {}) == {"LD_PRELOAD": "/opt/lib/libtcmalloc.so"}


def test_missing_allocator_gives_an_install_hint(monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(memory, "find_malloc_library", lambda name: None)
    with pytest.raises(FileNotFoundError, match="apt install libtcmalloc-minimal4"):
        malloc_env("tcmalloc")
    assert main_malloc(["jemalloc"]) == 1
    assert "apt install libjemalloc2" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown allocator"):
        find_malloc_library("hoard")


def test_proin_malloc_prints_assignments(monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(memory, "find_malloc_library", lambda name: "/opt/lib/libjemalloc.so.2")
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    assert main_malloc(["jemalloc"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "LD_PRELOAD=/opt/lib/libjemalloc.so.2", "MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1"]


@pytest.mark.parametrize("name", ["jemalloc", "tcmalloc"])
def test_a_preloaded_allocator_is_detected_and_left_alone(name: str) -> None:
    if not GLIBC or find_malloc_library(name) is None:
        pytest.skip(f"{name} is not installed here")
    code = ("import json; from proin_pyg.memory import malloc_in_use, keep_freed_memory; "
            "print(json.dumps([malloc_in_use(), keep_freed_memory()]))")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **malloc_env(name)},
                         capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == [name, False]


def test_lean_overlay_recomputes_every_stage_of_a_dataset_config() -> None:
    from lightning.pytorch import LightningDataModule, LightningModule

    from proin_pyg.cli import ProInCLI
    from proin_pyg.nn.proin import STAGES

    cli = ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                   run=False, auto_configure_optimizers=False,
                   args=["-c", str(REPO / "conf" / "av1.yaml"), "-c", str(REPO / "conf" / "lean.yaml"),
                         "--trainer.logger", "false", "--trainer.callbacks", "[]"])
    assert cli.execution.checkpoint_stages == list(STAGES) and cli.execution.chunk_edges == 32768
    assert cli.execution.kernels == "auto" and cli.execution.keep_freed_memory is True
    blocks = cli.model.model.stage_blocks()
    assert set(blocks) == set(STAGES)
    assert all(layer.recompute and layer.chunk_edges == 32768
               for stage in blocks.values() for block in stage for layer in block.layers)
    args = cli.model.model.init_args
    assert "checkpoint_stages" not in args  # how the network runs is not in its init_args
    assert args["hist_steps"] == 20 and args["zero_init_residual"] is True  # the rest of av1.yaml


def test_allocator_hint_only_where_it_helps(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    monkeypatch.setattr(memory, "malloc_in_use", lambda: "glibc")
    monkeypatch.setattr(memory, "find_malloc_library", lambda name: "/opt/lib/libtcmalloc.so" if name == "tcmalloc" else None)
    assert "env $(proin malloc tcmalloc) proin fit" in memory.allocator_hint()
    monkeypatch.setenv("LD_PRELOAD", "/x/libother.so")  # the user chose already
    assert memory.allocator_hint() is None
    monkeypatch.delenv("LD_PRELOAD")
    monkeypatch.setattr(memory, "find_malloc_library", lambda name: None)  # nothing installed
    assert memory.allocator_hint() is None
    monkeypatch.setattr(memory, "malloc_in_use", lambda: "jemalloc")
    assert memory.allocator_hint() is None


def _cli(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, *configs: str):
    from lightning.pytorch import LightningDataModule, LightningModule

    from proin_pyg.cli import ProInCLI

    monkeypatch.chdir(tmp_path)
    args = [a for c in configs for a in ("-c", str(REPO / "conf" / c))]
    return ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                    run=False, auto_configure_optimizers=False,
                    args=args + ["--trainer.accelerator", "cpu", "--trainer.logger", "false",
                                 "--trainer.callbacks", "[]"])


@pytest.mark.slow
def test_allocator_is_tuned_only_when_asked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls: list[int] = []
    monkeypatch.setattr(memory, "keep_freed_memory",
                        lambda threshold=1 << 30: calls.append(threshold) or True)
    monkeypatch.setattr(memory, "allocator_hint", lambda: None)
    from proin_pyg.cli import main

    with pytest.raises(SystemExit):  # `proin fit` itself changes nothing
        main(["fit", "-c", str(REPO / "conf" / "av1.yaml"), "--print_config"])
    _cli(monkeypatch, tmp_path, "av1.yaml")  # a plain CPU job: glibc left as it is
    assert calls == []
    _cli(monkeypatch, tmp_path, "av1.yaml", "lean.yaml")  # asked for, on a CPU job
    assert calls == [1 << 30]


def test_allocator_is_never_tuned_on_a_gpu_job(monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    calls: list[int] = []
    monkeypatch.setattr(memory, "keep_freed_memory",
                        lambda threshold=1 << 30: calls.append(threshold) or True)
    monkeypatch.setattr(memory, "allocator_hint", lambda: "tip: jemalloc is installed")
    assert memory.tune_cpu_allocator(torch.device("cuda", 0)) is False
    assert calls == [] and "tip" not in capsys.readouterr().err
    assert memory.tune_cpu_allocator(torch.device("cpu")) is True
    assert calls == [1 << 30] and "tip: jemalloc is installed" in capsys.readouterr().err


@pytest.mark.parametrize("device, configured, want", [("cuda", None, True), ("cpu", None, False),
                                                      ("cuda", False, False), ("cpu", True, True)])
def test_loaders_pin_memory_when_training_on_cuda(generated_root: Path, device: str, configured: bool | None,
                                                  want: bool) -> None:
    from types import SimpleNamespace

    import torch

    from proin_pyg.data.generated import GeneratedDataModule

    dm = GeneratedDataModule(format="av1", root=str(generated_root), num_scenes=40, seed=3, batch_size=4,
                             pin_memory=configured)
    dm.trainer = SimpleNamespace(strategy=SimpleNamespace(root_device=torch.device(device)))
    assert dm.val_dataloader().pin_memory is want


# A trainer that frees 128 MB of activations, forks a loader worker (which runs the loaders'
# worker_init_fn), then writes that memory again (the next step); the worker reports its private
# memory. Without the trim the worker is left holding the old copy of every rewritten page.
_FORKED_WORKER = r"""
import ctypes, os, sys
from proin_pyg.cli import hand_worker_hooks
from proin_pyg.data.generated import GeneratedDataModule
from proin_pyg.memory import keep_freed_memory
data = GeneratedDataModule(root=sys.argv[2])  # reads nothing before setup
if sys.argv[1] == "trim":
    hand_worker_hooks(data)  # as `proin fit` does after building the classes
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes, libc.memset.argtypes = [ctypes.c_void_p], [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
def private_mb():
    line = next(x for x in open("/proc/self/smaps_rollup") if x.startswith("Private_Dirty"))
    return int(line.split()[1]) / 1024
def step(value):
    blocks = [libc.malloc(4 << 20) for _ in range(32)]
    for b in blocks: libc.memset(b, value, 4 << 20)
    for b in blocks: libc.free(b)
keep_freed_memory()
step(1)
ready_r, ready_w = os.pipe(); go_r, go_w = os.pipe(); out_r, out_w = os.pipe()
if os.fork() == 0:
    data.worker_init()(0)  # the loaders' worker_init_fn
    os.write(ready_w, b"r"); os.read(go_r, 1)
    os.write(out_w, str(private_mb()).encode()); os._exit(0)
os.read(ready_r, 1); step(2); os.write(go_w, b"g")
print(os.read(out_r, 64).decode())
"""


@pytest.mark.slow
@pytest.mark.skipif(not GLIBC or not Path("/proc/self/smaps_rollup").is_file(), reason="glibc Linux, /proc")
def test_loader_workers_do_not_keep_the_trainers_rewritten_heap(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("MALLOC_MMAP_THRESHOLD_", None)
    private = {}
    for arm in ("trim", "no-trim"):
        run = subprocess.run([sys.executable, "-c", _FORKED_WORKER, arm, str(tmp_path / "gen")],
                             capture_output=True, text=True, env=env)
        assert run.returncode == 0, run.stderr
        private[arm] = float(run.stdout.split()[-1])
    assert private["no-trim"] > 100  # the 128 MB the trainer rewrote stayed with the worker
    assert private["trim"] < private["no-trim"] - 100


def test_the_command_line_hands_the_heap_trim_to_the_loader_workers(monkeypatch: pytest.MonkeyPatch,
                                                                   tmp_path: Path) -> None:
    """data/ imports nothing from memory.py (tests/test_imports.py): the workers started by
    ``proin fit`` get the trim because the command line hands it to the data module."""
    from lightning.pytorch import LightningDataModule, LightningModule

    from proin_pyg.cli import ProInCLI
    from proin_pyg.data.generated import GeneratedDataModule

    assert GeneratedDataModule(root=str(tmp_path / "gen")).worker_init().hooks == ()
    monkeypatch.chdir(tmp_path)
    conf = Path(__file__).resolve().parents[1] / "conf" / "demo.yaml"
    cli = ProInCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                   run=False, args=["-c", str(conf), f"--data.init_args.root={tmp_path / 'gen'}"],
                   auto_configure_optimizers=False)
    assert cli.datamodule.worker_init().hooks == (memory.release_free_heap,)


def test_release_free_heap_only_on_glibc(monkeypatch: pytest.MonkeyPatch) -> None:
    assert memory.release_free_heap() is GLIBC
    monkeypatch.setattr(memory, "malloc_in_use", lambda: "jemalloc")
    assert memory.release_free_heap() is False
