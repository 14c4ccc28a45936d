"""Where a run's time goes (issue 27, item 5): the phase arithmetic of ``proin_pyg.timing.RunTimer``
on a hand-driven clock, and the table the demo config writes."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import proin_pyg.timing as timing


class Clock:
    """A hand-set (wall, cpu) clock."""

    def __init__(self) -> None:
        self.wall, self.cpu = 100.0, 0.0

    def __call__(self) -> tuple[float, float]:
        return self.wall, self.cpu

    def advance(self, wall: float, cpu: float) -> None:
        self.wall += wall
        self.cpu += cpu


@pytest.fixture()
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    c = Clock()
    monkeypatch.setattr(timing, "_clock", c)
    monkeypatch.setattr(timing, "process_start", lambda: (c.wall - 5.0, 0.0))  # started 5 s ago
    return c


def test_a_phase_inside_another_counts_for_itself_only(clock: Clock) -> None:
    timer = timing.RunTimer()
    clock.advance(2, 1)  # start-up
    timer.open("train epoch 0")
    clock.advance(30, 20)
    timer.open("validation")
    clock.advance(6, 4)
    with timer.phase("plots"):
        clock.advance(3, 2)
    clock.advance(1, 1)
    timer.close("validation")
    clock.advance(4, 3)
    timer.close("train epoch 0")
    with timer.phase("plots"):  # a second time: adds to its row
        clock.advance(2, 1)
    rows = {r["name"]: r for r in timer.rows()}
    assert list(rows) == ["train epoch 0", "validation", "plots", "other", "total"]
    assert (rows["train epoch 0"]["wall_s"], rows["train epoch 0"]["cpu_s"]) == (34, 23)
    assert (rows["validation"]["wall_s"], rows["validation"]["cpu_s"]) == (7, 5)
    assert (rows["plots"]["wall_s"], rows["plots"]["cpu_s"], rows["plots"]["count"]) == (5, 3, 2)
    # 5 s before the timer was built + 2 s start-up; the CPU clock counts from the process start
    assert (rows["other"]["wall_s"], rows["other"]["cpu_s"]) == (7, 1)
    assert (rows["total"]["wall_s"], rows["total"]["cpu_s"]) == (53, 32)


def test_closing_an_outer_phase_closes_the_ones_left_open_inside(clock: Clock) -> None:
    timer = timing.RunTimer()
    timer.open("test")
    timer.open("plots")  # an exception left it open
    clock.advance(4, 2)
    timer.close("test")
    timer.close("plots")  # no longer open: nothing happens
    rows = {r["name"]: r for r in timer.rows()}
    assert rows["plots"]["wall_s"] == 4 and rows["test"]["wall_s"] == 0 and timer.stack == []


def test_phase_without_a_timer_does_nothing() -> None:
    with timing.phase(None, "generation"):
        pass
    assert timing.report(None) is None


def test_the_demo_writes_where_its_time_went(cli_ckpt: Path) -> None:
    """``proin fit -c conf/demo.yaml`` (the one-batch run of conftest) writes timing.json beside its
    metrics: every phase of the run, rows that add up to the total."""
    run = cli_ckpt.parents[1]  # runs/demo
    rows = json.loads(next(run.glob("logs/version_*/timing.json")).read_text())["rows"]
    names = [r["name"] for r in rows]
    assert names[-2:] == ["other", "total"]
    assert {"processing", "sanity check", "train epoch 0", "validation", "plots"} <= set(names)
    total = rows[-1]
    assert sum(r["wall_s"] for r in rows[:-1]) == pytest.approx(total["wall_s"])
    assert all(r["wall_s"] >= 0 for r in rows) and total["cpu_s"] > 0
