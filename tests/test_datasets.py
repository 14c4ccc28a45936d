"""Datasets, storage and data module on the real Argoverse samples (copied into tmp roots)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor
from torch_geometric.data import HeteroData
from torch_geometric.loader import DataLoader
from torch_geometric.transforms import Compose

import proin_pyg.data.processing as processing
import proin_pyg.data.storage as storage
import proin_pyg.files as files
from proin_pyg.data import (AV1_LANE_FEATURES, AddModeNodes, Argoverse1Dataset, Argoverse2Dataset,
                            InteractionGraph, ScenarioDataModule, ScenarioError, ScenarioGraph,
                            build_av1_scene, decode_scene, encode_scene, load_scene, save_scene)

from graphs import assert_graph_equal
from processed import ProcessedRoot

AV1_SAMPLE = ["2645", "3700", "3828", "3861", "4791"]


@pytest.fixture()
def av1_tmp(tmp_path: Path, av1_root: Path) -> Path:
    """A dataset root with the 5 official sample CSVs as split ``train`` (maps stay shared)."""
    data = tmp_path / "av1" / "train" / "data"
    data.mkdir(parents=True)
    for name in AV1_SAMPLE:
        shutil.copy(av1_root / "forecasting_sample" / "data" / f"{name}.csv", data)
    return tmp_path / "av1"


@pytest.fixture()
def av2_tmp(tmp_path: Path, av2_root: Path) -> Path:
    """A dataset root with 4 train, 2 val scenarios and the test scenario."""
    root = tmp_path / "av2"
    for split, count in (("train", 4), ("val", 2), ("test", 1)):
        for folder in sorted((av2_root / split).iterdir())[:count]:
            shutil.copytree(folder, root / split / folder.name)
    return root


def av1(root: Path, av1_root: Path, **kwargs) -> Argoverse1Dataset:
    kwargs.setdefault("log", False)
    return Argoverse1Dataset(root, "train", map_dir=av1_root / "map_files", **kwargs)


def count_calls(monkeypatch) -> list[str]:
    """Record the raw paths processed (serial processing calls the module-level function)."""
    calls: list[str] = []
    original = processing.process_one

    def spy(task):
        calls.append(Path(task[1]).stem)
        return original(task)

    monkeypatch.setattr(processing, "process_one", spy)
    return calls


def corrupt(root: Path, name: str = "9999") -> None:
    (root / "train" / "data" / f"{name}.csv").write_text("TIMESTAMP,TRACK_ID\n1,x\n")


# ---- processing -------------------------------------------------------------------------------


def test_av1_processing_order_and_attributes(av1_tmp: Path, av1_root: Path) -> None:
    ds = av1(av1_tmp, av1_root)
    assert len(ds) == 5 and ds.scenario_ids == AV1_SAMPLE
    assert [ds[i].scenario_id for i in range(5)] == AV1_SAMPLE
    assert Path(ds.processed_dir).parent == av1_tmp / "processed"
    assert Path(ds.processed_dir).name.startswith("train-")
    assert sorted(p.name for p in Path(ds.processed_dir).glob("*.scene")) == \
        sorted(f"{n}.scene" for n in AV1_SAMPLE)
    assert ds.lane_feature_names == AV1_LANE_FEATURES and ds.num_hist == 20 and ds.num_future == 30
    assert ds.agent_types == ["AV", "AGENT", "OTHERS"]
    scene = ds[0]
    assert isinstance(scene, ScenarioGraph) and scene["agent"].x.shape[1:] == (20, 3)
    assert ("lane", "pre_4", "lane") in scene.edge_types
    other = av1(av1_tmp, av1_root, dilations=(1, 2))
    assert other.processed_dir != ds.processed_dir  # preprocessing args hashed into the folder
    assert ("lane", "pre_4", "lane") not in other[0].edge_types


def test_processed_folder_names_are_those_of_earlier_versions(tmp_path: Path, av1_root: Path,
                                                              av2_root: Path) -> None:
    """Moving code between modules (issue 27) keeps every processed folder's name: the hashes
    below are those the code before the move gave, with and without pickled pre_transforms (whose
    class paths are part of the hash)."""
    from proin_pyg.data import RandomHistoryMask

    data = tmp_path / "av1" / "train" / "data"
    data.mkdir(parents=True)
    shutil.copy(av1_root / "forecasting_sample" / "data" / "2645.csv", data)
    folder = sorted((av2_root / "train").iterdir())[0]
    shutil.copytree(folder, tmp_path / "av2" / "train" / folder.name)
    pre = Compose([RandomHistoryMask(0.0), InteractionGraph(), AddModeNodes(6)])
    assert Path(av1(tmp_path / "av1", av1_root).processed_dir).name == "train-5299db8ece"
    assert Path(av1(tmp_path / "av1", av1_root, pre_transform=pre).processed_dir).name == "train-d3acd95e84"
    av2 = tmp_path / "av2"
    assert Path(Argoverse2Dataset(av2, "train", log=False).processed_dir).name == "train-50e0c029bd"
    assert Path(Argoverse2Dataset(av2, "train", log=False, pre_transform=InteractionGraph()
                                  ).processed_dir).name == "train-15d9aaaccd"


def test_resumable(av1_tmp: Path, av1_root: Path, monkeypatch) -> None:
    av1(av1_tmp, av1_root)
    calls = count_calls(monkeypatch)
    ds = av1(av1_tmp, av1_root)
    assert calls == [] and len(ds) == 5
    (Path(ds.processed_dir) / "3828.scene").unlink()
    ds = av1(av1_tmp, av1_root)
    assert calls == ["3828"] and len(ds) == 5


def test_subset(av1_tmp: Path, av1_root: Path) -> None:
    ds = av1(av1_tmp, av1_root, subset=2)
    assert ds.scenario_ids == AV1_SAMPLE[:2]
    assert len(list(Path(ds.processed_dir).glob("*.scene"))) == 2


def test_parallel_equals_serial(av2_tmp: Path) -> None:
    serial = Argoverse2Dataset(av2_tmp, "train", log=False)
    files = {p.name: p.read_bytes() for p in Path(serial.processed_dir).glob("*.scene")}
    parallel = Argoverse2Dataset(av2_tmp, "train", num_workers=2, force_reload=True, log=False)
    assert {p.name: p.read_bytes() for p in Path(parallel.processed_dir).glob("*.scene")} == files
    assert len(parallel) == 4 and parallel.scenario_ids == sorted(parallel.scenario_ids)


def test_av2_splits(av2_tmp: Path) -> None:
    test = Argoverse2Dataset(av2_tmp, "test", log=False)
    scene = test[0]
    assert scene["agent"].x.shape[1:] == (50, 3) and scene["agent"].y.shape[1:] == (60, 2)
    assert not scene["agent"].y_valid.any()
    val = Argoverse2Dataset(av2_tmp, "val", log=False)
    assert len(val) == 2 and ("lane", "suc_8", "lane") in val[0].edge_types


# ---- atomicity -------------------------------------------------------------------------------


def test_atomic_write_failure_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(storage.os, "replace", boom)
    with pytest.raises(OSError):
        storage.atomic_write_bytes(tmp_path / "a.scene", b"x" * 1000)
    assert list(tmp_path.iterdir()) == []


def test_crash_mid_processing_then_resume(av1_tmp: Path, av1_root: Path, monkeypatch) -> None:
    written: list[str] = []
    original = storage.atomic_write_bytes

    def crash_on_third(path, payload):
        if len(written) == 2:  # write half a file, then die as a killed process would
            with open(temporary_of(Path(path), dead_pid()), "wb") as f:
                f.write(payload[: len(payload) // 2])
            raise KeyboardInterrupt
        written.append(Path(path).name)
        original(path, payload)

    monkeypatch.setattr(storage, "atomic_write_bytes", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        av1(av1_tmp, av1_root)
    out = next((av1_tmp / "processed").iterdir())
    assert sorted(p.name for p in out.glob("*.scene")) == sorted(written)
    assert any(p.name.startswith(storage.TEMP_PREFIX) for p in out.iterdir())
    monkeypatch.setattr(storage, "atomic_write_bytes", original)
    calls = count_calls(monkeypatch)
    ds = av1(av1_tmp, av1_root)
    assert sorted(calls) == sorted(set(AV1_SAMPLE) - {Path(n).stem for n in written})
    assert not any(p.name.startswith(storage.TEMP_PREFIX) for p in out.iterdir())
    assert [ds[i].scenario_id for i in range(len(ds))] == AV1_SAMPLE


def dead_pid() -> int:
    """The pid of a process that has exited (reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def temporary_of(dest: Path, pid: int) -> Path:
    """A temporary name as :func:`proin_pyg.files.atomic_path` gives it, for writer ``pid``."""
    return dest.with_name(f"{files.TEMP_PREFIX}{dest.name}.{files._HOST}.{pid}.0123abcd")


def test_a_running_processs_temporaries_survive_a_second_start(av1_tmp: Path, av1_root: Path) -> None:
    """Two processes on one root: the second start removes only temporaries of dead writers."""
    ds = av1(av1_tmp, av1_root)
    out = Path(ds.processed_dir)
    (out / "3828.scene").unlink()
    with subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) as running:
        try:
            alive = temporary_of(out / "9.scene", running.pid)
            gone = temporary_of(out / "8.scene", dead_pid())
            alive.write_bytes(b"in flight"), gone.write_bytes(b"left by a kill")
            ds = av1(av1_tmp, av1_root)  # processes 3828 again
            assert alive.read_bytes() == b"in flight" and not gone.exists()
            assert [ds[i].scenario_id for i in range(len(ds))] == AV1_SAMPLE
        finally:
            running.kill()


