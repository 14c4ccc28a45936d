"""Bad inputs become counted skips (or clear errors) naming the file at fault, never an aborted split.

Real samples of ../shared/data are copied into tmp roots and corrupted there.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from proin_pyg.data import Argoverse1Dataset, Argoverse2Dataset, ScenarioError, av1, build_av1_scene

PIT = ["3700", "3861"]  # forecasting_sample CSVs of city PIT
CSV_DTYPES = {"TIMESTAMP": "float64", "TRACK_ID": "str", "OBJECT_TYPE": "str", "X": "float64",
              "Y": "float64", "CITY_NAME": "str"}


@pytest.fixture()
def pit_root(tmp_path: Path, av1_root: Path) -> Path:
    """An AV1 root with two PIT sample CSVs as ``train`` and its own copy of the PIT map files."""
    root = tmp_path / "av1"
    (root / "train" / "data").mkdir(parents=True)
    for name in PIT:
        shutil.copy(av1_root / "forecasting_sample" / "data" / f"{name}.csv", root / "train" / "data")
    (root / "map_files").mkdir()
    for path in (av1_root / "map_files").glob("*PIT_10314*"):
        shutil.copy(path, root / "map_files")
    return root


@pytest.fixture()
def av2_root_tmp(tmp_path: Path, av2_root: Path) -> Path:
    """An AV2 root with 3 real train scenarios."""
    root = tmp_path / "av2"
    for folder in sorted((av2_root / "train").iterdir())[:3]:
        shutil.copytree(folder, root / "train" / folder.name)
    return root


def av1_dataset(root: Path, **kwargs) -> Argoverse1Dataset:
    return Argoverse1Dataset(root, "train", log=False, **kwargs)


def av2_dataset(root: Path, **kwargs) -> Argoverse2Dataset:
    return Argoverse2Dataset(root, "train", log=False, **kwargs)


def edit_csv(path: Path, edit) -> None:
    frame = pd.read_csv(path, dtype=CSV_DTYPES)
    edit(frame)
    frame.to_csv(path, index=False, float_format="%.17g")


def edit_parquet(folder: Path, edit) -> Path:
    path = next(folder.glob("scenario_*.parquet"))
    table = pq.read_table(path)
    pq.write_table(edit(table), path)
    return path


def skipped_problem(ds, name: str) -> str:
    assert name in ds.skipped, ds.skipped
    return ds.skipped[name]


# ---- values outside the float32 range (issue 14, item 4) ------------------------------------------


def test_av1_value_beyond_float32_is_a_counted_skip(pit_root: Path) -> None:
    path = pit_root / "train" / "data" / "3700.csv"

    def far(frame: pd.DataFrame) -> None:
        frame.loc[frame.OBJECT_TYPE == "OTHERS", "X"] = 1e39  # finite in float64, inf in float32

    edit_csv(path, far)
    with pytest.raises(ScenarioError, match="3700.csv: X/Y values outside the float32 range"):
        av1.read_av1_csv(path)
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3861"] and "float32" in skipped_problem(ds, "3700")


def test_av2_value_beyond_float32_is_a_counted_skip(av2_root_tmp: Path) -> None:
    folder = sorted((av2_root_tmp / "train").iterdir())[1]

    def far(table: pa.Table) -> pa.Table:
        x = table.column("position_x").to_numpy().copy()
        x[5] = -2e39
        return table.set_column(table.schema.get_field_index("position_x"), "position_x", pa.array(x))

    edit_parquet(folder, far)
    ds = av2_dataset(av2_root_tmp)
    assert len(ds) == 2 and "outside the float32 range" in skipped_problem(ds, folder.name)
    assert f"scenario_{folder.name}.parquet" in ds.skipped[folder.name]


def test_displacement_overflowing_float32_is_rejected(av1_root: Path, tmp_path: Path) -> None:
    """Each value fits float32 but a history displacement (3.3e38 - -3.3e38) does not."""
    path = tmp_path / "3700.csv"
    shutil.copy(av1_root / "forecasting_sample" / "data" / "3700.csv", path)
    frame = pd.read_csv(path, dtype=CSV_DTYPES)
    agent = frame.index[frame.OBJECT_TYPE == "AGENT"]
    frame.loc[agent[0], "X"], frame.loc[agent[1], "X"] = 3.3e38, -3.3e38
    frame.to_csv(path, index=False, float_format="%.17g")
    with pytest.raises(ScenarioError, match="3700.csv: .*overflow float32"):
        build_av1_scene(path, av1_root / "map_files")


def test_av1_map_coordinate_beyond_float32_names_the_map(pit_root: Path) -> None:
    xml = next((pit_root / "map_files").glob("*vector_map.xml"))
    text = xml.read_text()
    start = text.index(' x="') + 4
    xml.write_text(text[:start] + "1e39" + text[text.index('"', start):])
    ds = av1_dataset(pit_root)
    assert len(ds) == 0
    for name in PIT:
        assert f"{xml}: node coordinates outside the float32 range" in skipped_problem(ds, name)


def test_av2_map_coordinate_beyond_float32_names_the_map(av2_root_tmp: Path) -> None:
    folder = sorted((av2_root_tmp / "train").iterdir())[0]
    path = next(folder.glob("log_map_archive_*.json"))
    data = json.loads(path.read_text())
    next(iter(data["lane_segments"].values()))["left_lane_boundary"][0]["x"] = 1e39
    path.write_text(json.dumps(data))
    ds = av2_dataset(av2_root_tmp)
    assert len(ds) == 2
    assert skipped_problem(ds, folder.name).startswith(f"{path}: left boundary coordinates outside")


# ---- inputs that used to abort the whole split (item 8) --------------------------------------------


def test_av2_positions_stored_as_strings_are_skipped(av2_root_tmp: Path) -> None:
    folder = sorted((av2_root_tmp / "train").iterdir())[0]

    def as_strings(table: pa.Table) -> pa.Table:
        i = table.schema.get_field_index("position_x")
        return table.set_column(i, "position_x", table.column(i).cast(pa.string()))

    parquet = edit_parquet(folder, as_strings)
    ds = av2_dataset(av2_root_tmp)
    assert len(ds) == 2
    assert skipped_problem(ds, folder.name) == f"{parquet}: column position_x has type string, expected numbers"


def test_av2_float_timestep(av2_root_tmp: Path) -> None:
    """Whole-valued float timesteps read as the integers they are; fractional ones are a skip."""
    whole, fractional = sorted((av2_root_tmp / "train").iterdir())[:2]
    reference = av2_dataset(av2_root_tmp)[0]
    shutil.rmtree(av2_root_tmp / "processed")

    def as_float(shift: float):
        def edit(table: pa.Table) -> pa.Table:
            i = table.schema.get_field_index("timestep")
            values = table.column(i).to_numpy().astype(np.float64)
            values[-1] += shift
            return table.set_column(i, "timestep", pa.array(values))
        return edit

    edit_parquet(whole, as_float(0.0))
    parquet = edit_parquet(fractional, as_float(0.5))
    ds = av2_dataset(av2_root_tmp)
    assert ds.scenario_ids == [whole.name, sorted((av2_root_tmp / "train").iterdir())[2].name]
    assert skipped_problem(ds, fractional.name) == f"{parquet}: column timestep holds non-integer values"
    assert np.array_equal(ds[0]["agent"].x.numpy(), reference["agent"].x.numpy())


def test_av2_map_boundary_with_text_coordinate_is_skipped(av2_root_tmp: Path) -> None:
    folder = sorted((av2_root_tmp / "train").iterdir())[2]
    path = next(folder.glob("log_map_archive_*.json"))
    data = json.loads(path.read_text())
    next(iter(data["lane_segments"].values()))["right_lane_boundary"][1]["x"] = "abc"
    path.write_text(json.dumps(data))
    ds = av2_dataset(av2_root_tmp)
    assert len(ds) == 2
    assert skipped_problem(ds, folder.name).startswith(f"{path}: lane boundary coordinates that are not numbers")


@pytest.mark.parametrize("case", ["truncated_table", "text_table", "json_syntax", "json_list",
                                  "json_text_id"])
def test_av1_broken_bbox_files_are_skips_naming_the_map_file(pit_root: Path, case: str) -> None:
    maps = pit_root / "map_files"
    table, index = maps / "PIT_10314_halluc_bbox_table.npy", maps / "PIT_10314_tableidx_to_laneid_map.json"
    if case == "truncated_table":
        table.write_bytes(table.read_bytes()[:1000])
    elif case == "text_table":
        np.save(table, np.full((4952, 4), "a"))
    elif case == "json_syntax":
        index.write_text(index.read_text()[:-20])
    elif case == "json_list":
        index.write_text(json.dumps(list(json.loads(index.read_text()).values())))
    else:
        data = json.loads(index.read_text())
        data["0"] = "lane"
        index.write_text(json.dumps(data))
    broken = table if case.endswith("table") else index
    with pytest.raises(ScenarioError, match=f"^{broken}: ") as info:
        av1.load_city_map(maps, "PIT")
    assert info.value.kind == "map"
    ds = av1_dataset(pit_root)
    assert len(ds) == 0 and sorted(ds.skipped) == PIT
    assert all(problem.startswith(f"{broken}: ") for problem in ds.skipped.values())
    with pytest.raises(ScenarioError, match=f"3700.csv: {broken}: "):
        av1_dataset(pit_root, strict=True)


# ---- ids validated when the split is read (item 9) -----------------------------------------------


def test_av1_stems_that_are_not_unique_integers_are_skipped_before_any_work(pit_root: Path) -> None:
    data = pit_root / "train" / "data"
    for name in ("abc", "007", "7"):
        shutil.copy(data / "3700.csv", data / f"{name}.csv")
    with pytest.raises(ScenarioError, match="abc.csv: file name 'abc' is not an integer sequence id"):
        av1_dataset(pit_root, strict=True)
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3700", "3861"]
    assert sorted(ds.skipped) == ["007", "7", "abc"]
    for name in ("7", "007"):
        problem = ds.skipped[name]
        assert problem.startswith("sequence id 7 is named by several CSVs: ")
        assert sorted(problem.split(": ")[1].split(", ")) == ["007.csv", "7.csv"]
    assert len(ds.processing_stats["task_s"]) == 2  # the three were never read
    report = json.loads((Path(ds.processed_dir) / "skipped.json").read_text())
    assert report["count"] == 3


def test_av2_folder_not_matching_its_scenario_is_skipped(av2_root_tmp: Path) -> None:
    train = av2_root_tmp / "train"
    first, second, third = sorted(train.iterdir())
    renamed = second.rename(train / "renamed")  # folder name != the scenario id of its files
    copy = train / "0f000000-0000-0000-0000-000000000000"  # a copy of `first` under another id
    shutil.copytree(first, copy)
    inner = next(copy.glob("scenario_*.parquet"))
    inner = inner.rename(copy / f"scenario_{copy.name}.parquet")
    ds = av2_dataset(av2_root_tmp)
    assert ds.scenario_ids == [first.name, third.name]
    assert ds.skipped["renamed"] == (f"folder name does not match its scenario: expected "
                                     f"scenario_renamed.parquet, found ['scenario_{second.name}.parquet']")
    assert ds.skipped[copy.name] == f"{inner}: scenario_id '{first.name}' does not match the file name"
    assert len(ds.processing_stats["task_s"]) == 3  # the renamed folder was never read


def test_forecast_refuses_two_scenarios_with_one_name_before_loading(av1_root: Path, tmp_path: Path,
                                                                     capsys) -> None:
    from proin_pyg.forecast import main_forecast

    a, b = tmp_path / "a" / "3700.csv", tmp_path / "b" / "3700.csv"
    for path in (a, b):
        path.parent.mkdir()
        shutil.copy(av1_root / "forecasting_sample" / "data" / "3700.csv", path)
    with pytest.raises(SystemExit):
        main_forecast(["--ckpt", str(tmp_path / "missing.ckpt"), "--scenario", str(a), str(b),
                       "--map-dir", str(av1_root / "map_files"), "--out", str(tmp_path / "out")])
    assert f"two scenarios have the name '3700'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# ---- map identity in the folder hash, retried skips, cached map errors (item 5) --------------------


def test_map_contents_are_part_of_the_processed_folder_hash(pit_root: Path, tmp_path: Path) -> None:
    first = av1_dataset(pit_root)
    same = tmp_path / "same_maps"
    shutil.copytree(pit_root / "map_files", same)  # other folder, same contents: graphs reused
    again = av1_dataset(pit_root, map_dir=same)
    assert again.processed_dir == first.processed_dir and again.processing_stats == {}
    xml = next(same.glob("*vector_map.xml"))
    text = xml.read_text()
    start = text.index(' x="') + 4
    end = text.index('"', start)
    xml.write_text(text[:start] + str(float(text[start:end]) + 0.5) + text[end:])
    other = av1_dataset(pit_root, map_dir=same)
    assert other.processed_dir != first.processed_dir and other.processing_stats["processed"] == 2
    assert json.loads((Path(other.processed_dir) / "args.json").read_text())["maps"][xml.name] != \
        json.loads((Path(first.processed_dir) / "args.json").read_text())["maps"][xml.name]


def test_av1_skips_for_a_broken_map_are_retried_once_it_is_fixed(pit_root: Path) -> None:
    table = pit_root / "map_files" / "PIT_10314_halluc_bbox_table.npy"
    good = table.read_bytes()
    table.write_bytes(good[:1000])
    broken = av1_dataset(pit_root)
    assert len(broken) == 0
    report = json.loads((Path(broken.processed_dir) / "skipped.json").read_text())
    assert report["by_kind"] == {"map": 2} and report["causes"]["3700"]["file"] == str(table)
    table.write_bytes(good)
    fixed = av1_dataset(pit_root)
    assert fixed.scenario_ids == PIT and fixed.skipped == {}


def test_av2_skips_are_retried_when_the_file_at_fault_changed(av2_root_tmp: Path) -> None:
    folder = sorted((av2_root_tmp / "train").iterdir())[0]
    path = next(folder.glob("log_map_archive_*.json"))
    good = path.read_text()
    path.write_text(good[:100])
    assert len(av2_dataset(av2_root_tmp)) == 2
    again = av2_dataset(av2_root_tmp)
    assert len(again) == 2 and again.processing_stats == {}  # unchanged: stays skipped, not read again
    path.write_text(good)
    ds = av2_dataset(av2_root_tmp)
    assert len(ds) == 3 and ds.skipped == {} and ds.processing_stats["processed"] == 1
    assert json.loads((Path(ds.processed_dir) / "skipped.json").read_text())["count"] == 0


def test_av1_skip_of_a_bad_csv_is_retried_once_the_csv_is_fixed(pit_root: Path) -> None:
    path = pit_root / "train" / "data" / "3861.csv"
    good = path.read_bytes()
    path.write_text("TIMESTAMP,TRACK_ID\n1,x\n")
    assert av1_dataset(pit_root).scenario_ids == ["3700"]
    path.write_bytes(good)
    assert av1_dataset(pit_root).scenario_ids == PIT
    data = pit_root / "train" / "data"
    shutil.copy(data / "3700.csv", data / "03700.csv")  # a duplicate id: both skipped ...
    assert av1_dataset(pit_root).scenario_ids == ["3861"]
    (data / "03700.csv").unlink()  # ... until the duplicate is gone
    assert av1_dataset(pit_root).scenario_ids == PIT


def test_av1_csv_naming_a_city_without_map_is_retried_once_the_csv_is_fixed(pit_root: Path) -> None:
    path = pit_root / "train" / "data" / "3861.csv"
    good = path.read_bytes()
    edit_csv(path, lambda df: df.__setitem__("CITY_NAME", "NYC"))  # no NYC map: a skip of kind "map"
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3700"] and "NYC" in ds.skipped["3861"]
    assert av1_dataset(pit_root).scenario_ids == ["3700"]  # unchanged inputs: still skipped
    path.write_bytes(good)  # the CSV fixed, the map folder untouched
    assert av1_dataset(pit_root).scenario_ids == PIT


def test_a_broken_city_map_is_parsed_once_for_all_its_scenes(pit_root: Path, av1_root: Path,
                                                              monkeypatch) -> None:
    for name in ("1", "3", "11", "21", "25"):  # further PIT scenes
        shutil.copy(av1_root / "train" / "data" / f"{name}.csv", pit_root / "train" / "data")
    xml = next((pit_root / "map_files").glob("*vector_map.xml"))
    xml.write_bytes(xml.read_bytes()[:100_000])  # truncated: malformed XML
    calls: list[str] = []
    original = av1.parse_vector_map
    monkeypatch.setattr(av1, "parse_vector_map", lambda path: calls.append(path) or original(path))
    ds = av1_dataset(pit_root)
    assert len(ds.skipped) == 7 and len(calls) == 1
    assert all(problem.startswith(f"{xml}: malformed XML") for problem in ds.skipped.values())


# ---- AV1 ids and timing (issue 23 item 9) -----------------------------------------------------


def test_av1_stems_the_h5_cannot_hold_are_skipped_naming_them(pit_root: Path) -> None:
    """Stems beyond 2^53 collide in the float64 h5 column; a 251-digit stem is refused for its
    length (not as a bad folder), all before any scene is read."""
    data = pit_root / "train" / "data"
    long = "1" * 251
    for name in (str(2**53), str(2**53 + 1), "99999999999999999999", long):
        shutil.copy(data / "3700.csv", data / f"{name}.csv")
    with pytest.raises(ScenarioError, match=f"{2**53 + 1}.csv: sequence id {2**53 + 1} is beyond 2\\^53"):
        av1_dataset(pit_root, strict=True)
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3700", "3861", str(2**53)]
    assert sorted(ds.skipped) == sorted([str(2**53 + 1), "99999999999999999999", long])
    assert "251 digits" in ds.skipped[long] and "folder" not in ds.skipped[long]
    assert all("2^53" in p for p in ds.skipped.values())
    assert len(ds.processing_stats["task_s"]) == 3  # the refused three were never read


def _regrid(frame: pd.DataFrame, mapping) -> None:
    """Replace each distinct TIMESTAMP t (step i, in sorted order) by ``mapping(i, t0)``."""
    steps = {t: i for i, t in enumerate(sorted(frame.TIMESTAMP.unique()))}
    t0 = min(steps)
    frame["TIMESTAMP"] = [mapping(steps[t], t0) for t in frame.TIMESTAMP]


@pytest.mark.parametrize("case", ["one_second_apart", "gap_of_five_seconds"])
def test_av1_timestamps_off_the_10hz_grid_are_counted_skips(pit_root: Path, case: str) -> None:
    path = pit_root / "train" / "data" / "3700.csv"

    def edit(frame: pd.DataFrame) -> None:
        if case == "one_second_apart":
            _regrid(frame, lambda i, t0: t0 + 1.0 * i)
        else:  # two recordings joined: 5 s between the history and the future
            _regrid(frame, lambda i, t0: t0 + 0.1 * i + 5.0 * (i >= 20))
    edit_csv(path, edit)
    assert pd.read_csv(path).TIMESTAMP.nunique() == 50
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3861"]
    problem = skipped_problem(ds, "3700")
    assert "10 Hz" in problem
    with pytest.raises(ScenarioError, match=f"^{path}: .*10 Hz"):
        av1.read_av1_csv(path)


def test_av1_timestamp_jitter_of_the_real_data_is_accepted(pit_root: Path) -> None:
    """Real AV1 files are not on an exact grid: in argoverse1-3k, train/data/2464.csv has
    intervals ... 0.112, 0.010, 0.099, 0.193 ... (an extra frame, then a dropped one), and
    1001.csv steps of about 0.13 s; steps are ranks of the distinct timestamps (FORMATS.md A1.3)."""
    path = pit_root / "train" / "data" / "3700.csv"
    jitter = np.full(49, 0.1)
    jitter[44:47] = [0.01, 0.099, 0.193]
    times = np.concatenate([[0.0], np.cumsum(jitter * 1.3)])
    edit_csv(path, lambda frame: _regrid(frame, lambda i, t0: t0 + times[i]))
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3700", "3861"] and not ds.skipped


# ---- scene size caps (issue 23 item 8) ------------------------------------------------------------


def _sizes(pit_root: Path) -> dict[str, tuple[int, int]]:
    """(agents, lane nodes) of each PIT scene, built independently of the dataset."""
    out = {}
    for name in PIT:
        data = build_av1_scene(pit_root / "train" / "data" / f"{name}.csv", pit_root / "map_files")
        out[name] = (data["agent"].num_nodes, data["lane"].num_nodes)
    return out


def test_a_scene_beyond_the_agent_cap_is_a_skip_before_its_lane_graph(pit_root: Path,
                                                                      monkeypatch) -> None:
    import proin_pyg.data.scene_builder as scene

    sizes = _sizes(pit_root)
    small, big = sorted(PIT, key=lambda n: sizes[n][0])
    assert sizes[small][0] < sizes[big][0]
    built = []
    original = scene.build_lane_graph
    monkeypatch.setattr(scene, "build_lane_graph", lambda *a, **k: built.append(1) or original(*a, **k))
    ds = av1_dataset(pit_root, max_agents=sizes[small][0])
    assert ds.scenario_ids == [small] and len(built) == 1  # the big one's lane graph never built
    assert skipped_problem(ds, big) == (f"{sizes[big][0]} agents, above the cap "
                                        f"max_agents={sizes[small][0]}")
    report = json.loads((Path(ds.processed_dir) / "skipped.json").read_text())
    assert report["causes"][big]["kind"] == "limit"
    assert report["causes"][big]["file"] == str(pit_root / "train" / "data" / f"{big}.csv")
    with pytest.raises(ScenarioError, match=f"{big}.csv: {sizes[big][0]} agents, above the cap"):
        av1_dataset(pit_root, max_agents=sizes[small][0], strict=True)
    assert av1_dataset(pit_root).scenario_ids == PIT  # default caps: the skip is retried


def test_a_csv_with_thousands_of_agents_is_a_skip_with_the_default_caps(pit_root: Path) -> None:
    """Issue 23 item 8: 10,000 agents would need 97.6 M agent->agent edges."""
    path = pit_root / "train" / "data" / "3700.csv"

    def crowd(frame: pd.DataFrame) -> pd.DataFrame:
        last = sorted(frame.TIMESTAMP.unique())[19]
        focal = frame[(frame.OBJECT_TYPE == "AGENT") & (frame.TIMESTAMP == last)].iloc[0]
        rng = np.random.default_rng(0)
        extra = pd.DataFrame({"TIMESTAMP": last, "TRACK_ID": [f"crowd-{i}" for i in range(2500)],
                              "OBJECT_TYPE": "OTHERS", "X": focal.X + rng.uniform(-50, 50, 2500),
                              "Y": focal.Y + rng.uniform(-50, 50, 2500), "CITY_NAME": focal.CITY_NAME})
        return pd.concat([frame, extra], ignore_index=True)

    frame = crowd(pd.read_csv(path, dtype=CSV_DTYPES))
    frame.to_csv(path, index=False, float_format="%.17g")
    ds = av1_dataset(pit_root)
    assert ds.scenario_ids == ["3861"]
    problem = skipped_problem(ds, "3700")
    assert problem.endswith(" agents, above the cap max_agents=1000")
    at_t = frame[frame.TIMESTAMP == frame.TIMESTAMP.iloc[-1]].TRACK_ID.nunique()
    assert 2501 <= int(problem.split()[0]) <= at_t  # the crowd and the focal, kept at T


def test_caps_on_lane_nodes_and_relation_edges(pit_root: Path) -> None:
    sizes = _sizes(pit_root)
    small, big = sorted(PIT, key=lambda n: sizes[n][1])
    ds = av1_dataset(pit_root, max_lane_nodes=sizes[small][1])
    assert ds.scenario_ids == [small]
    assert skipped_problem(ds, big) == (f"{sizes[big][1]} lane nodes, above the cap "
                                        f"max_lane_nodes={sizes[small][1]}")
    ds = av1_dataset(pit_root, max_relation_edges=400)
    assert ds.scenario_ids == []
    assert all(" edges in relation (lane, " in p and "max_relation_edges=400" in p
               for p in ds.skipped.values())


def test_lowered_caps_apply_to_processed_scenes_without_rebuilding(pit_root: Path,
                                                                   monkeypatch) -> None:
    import proin_pyg.data.processing as processing

    sizes = _sizes(pit_root)
    small, big = sorted(PIT, key=lambda n: sizes[n][0])
    av1_dataset(pit_root)
    calls = []
    monkeypatch.setattr(processing, "process_one", lambda task: calls.append(task) or None)
    ds = av1_dataset(pit_root, max_agents=sizes[small][0])
    assert ds.scenario_ids == [small] and calls == []  # from the recorded sizes
    assert skipped_problem(ds, big).startswith(f"{sizes[big][0]} agents, above the cap")
    with pytest.raises(ScenarioError, match=f"{big}.csv: {sizes[big][0]} agents, above the cap"):
        av1_dataset(pit_root, max_agents=sizes[small][0], strict=True)
    assert av1_dataset(pit_root).scenario_ids == PIT and calls == []
