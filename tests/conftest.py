"""Shared fixtures: the real Argoverse samples in ../shared/data.

``PROIN_SHARED_DATA`` overrides the location. When ``PROIN_REQUIRE_DATA=1`` (set by CI) a missing
folder fails the tests that need it instead of skipping them.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from processed import ProcessedRoot

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("PROIN_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not (path / "argoverse1").is_dir() or not (path / "argoverse2").is_dir():
        msg = f"real Argoverse samples not found at {path} (set PROIN_SHARED_DATA)"
        if os.environ.get("PROIN_REQUIRE_DATA") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def av1_root(shared_data: Path) -> Path:
    return shared_data / "argoverse1"


@pytest.fixture(scope="session")
def av2_root(shared_data: Path) -> Path:
    return shared_data / "argoverse2"


@pytest.fixture(scope="session")
def av1_processed(av1_root: Path, tmp_path_factory: pytest.TempPathFactory) -> "ProcessedRoot":
    """The real AV1 samples (``forecasting_sample``, ``train``) with the shared maps, processed once
    per session with the default options (tests/processed.py)."""
    from processed import ProcessedRoot, linked_root
    from proin_pyg.data import Argoverse1Dataset

    splits = ("forecasting_sample", "train")
    root = linked_root(tmp_path_factory.mktemp("av1_processed"), av1_root, splits, data_folder=True)
    return ProcessedRoot(Argoverse1Dataset, root, splits, {"map_dir": av1_root / "map_files"})


@pytest.fixture(scope="session")
def av2_processed(av2_root: Path, tmp_path_factory: pytest.TempPathFactory) -> "ProcessedRoot":
    """The real AV2 samples (``train``, ``val``, ``test``), processed once per session with the
    default options (tests/processed.py)."""
    from processed import ProcessedRoot, linked_root
    from proin_pyg.data import Argoverse2Dataset

    splits = ("train", "val", "test")
    root = linked_root(tmp_path_factory.mktemp("av2_processed"), av2_root, splits, data_folder=False)
    return ProcessedRoot(Argoverse2Dataset, root, splits)


@pytest.fixture(scope="session")
def generated_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """40 generated AV1-format scenes (32 train, 4 val, 4 test_obs) with their city map."""
    from proin_pyg.data.generated import GeneratedDataModule

    root = tmp_path_factory.mktemp("gen") / "av1"
    GeneratedDataModule(format="av1", root=str(root), num_scenes=40, seed=3).ensure_generated()
    return root


DEMO_ARGS = ["--model.init_args.model.init_args.hidden", "16", "--data.init_args.num_scenes", "40",
             "--data.init_args.seed", "3", "--data.init_args.num_workers", "0",
             "--trainer.enable_progress_bar", "false"]


@pytest.fixture(scope="session")
def cli_ckpt(generated_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint written by `proin fit -c conf/demo.yaml` (one training batch)."""
    from proin_pyg.cli import main

    run = tmp_path_factory.mktemp("fit")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(run)
        main(["fit", "-c", str(REPO / "conf" / "demo.yaml"), "--data.init_args.root", str(generated_root),
              *DEMO_ARGS, "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "1",
              "--trainer.limit_val_batches", "1", "--no_test_after_fit"])
    return run / "runs" / "demo" / "checkpoints" / "last.ckpt"