def test_fsync_before_rename_and_umask_mode(tmp_path: Path, monkeypatch) -> None:
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append("replace"), real_replace(a, b))[1])
    old = os.umask(0o027)
    try:
        storage.save_scene(build_toy_scene(), tmp_path / "a.scene")
    finally:
        os.umask(old)
    assert events == ["fsync", "replace"]
    assert (tmp_path / "a.scene").stat().st_mode & 0o777 == 0o640  # 0o666 & ~umask, not mkstemp's 0o600


def build_toy_scene() -> HeteroData:
    data = HeteroData()
    data["agent"].x = torch.arange(12, dtype=torch.float32).reshape(2, 2, 3)
    data.scenario_id = "toy"
    return data


@pytest.mark.parametrize("damage", ["empty", "truncated", "bit-flip", "appended"])
def test_corrupt_processed_file_is_named_and_rebuilt(av1_tmp: Path, av1_root: Path, damage: str,
                                                      caplog) -> None:
    ds = av1(av1_tmp, av1_root)
    path = Path(ds.processed_dir) / "3828.scene"
    good = path.read_bytes()
    expected = ds.get(2)
    bad = {"empty": b"", "truncated": good[: len(good) // 2], "appended": good + b"\0" * 8,
           "bit-flip": good[:-100] + bytes([good[-100] ^ 0x10]) + good[-99:]}[damage]
    path.write_bytes(bad)
    with pytest.raises(storage.CorruptSceneError, match="3828.scene"):
        load_scene(path)
    with caplog.at_level("WARNING", logger="proin_pyg.data.datasets"):
        again = av1(av1_tmp, av1_root)[2]
    assert again.scenario_id == "3828" and "3828.scene" in caplog.text and "rebuilding" in caplog.text
    assert_graph_equal(load_scene(path), expected)  # rebuilt on disk
    assert path.read_bytes() == good


def test_corrupt_file_whose_raw_input_broke_names_both(av1_tmp: Path, av1_root: Path) -> None:
    ds = av1(av1_tmp, av1_root)
    (Path(ds.processed_dir) / "3828.scene").write_bytes(b"PSG2")
    corrupt(av1_tmp, "3828")
    with pytest.raises(RuntimeError, match=r"3828\.scene.*3828\.csv"):
        ds[2]


def test_old_storage_format_is_not_read(av1_tmp: Path, av1_root: Path) -> None:
    """A format-1 file is reported as such; the format bump gives a new processed folder."""
    with pytest.raises(storage.CorruptSceneError, match="older storage format"):
        decode_scene(b"PSG1" + b"\0" * 16, path="x.scene")
    assert av1(av1_tmp, av1_root).config()["storage"] == 2


# ---- bad inputs --------------------------------------------------------------------------------


def test_skipped_non_strict(av1_tmp: Path, av1_root: Path, capsys) -> None:
    corrupt(av1_tmp)
    ds = av1(av1_tmp, av1_root, log=True)
    assert ds.scenario_ids == AV1_SAMPLE and list(ds.skipped) == ["9999"]
    report = json.loads((Path(ds.processed_dir) / "skipped.json").read_text())
    assert report["count"] == 1 and list(report["files"]) == ["9999"]
    assert sum(report["by_reason"].values()) == 1
    assert "skipped 1 of 6" in capsys.readouterr().err
    again = av1(av1_tmp, av1_root)  # recorded: not retried, still excluded
    assert again.scenario_ids == AV1_SAMPLE


def test_skipped_strict(av1_tmp: Path, av1_root: Path) -> None:
    corrupt(av1_tmp)
    with pytest.raises(ScenarioError, match="9999.csv"):
        av1(av1_tmp, av1_root, strict=True)
    av1(av1_tmp, av1_root)  # non-strict run records it ...
    with pytest.raises(ScenarioError, match="9999.csv"):
        av1(av1_tmp, av1_root, strict=True)  # ... and strict retries it


def test_missing_root_explains_download(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="forecasting_train_v1.1.tar.gz") as info:
        Argoverse1Dataset(tmp_path / "nothing", "train")
    assert "hd_maps.tar.gz" in str(info.value) and "train/data/*.csv" in str(info.value)
    (tmp_path / "av1" / "train").mkdir(parents=True)  # wrong layout: no data/ folder
    with pytest.raises(FileNotFoundError, match="data"):
        Argoverse1Dataset(tmp_path / "av1", "train")
    with pytest.raises(FileNotFoundError, match="Argoverse 2") as info:
        Argoverse2Dataset(tmp_path / "nothing", "train")
    assert "scenario_<scenario_id>.parquet" in str(info.value)


# ---- storage ----------------------------------------------------------------------------------


def test_storage_round_trip_real(av1_root: Path, av2_tmp: Path, tmp_path: Path) -> None:
    scenes = [build_av1_scene(av1_root / "forecasting_sample" / "data" / f"{n}.csv",
                              av1_root / "map_files") for n in AV1_SAMPLE[:3]]
    from proin_pyg.data import build_av2_scene

    scenes += [build_av2_scene(p) for p in sorted((av2_tmp / "train").iterdir())[:2]]
    scenes += [build_av2_scene(next((av2_tmp / "test").iterdir()))]
    for scene in scenes:
        for variant in (scene, InteractionGraph()(scene)):
            assert_graph_equal(decode_scene(encode_scene(variant)), variant)
        nbytes = save_scene(scene, tmp_path / "s.scene")
        assert nbytes == os.path.getsize(tmp_path / "s.scene")
        assert_graph_equal(load_scene(tmp_path / "s.scene"), scene)
    av1_sizes = [len(encode_scene(s)) for s in scenes[:3]]
    assert max(av1_sizes) < 50_000, av1_sizes


def test_storage_fallbacks_exact(av1_root: Path) -> None:
    """Values that break the compact codecs' assumptions still round-trip exactly."""
    scene = build_av1_scene(av1_root / "forecasting_sample" / "data" / "2645.csv", av1_root / "map_files")
    odd = scene.clone()
    odd["lane"].x[3, 5] = 0.5  # non-binary attribute
    odd["lane"].pos = odd["lane"].pos + 1  # pos != (Cx, Cy)
    odd["lane"].lane_id[4] = -7  # ids not constant along a lane
    index = odd["lane", "suc_1", "lane"].edge_index
    odd["lane", "suc_1", "lane"].edge_index = index[:, torch.randperm(index.size(1))]
    odd["agent"].x[0, 0, 2] = 0.25  # non-binary valid flag
    odd["agent"].y = torch.zeros_like(odd["agent"].y)
    odd["agent"].extra = torch.tensor([70000, -3], dtype=torch.int32)
    odd.note = ("a", 1)
    assert_graph_equal(decode_scene(encode_scene(odd)), odd)
    with pytest.raises(TypeError):
        bad = scene.clone()
        bad.obj = object()
        encode_scene(bad)


# ---- batching / data module -------------------------------------------------------------------


def test_batching_invariance(av1_processed: ProcessedRoot) -> None:
    ds = av1_processed.dataset("forecasting_sample", transform=Compose([InteractionGraph(), AddModeNodes()]))
    loader = DataLoader(ds, batch_size=3, shuffle=False)
    seen = 0
    for batch in loader:
        for i in range(batch.num_graphs):
            alone = ds[seen]
            part = batch.get_example(i)
            assert part.scenario_id == alone.scenario_id
            for store in alone.stores:
                key = store._key
                other = part[key] if key is not None else part
                for name, value in store.items():
                    if isinstance(value, Tensor):
                        assert torch.equal(other[name], value), (key, name)
            seen += 1
    assert seen == len(ds)
    batch = next(iter(loader))
    offsets = batch["agent"].ptr[:-1].repeat_interleave(torch.tensor(
        [ds[i]["mode"].num_nodes for i in range(3)]))
    expected = torch.cat([ds[i]["mode"].agent_index for i in range(3)]) + offsets
    assert torch.equal(batch["mode"].agent_index, expected)


_NEW_DATASET = """
from proin_pyg.data import Argoverse2Dataset


class TaggedDataset(Argoverse2Dataset):
    def __init__(self, root, split, tag: str = "", **kwargs):
        self.tag = tag
        super().__init__(root, split, **kwargs)
"""


def test_datamodule_passes_dataset_kwargs_to_a_new_dataset_class(av2_tmp: Path, tmp_path: Path,
                                                                 monkeypatch) -> None:
    """Issue 27: a new dataset is a dataset class (here one file) and a config; the data module
    passes ``dataset_kwargs`` through without knowing the class."""
    (tmp_path / "my_dataset.py").write_text(_NEW_DATASET)
    monkeypatch.syspath_prepend(str(tmp_path))
    dm = ScenarioDataModule(dataset_class="my_dataset.TaggedDataset", root=str(av2_tmp), batch_size=2,
                            train_split=None, test_split=None, dataset_kwargs={"tag": "mine"})
    dm.setup("validate")
    assert dm.dataset("val").tag == "mine" and len(dm.dataset("val")) == 2


def test_datamodule_checks_dataset_kwargs_against_the_class(av1_root: Path) -> None:
    maps = str(av1_root / "map_files")
    kwargs = ScenarioDataModule(dataset_class="av1", dataset_kwargs={"map_dir": maps}
                                )._dataset_kwargs("train", None, None)
    assert kwargs["map_dir"] == maps and kwargs["root"] == "data/argoverse1"
    assert ScenarioDataModule(dataset_class="av1", map_dir=maps)._dataset_kwargs("train", None, None
                                                                               )["map_dir"] == maps
    assert ScenarioDataModule(dataset_class="av1")._dataset_kwargs("train", None, None)["map_dir"] is None
    # map_dir names AV1's map folder: another dataset class ignores it, as before
    assert "map_dir" not in ScenarioDataModule(dataset_class="av2", map_dir=maps
                                               )._dataset_kwargs("train", None, None)
    with pytest.raises(ValueError, match="dataset_kwargs.bogus: Argoverse2Dataset takes no argument"):
        ScenarioDataModule(dataset_class="av2", dataset_kwargs={"bogus": 1})
    with pytest.raises(ValueError, match="dataset_kwargs.crop: the data module sets crop itself"):
        ScenarioDataModule(dataset_class="av2", dataset_kwargs={"crop": 50.0})
    with pytest.raises(ValueError, match="disagree: set it once"):
        ScenarioDataModule(dataset_class="av1", map_dir=maps, dataset_kwargs={"map_dir": "/elsewhere"})


def test_datamodule(av2_tmp: Path) -> None:
    dm = ScenarioDataModule(dataset_class="Argoverse2Dataset", root=str(av2_tmp), batch_size=2,
                            train_subset=3, num_modes=6, flip_p=1.0, mask_p=1.0)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch.num_graphs == 2
    assert batch["mode"].num_nodes == 6 * batch["agent"].num_nodes
    assert len(dm.dataset("train")) == 3 and len(dm.dataset("val")) == 2
    val = next(iter(dm.val_dataloader()))
    # augmentation is train-only: a val scene equals its un-augmented processed scene
    plain = Argoverse2Dataset(av2_tmp, "val", log=False)[0]  # (keep the graph: stores hold weakrefs)
    assert torch.equal(val["agent"].pos[: plain["agent"].num_nodes], plain["agent"].pos)
    assert next(iter(dm.predict_dataloader()))["agent"].y_valid.any().item() is False


def test_datamodule_worker_loader(av2_tmp: Path) -> None:
    dm = ScenarioDataModule(dataset_class="av2", root=str(av2_tmp), batch_size=2, num_workers=1,
                            train_split=None, test_split=None)
    dm.setup("validate")
    batches = list(dm.val_dataloader())
    assert sum(b.num_graphs for b in batches) == 2


# ---- collation --------------------------------------------------------------------------------


def assert_batches_equal(ours, pyg) -> None:
    """Same class, stores, attributes (values and dtypes), slices and increments."""
    assert type(ours) is type(pyg) and ours.num_graphs == pyg.num_graphs
    assert [s._key for s in ours.stores] == [s._key for s in pyg.stores]

    def same(a, b, where: str) -> None:
        if isinstance(b, Tensor):
            assert isinstance(a, Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
        elif isinstance(b, dict):
            assert a.keys() == b.keys(), where
            for k in b:
                same(a[k], b[k], f"{where}.{k}")
        else:
            assert a == b, where

    for s_ours, s_pyg in zip(ours.stores, pyg.stores):
        assert list(s_ours.keys()) == list(s_pyg.keys()), s_pyg._key
        for name in s_pyg.keys():
            same(s_ours[name], s_pyg[name], f"{s_pyg._key}.{name}")
    same(ours._slice_dict, pyg._slice_dict, "slices")
    same(ours._inc_dict, pyg._inc_dict, "increments")


@pytest.mark.parametrize("transform", [
    InteractionGraph(), InteractionGraph(lane_edge_attr=True),
    Compose([InteractionGraph(), AddModeNodes()]),
    Compose([InteractionGraph(), AddModeNodes(lane_mode_edges=True)])], ids=repr)
def test_collate_scenes_equals_pyg_batching(av1_processed: ProcessedRoot, av2_processed: ProcessedRoot,
                                            transform) -> None:
    from torch_geometric.data import Batch

    from proin_pyg.data import collate_scenes

    for ds in (av1_processed.dataset("forecasting_sample", transform=transform),
               av2_processed.dataset("train", transform=transform, subset=4)):
        scenes = [ds[i] for i in range(len(ds))]
        batch = collate_scenes(scenes)
        assert_batches_equal(batch, Batch.from_data_list(scenes))
        # offsets by hand: scene 1's lane->agent edges shifted by scene 0's lane and agent counts
        l2a = ("lane", "to", "agent")
        n0 = scenes[0][l2a].edge_index.size(1)
        shift = torch.tensor([[scenes[0]["lane"].num_nodes], [scenes[0]["agent"].num_nodes]])
        assert torch.equal(batch[l2a].edge_index[:, n0:n0 + scenes[1][l2a].edge_index.size(1)],
                           scenes[1][l2a].edge_index + shift)
        for i, scene in enumerate(scenes):
            part = batch.get_example(i)
            for store in scene.stores:
                other = part[store._key] if store._key is not None else part
                for name, value in store.items():
                    if isinstance(value, Tensor):
                        assert torch.equal(other[name], value), (store._key, name)
    plain = [HeteroData(agent={"x": torch.full((2, 1), float(i))}) for i in range(2)]
    assert_batches_equal(collate_scenes(plain), Batch.from_data_list(plain))  # no increment rule


@pytest.mark.parametrize("grad", [False, True])  # numpy path; torch path (kept for other devices)
def test_collate_increments_by_hand(grad: bool) -> None:
    from proin_pyg.data.collate import _add_increments

    sizes = np.array([2, 0, 3])
    value = torch.zeros(2, 5, requires_grad=grad) * 1  # [rows, total], edge_index-like layout
    _add_increments(value, torch.tensor([[0, 0], [10, 1], [20, 2]]), sizes, dim=1)
    assert value.tolist() == [[0, 0, 20, 20, 20], [0, 0, 2, 2, 2]]
    rows_first = torch.zeros(5, 2, requires_grad=grad) * 1  # [total, rows]
    _add_increments(rows_first, torch.tensor([[0, 0], [10, 1], [20, 2]]), sizes, dim=0)
    assert rows_first.tolist() == [[0, 0], [0, 0], [20, 2], [20, 2], [20, 2]]
    scalar = torch.ones(5, 3, requires_grad=grad) * 1  # [total, C], one increment per item
    _add_increments(scalar, torch.tensor([0, 7, 5]), sizes, dim=0)
    assert scalar[:, 0].tolist() == [1, 1, 6, 6, 6] and scalar[:, 2].tolist() == [1, 1, 6, 6, 6]


def test_collate_scenes_in_worker_processes(av2_processed: ProcessedRoot) -> None:
    """Through the data module's loader with a worker (concatenation into shared memory)."""
    from torch_geometric.data import Batch

    dm = ScenarioDataModule(dataset_class="av2", root=str(av2_processed.root), batch_size=4, num_workers=1,
                            train_split=None, test_split=None, val_split="train")
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    ds = dm.dataset("val")
    assert_batches_equal(batch, Batch.from_data_list([ds[i] for i in range(4)]))


# ---- stale caches (issue 23 item 7) -------------------------------------------------------------


def _shift_csv(path: Path, dx: float) -> None:
    """Move every X of an AV1 CSV by ``dx`` (same rows, other content)."""
    import pandas as pd

    frame = pd.read_csv(path, dtype={"TRACK_ID": str, "OBJECT_TYPE": str, "CITY_NAME": str})
    frame["X"] += dx
    frame.to_csv(path, index=False, float_format="%.17g")


def test_an_edited_csv_is_rebuilt_on_open(av1_tmp: Path, av1_root: Path, monkeypatch) -> None:
    ds = av1(av1_tmp, av1_root)
    before = ds[ds.scenario_ids.index("3700")]
    csv = av1_tmp / "train" / "data" / "3700.csv"
    _shift_csv(csv, 0.5)
    calls = count_calls(monkeypatch)
    ds = av1(av1_tmp, av1_root)
    assert calls == ["3700"]  # only the edited one, from its stamp (no rehash of the others)
    after = ds[ds.scenario_ids.index("3700")]
    assert torch.allclose(after.origin, before.origin + torch.tensor([[0.5, 0.0]]))
    assert_graph_equal(after, build_av1_scene(csv, av1_root / "map_files"))
    assert av1(av1_tmp, av1_root) is not None and calls == ["3700"]  # then up to date


def test_a_csv_replaced_by_one_of_the_same_size_is_rebuilt(av1_tmp: Path, av1_root: Path,
                                                           monkeypatch) -> None:
    av1(av1_tmp, av1_root)
    csv = av1_tmp / "train" / "data" / "3700.csv"
    st = csv.stat()
    text = csv.read_text().replace("OTHERS", "OTHERZ", 1).replace("OTHERZ", "OTHERS", 1)
    csv.write_text(text)  # same bytes, new mtime
    os.utime(csv, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    calls = count_calls(monkeypatch)
    av1(av1_tmp, av1_root)
    assert calls == ["3700"]


def test_an_edited_av2_map_json_is_rebuilt(av2_tmp: Path, monkeypatch) -> None:
    ds = Argoverse2Dataset(av2_tmp, "train", log=False)
    folder = Path(ds.raw_path(1))
    map_json = next(folder.glob("log_map_archive_*.json"))
    doc = json.loads(map_json.read_text())
    first = next(iter(doc["lane_segments"].values()))
    first["is_intersection"] = not first["is_intersection"]
    map_json.write_text(json.dumps(doc))
    calls = count_calls(monkeypatch)
    Argoverse2Dataset(av2_tmp, "train", log=False)
    assert calls == [folder.name]


def test_pre_transforms_with_equal_reprs_get_their_own_folders(av1_tmp: Path, av1_root: Path) -> None:
    from torch_geometric.transforms import ToUndirected

    assert repr(ToUndirected(merge=True)) == repr(ToUndirected(merge=False))
    merged = av1(av1_tmp, av1_root, subset=1, pre_transform=ToUndirected(merge=True))
    split = av1(av1_tmp, av1_root, subset=1, pre_transform=ToUndirected(merge=False))
    assert merged.processed_dir != split.processed_dir
    assert ("lane", "rev_pre_1", "lane") in split[0].edge_types
    assert ("lane", "rev_pre_1", "lane") not in merged[0].edge_types
    again = av1(av1_tmp, av1_root, subset=1, pre_transform=ToUndirected(merge=False))
    assert again.processed_dir == split.processed_dir


class Scale:
    """A pre_transform with the default ``object.__repr__`` (it holds an address)."""

    def __init__(self, factor: float) -> None:
        self.factor = factor

    def __call__(self, data):
        data["lane"].x = data["lane"].x * self.factor
        return data


def test_a_pre_transform_with_the_default_repr_is_keyed_by_its_settings(av1_tmp: Path,
                                                                         av1_root: Path) -> None:
    one = av1(av1_tmp, av1_root, subset=1, pre_transform=Scale(2.0))
    two = av1(av1_tmp, av1_root, subset=1, pre_transform=Scale(2.0))  # another instance, address
    three = av1(av1_tmp, av1_root, subset=1, pre_transform=Scale(3.0))
    assert one.processed_dir == two.processed_dir != three.processed_dir


def test_a_lambda_pre_transform_is_refused(av1_tmp: Path, av1_root: Path) -> None:
    with pytest.raises(ValueError, match="pre_transform <function .*<lambda>.* cannot identify "
                                         "its processed folder"):
        av1(av1_tmp, av1_root, subset=1, pre_transform=lambda data: data)
    assert not (av1_tmp / "processed").exists()


# ---- processing faults and messages (issue 23 items 11, 12) ---------------------------------------


def test_a_read_only_root_says_to_set_processed_root(av1_tmp: Path, av1_root: Path,
                                                     monkeypatch) -> None:
    import errno

    mkdir = Path.mkdir

    def read_only(self, *args, **kwargs):
        if str(self).startswith(str(av1_tmp)):
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", read_only)
    with pytest.raises(PermissionError, match=r"processed/train-\w+: cannot write the processed "
                                              r"scenes there \(Read-only file system\): set "
                                              r"processed_root"):
        av1(av1_tmp, av1_root)


def test_disk_full_names_the_path_and_the_bytes_needed(av1_tmp: Path, av1_root: Path,
                                                       monkeypatch) -> None:
    import errno

    written = []
    original = files.atomic_write_bytes

    def full(path, data):
        if str(path).endswith(".scene") and len(written) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        written.append(len(data))
        return original(path, data)

    monkeypatch.setattr(storage, "atomic_write_bytes", full)
    with pytest.raises(OSError, match=r"no space left on the device of .*/processed/train-\w+/"
                                      r"3828\.scene to write \d+ bytes; about \d+ more bytes for "
                                      r"the 3 scenes left") as info:
        av1(av1_tmp, av1_root)
    assert info.value.errno == errno.ENOSPC
    need = int(str(info.value).split("about ")[1].split(" ")[0])
    assert need == pytest.approx(sum(written) / 2 * 3, rel=0.01)


def test_force_reload_on_a_linked_processed_folder_is_refused(av1_tmp: Path, av1_root: Path,
                                                              tmp_path: Path) -> None:
    ds = av1(av1_tmp, av1_root)
    folder = Path(ds.processed_dir)
    target = tmp_path / "elsewhere"
    folder.rename(target)
    folder.symlink_to(target)
    with pytest.raises(ValueError, match=f"^{folder} is a link to {target}: force_reload does not "
                                         "delete through a link"):
        av1(av1_tmp, av1_root, force_reload=True)
    assert len(list(target.glob("*.scene"))) == 5
    assert len(av1(av1_tmp, av1_root)) == 5  # without force_reload the link is used


def test_a_rerun_says_how_many_inputs_were_skipped_earlier(av1_tmp: Path, av1_root: Path,
                                                           capsys) -> None:
    corrupt(av1_tmp)
    corrupt(av1_tmp, "9998")
    av1(av1_tmp, av1_root, log=True)
    capsys.readouterr()
    ds = av1(av1_tmp, av1_root, log=True)
    err = capsys.readouterr().err
    assert f"2 inputs skipped earlier ({Path(ds.processed_dir) / 'skipped.json'})" in err
