"""The two-stage schedule of §IV-A: 32 + 2 epochs (stage 1), 46 + 10 epochs (stage 2)."""
import pytest

from proin_pyg.schedule import PAPER_LR_SCHEDULE, PAPER_MAX_EPOCHS, PAPER_STAGE2_START, lr_at, validate_schedule


def test_paper_schedule_epoch_by_epoch() -> None:
    lrs = [lr_at(e, PAPER_LR_SCHEDULE) for e in range(PAPER_MAX_EPOCHS)]
    # stage 1: 32 epochs at 1e-3 then 2 at 1e-4; stage 2: 46 at 1e-3 then 10 at 1e-4
    expected = [1e-3] * 32 + [1e-4] * 2 + [1e-3] * 46 + [1e-4] * 10
    assert lrs == expected
    assert PAPER_STAGE2_START == 34 and PAPER_MAX_EPOCHS == 34 + 56


@pytest.mark.parametrize(
    "bad, words",
    [([], "start at epoch 0"), ([[1, 1e-3]], "start at epoch 0"), ([[0, 1e-3], [5, 1e-4], [3, 1e-3]], "increase"),
     ([[0, -1.0]], "positive"), ([[0, 1e-3, 3]], "pairs")],
)
def test_bad_schedule_is_explained(bad: list, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        validate_schedule(bad)
