"""The two-stage training schedule of §IV-A as one piecewise-constant table.

Stage 1 (eq:L_1): 32 epochs at 1e-3, then 2 at 1e-4. Stage 2 (eq:reg_s2): 46 epochs at 1e-3, then 10
at 1e-4. Both stages live in one run; the epoch counter decides the stage and the learning rate, so a
run resumed from a checkpoint continues in the same stage at the same learning rate.
"""
from __future__ import annotations

from collections.abc import Sequence

PAPER_LR_SCHEDULE: list[list[float]] = [[0, 1e-3], [32, 1e-4], [34, 1e-3], [80, 1e-4]]
PAPER_STAGE2_START = 34
PAPER_MAX_EPOCHS = 90


def lr_at(epoch: int, schedule: Sequence[Sequence[float]]) -> float:
    """Learning rate at ``epoch`` for a table of ``[start_epoch, lr]`` rows (sorted by start)."""
    if not schedule:
        raise ValueError("lr_schedule is empty: give at least one [start_epoch, lr] row")
    lr = float(schedule[0][1])
    for start, value in schedule:
        if epoch >= start:
            lr = float(value)
    return lr


def validate_schedule(schedule: Sequence[Sequence[float]]) -> None:
    """Raise a ValueError that says what is wrong with a ``[[start_epoch, lr], ...]`` table."""
    starts = [row[0] for row in schedule]
    if any(len(row) != 2 for row in schedule):
        raise ValueError(f"lr_schedule rows must be [start_epoch, lr] pairs, got {list(schedule)}")
    if not schedule or starts[0] != 0:
        raise ValueError(f"lr_schedule must start at epoch 0, got {list(schedule)}")
    if starts != sorted(starts):
        raise ValueError(f"lr_schedule start epochs must increase, got {starts}")
    if any(row[1] <= 0 for row in schedule):
        raise ValueError(f"lr_schedule learning rates must be positive, got {list(schedule)}")
