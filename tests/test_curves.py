"""``proin curve``: validation metrics per epoch from a run's CSV logs, and where a curve settles."""
from __future__ import annotations

from pathlib import Path

import pytest

from proin_pyg.curves import format_curves, main, read_curve, settling_epoch

HEADER = "epoch,stage,step,train_loss,val_minFDE_6,val_brier_minFDE_6\n"


def _log(run: Path, version: int, rows: list[str]) -> None:
    folder = run / "logs" / f"version_{version}"
    folder.mkdir(parents=True)
    (folder / "metrics.csv").write_text(HEADER + "".join(r + "\n" for r in rows))


def test_a_resumed_run_reads_as_one_curve_later_versions_winning(tmp_path: Path) -> None:
    run = tmp_path / "full" / "seed0"
    # version 0: epochs 0 and 1 (a training row between them), killed during epoch 2
    _log(run, 0, ["0,1,49,3.1,,", "0,1,99,,4.0,4.6", "1,1,199,,3.5,4.1"])
    # version 1 resumed from epoch 1's checkpoint: repeats epoch 1's validation, then epoch 2
    _log(run, 1, ["1,1,199,,3.4,4.0", "2,2,299,,3.2,3.8"])
    curve = read_curve(run)
    assert sorted(curve) == [0, 1, 2]
    assert curve[1] == {"val_minFDE_6": 3.4, "val_brier_minFDE_6": 4.0}
    assert curve[0]["val_minFDE_6"] == 4.0 and curve[2]["val_brier_minFDE_6"] == 3.8


def test_version_10_comes_after_version_9(tmp_path: Path) -> None:
    run = tmp_path / "r"
    _log(run, 9, ["0,1,9,,5.0,5.0"])
    _log(run, 10, ["0,1,9,,4.0,4.0"])
    assert read_curve(run)[0]["val_minFDE_6"] == 4.0


@pytest.mark.parametrize("values, within, expected", [
    ({0: 5.0, 1: 3.0, 2: 2.96, 3: 2.93, 4: 2.90}, 0.05, 3),   # epoch 2 lies 0.06 from the final value
    ({0: 5.0, 1: 3.0, 2: 2.94, 3: 2.93, 4: 2.90}, 0.05, 2),   # 0.04, 0.03, 0 all within
    ({0: 3.0, 1: 2.9, 2: 3.5, 3: 2.91}, 0.05, 3),             # a late bump restarts the count
    ({0: 2.9}, 0.05, 0),
    ({}, 0.05, None),
])
def test_settling_epoch_by_hand(values: dict[int, float], within: float, expected: int | None) -> None:
    assert settling_epoch(values, within) == expected


def test_nan_never_counts_as_settled() -> None:
    assert settling_epoch({0: 3.0, 1: float("nan"), 2: 3.0}, 0.05) == 2


def test_the_table_and_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "curve" / "seed0", tmp_path / "offsets" / "seed0"
    _log(a, 0, ["0,1,9,,4.0,4.5", "1,1,19,,3.0,3.5", "2,2,29,,2.98,3.45"])
    _log(b, 0, ["0,1,9,,4.2,4.7"])
    out = tmp_path / "curve.md"
    assert main([str(a), str(b), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.read_text() == text
    assert "| 1 | 3.000 | 3.500 |  |  |" in text           # b has no epoch 1
    assert "| curve/seed0 | val_minFDE_6 | 3 | 2.980 | 1 | -0.020 |" in text
    assert "| offsets/seed0 | val_brier_minFDE_6 | 1 | 4.700 | 0 | +nan |" in text


def test_a_folder_without_logs_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        read_curve(tmp_path)


def test_a_bad_epoch_names_the_file_and_line(tmp_path: Path) -> None:
    _log(tmp_path, 0, ["0,1,9,,4.0,4.5", "x,1,19,,3.0,3.5"])
    with pytest.raises(ValueError, match=r"metrics.csv:3: epoch 'x'"):
        read_curve(tmp_path)


def test_missing_metric_column_gives_a_dash_row() -> None:
    text = format_curves({"r": {0: {"val_minFDE_6": 3.0}}}, ["val_minFDE_6", "val_MR_6"])
    assert "| r | val_MR_6 | 0 | — | — | — |" in text
