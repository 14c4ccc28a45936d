"""bench/table.py: config rows x seeds as resumable ``proin fit`` runs, then mean ± std per row."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from proin_pyg import tables as table
from proin_pyg.cli import main as proin

REPO = Path(__file__).resolve().parents[1]

#: the generated root of the fixture, a tiny network, one epoch of one batch
FAST = ["--data.init_args.num_scenes", "40", "--data.init_args.seed", "3", "--data.init_args.batch_size", "4",
        "--data.init_args.num_workers", "0", "--model.init_args.model.init_args.hidden", "8",
        "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1",
        "--trainer.num_sanity_val_steps", "0", "--trainer.enable_progress_bar", "false"]


@pytest.mark.slow
def test_two_rows_two_seeds_then_resume(generated_root: Path, tmp_path: Path) -> None:
    calls: list[list[str]] = []

    def in_process(args: list[str], log: Path) -> int:  # the CLI the subprocess runner starts
        calls.append(args)
        return proin(args)

    rows = [table.parse_row("one_stage"), table.parse_row("full")]
    out = tmp_path / "t"
    kwargs = dict(base=REPO / "conf" / "demo.yaml", rows=rows, seeds=[0, 1], out=out,
                  root=str(generated_root), overrides=FAST, runner=in_process)
    text, failures = table.run_table(**kwargs)
    assert failures == [] and len(calls) == 4
    metrics = {(r, s): json.loads((out / r / f"seed{s}" / "test_metrics.json").read_text())
               for r in ("one_stage", "full") for s in (0, 1)}
    for row in ("one_stage", "full"):
        fde = [metrics[row, s]["test_minFDE_6"] for s in (0, 1)]
        line = next(x for x in text.splitlines() if x.startswith(f"| {row} | 2 |"))
        assert f"{np.mean(fde):.3f} ± {np.std(fde, ddof=1):.3f}" in line
        assert f"s0 {fde[0]:.3f}, s1 {fde[1]:.3f}" in line
    assert metrics["one_stage", 0] != metrics["one_stage", 1]  # the seed reached the run
    assert (out / "table.md").read_text() == text + "\n"
    assert "Per-branch FDE / hit rate" in text
    # each row in the main table and in Table III; one_stage also minus full on the same seeds, for
    # minFDE_6, brier-minFDE_6 and MR_6; both runs of a seed recorded this machine, so both pair
    assert [sum(x.startswith(f"| {r} |") for x in text.splitlines()) for r in ("one_stage", "full")] == [5, 2]
    assert "Reported apart" not in text and (out / "full" / "seed0" / "machine.json").is_file()
    diffs = [metrics["one_stage", s]["test_minFDE_6"] - metrics["full", s]["test_minFDE_6"] for s in (0, 1)]
    paired = next(x for x in text.splitlines() if x.startswith("| one_stage | 2 | ") and "[" in x)
    assert f"{np.mean(diffs):+.3f} ± {np.std(diffs, ddof=1):.3f}" in paired

    # finished runs are skipped; an unfinished one continues from its last checkpoint
    (out / "full" / "seed1" / "test_metrics.json").unlink()
    calls.clear()
    again, failures = table.run_table(**kwargs)
    last = out / "full" / "seed1" / "checkpoints" / "last.ckpt"
    assert failures == [] and len(calls) == 1 and calls[0][-2:] == ["--ckpt_path", str(last)]
    assert json.loads((out / "full" / "seed1" / "test_metrics.json").read_text()) == metrics["full", 1]
    assert again == text

    # ... but never under other settings than it was started with
    (out / "full" / "seed1" / "test_metrics.json").unlink()
    with pytest.raises(ValueError, match="was started with"):
        table.run_table(**{**kwargs, "overrides": FAST + ["--data.init_args.batch_size", "2"]})


def test_a_folder_of_other_files_is_refused(tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("not the table's")
    with pytest.raises(FileExistsError, match="did not write"):
        table.run_table(REPO / "conf" / "av1.yaml", [table.parse_row("full")], [0], tmp_path, "data",
                        runner=lambda args, log: 0)


def test_mean_and_sample_std_and_branches_sorted_by_fde() -> None:
    runs = {0: {"test_minFDE_6": 1.0, "test_brier_minFDE_6": 2.0, "test_MR_6": 0.1, "test_minADE_6": 0.5,
                "branch_fde": [3.0, 1.0, math.nan], "branch_hit_rate": [0.25, 0.75, 0.0]},
            1: {"test_minFDE_6": 2.0, "test_brier_minFDE_6": 3.0, "test_MR_6": 0.2, "test_minADE_6": 1.5,
                "branch_fde": [2.0, 4.0, 6.0], "branch_hit_rate": [0.5, 0.3, 0.2]}}
    text = table.format_table({"row": runs})
    # mean 1.5, sample std sqrt(((1-1.5)^2 + (2-1.5)^2) / 1) = 0.707; MR in %
    assert ("| row | 2 | 1.500 ± 0.707 | 2.500 ± 0.707 | 15.000 ± 7.071 | 1.000 ± 0.707 "
            "| s0 1.000, s1 2.000 |") in text
    # per run sorted by FDE: s0 (1.0, 75%), (3.0, 25%), (nan, 0%); s1 (2.0, 50%), (4.0, 30%), (6.0, 20%)
    assert "| row | 1.50/62.5 | 3.50/27.5 | 6.00/10.0 |" in text


def test_table_presets_are_the_papers_rows_in_order() -> None:
    assert table.TABLES["1"] == ["one_stage", "wo_m2a_m", "wo_m2a_s", "wo_a2a", "wo_m2a_e", "full"]
    assert table.TABLES["2"] == ["loss_neither", "loss_allocation", "loss_endpoint", "full"]
    for name in {*table.TABLES["1"], *table.TABLES["2"]}:
        assert table.parse_row(name).config.is_file()


def test_paired_differences_and_their_verdicts() -> None:
    def run(fde: float) -> dict[str, float]:
        return {"test_minFDE_6": fde, "test_brier_minFDE_6": fde, "test_MR_6": 0.0, "test_minADE_6": fde}

    results = {"full": {0: run(2.0), 1: run(3.0), 2: run(2.5)},
               "same": {0: run(2.1), 1: run(2.9), 2: run(2.5)},    # diffs +0.1, -0.1, 0
               "worse": {0: run(2.5), 1: run(3.6), 2: run(3.0)},   # diffs +0.5, +0.6, +0.5
               "single": {1: run(2.0)}}
    lines = table.paired_lines(results)
    # "same": mean 0, std 0.1, half width 4.303 * 0.1 / sqrt(3) = 0.248
    # detectable at 80 % power with 3 pairs: 3.264 pair SDs (non-central t) = 0.326
    assert "| same | 3 | +0.000 ± 0.100 | [-0.248, +0.248] | ≥ 0.326 | undetermined at this power |" in lines
    # "worse": mean 0.5333, std 0.0577, half width 4.303 * 0.05774 / sqrt(3) = 0.1434; 3.264 * 0.0577 = 0.188
    assert "| worse | 3 | +0.533 ± 0.058 | [+0.390, +0.677] | ≥ 0.188 | worse |" in lines
    assert "| single | 1 | -1.000 | — | — | one pair: no interval |" in lines
    assert not any(x.startswith("| full |") for x in lines)
    assert table.paired_lines({"same": results["same"]}) == []  # no reference row, no section


def test_report_prints_what_the_folder_holds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    metrics = {"test_minFDE_6": 1.25, "test_brier_minFDE_6": 1.5, "test_MR_6": 0.125, "test_minADE_6": 0.75}
    (tmp_path / "full" / "seed0").mkdir(parents=True)
    (tmp_path / "full" / "seed0" / "test_metrics.json").write_text(json.dumps(metrics))
    assert table.main(["--rows", "full", "one_stage", "--seeds", "0,1", "--out", str(tmp_path), "--report"]) == 0
    text = capsys.readouterr().out
    assert "| full | 1 | 1.250 | 1.500 | 12.500 | 0.750 | s0 1.250 |" in text
    assert "one_stage" not in text  # no run of it: no line, nothing started
    assert not (tmp_path / "one_stage").exists()


@pytest.mark.slow
def test_report_pairs_against_the_named_reference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for label, fdes in {"full": (2.0, 3.0), "base": (2.5, 2.5), "arm": (2.25, 2.75)}.items():
        for seed, fde in enumerate(fdes):
            (tmp_path / label / f"seed{seed}").mkdir(parents=True)
            metrics = {"test_minFDE_6": fde, "test_brier_minFDE_6": fde, "test_MR_6": 0.0, "test_minADE_6": fde}
            (tmp_path / label / f"seed{seed}" / "test_metrics.json").write_text(json.dumps(metrics))
    argv = ["--rows", "full", "base=conf/ablation/full.yaml", "arm=conf/ablation/full.yaml", "--seeds", "0,1",
            "--out", str(tmp_path), "--report", "--reference", "base"]
    assert table.main(argv) == 0
    text = capsys.readouterr().out
    assert "test_minFDE_6 minus base's on the same seed" in text
    # arm - base: -0.25, +0.25 (mean 0, std 0.354); full - base: -0.5, +0.5 (mean 0, std 0.707)
    assert "| arm | 2 | +0.000 ± 0.354 |" in text
    assert "| full | 2 | +0.000 ± 0.707 |" in text
    assert not any(x.startswith("| base | 2 | +") for x in text.splitlines())


def test_seeds_run_on_different_machines_are_reported_apart() -> None:
    def run(fde: float) -> dict[str, float]:
        return {"test_minFDE_6": fde, "test_brier_minFDE_6": fde, "test_MR_6": 0.0, "test_minADE_6": fde}

    here, there = {"machine": {"cpu": "A", "cores": 2}}, {"machine": {"cpu": "B", "cores": 2}}
    results = {"full": {0: run(2.0), 1: run(3.0), 2: run(2.5)}, "arm": {0: run(2.1), 1: run(2.9), 2: run(9.0)}}
    machines = {"full": {0: here, 1: here, 2: here}, "arm": {0: here, 1: here, 2: there}}
    lines = table.paired_lines(results, machines=machines)
    assert any(x.startswith("| arm | 2 | +0.000 ± 0.141 |") for x in lines)  # seed 2 left out
    assert lines[-1] == "Reported apart (the two runs of the seed ran on different machines): arm seed 2."
    resumed = {"machine": here["machine"], "resumed_elsewhere": [there["machine"]]}
    assert not table.same_machine(resumed, here) and table.same_machine(None, here)


def test_same_cpu_name_but_different_rounding_is_another_machine() -> None:
    a = {"machine": {"cpu": "AMD EPYC", "cores": 2, "rounding": "0123456789ab"}}
    b = {"machine": {"cpu": "AMD EPYC", "cores": 2, "rounding": "ba9876543210"}}
    older = {"machine": {"cpu": "AMD EPYC", "cores": 2}}  # recorded before the probe existed
    assert not table.same_machine(a, b)
    assert table.same_machine(a, older) and table.same_machine(older, b)
    assert not table.same_machine(a, {"machine": {"cpu": "Intel Xeon", "cores": 2}})


def test_the_rounding_probe_is_repeatable_and_leaves_the_thread_count() -> None:
    import torch

    threads = torch.get_num_threads()
    first = table.rounding_probe()
    assert first == table.rounding_probe() and len(first) == 12 and int(first, 16) >= 0
    assert torch.get_num_threads() == threads


def test_a_run_records_its_machine_and_a_resume_elsewhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    table.record_machine(tmp_path)
    first = json.loads((tmp_path / "machine.json").read_text())
    assert first["machine"] == table.fingerprint() and first["machine"]["cores"] >= 1
    table.record_machine(tmp_path)  # same machine: unchanged
    assert json.loads((tmp_path / "machine.json").read_text()) == first
    monkeypatch.setattr(table, "fingerprint", lambda: {"cpu": "other"})
    table.record_machine(tmp_path)
    assert json.loads((tmp_path / "machine.json").read_text())["resumed_elsewhere"] == [{"cpu": "other"}]
