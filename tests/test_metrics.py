"""Forecasting metrics: the six AV1 reference cases, ties, K=1 vs K=6, branch stats, DDP merges.

The six cases of FORMATS.md §A3 (AV1 ``tests/test_eval_forecasting.py``: horizon 30, threshold 1.0)
are rebuilt with our OWN hand-computable 30×2 trajectories, because FORMATS.md does not list the
reference ``good``/``bad`` arrays:

* ``gt[t] = (0.5 t, 3 + t)``, t = 0..29;
* ``good = gt + (1, 0)``: every distance 1, so ADE = FDE = 1 (as for the reference ``good``);
* ``bad = gt + (6, 8) (t + 1) / 30``: distance 10 (t + 1) / 30, so FDE = 10 and
  ADE = 10 · mean(t + 1) / 30 = 10 · 15.5 / 30 = 31/6 ≈ 5.1667 (the reference ``bad`` gives
  3.23 / 11.31 instead).

Everything that depends only on ``good`` and the probabilities (cases 1, 4, 5) must match the table
exactly; the ``bad`` cases (2, 3, 6) are checked against the hand values above.
"""
from __future__ import annotations

import math

import pytest
import torch

from proin_pyg.metrics import (
    BranchStats,
    BrierMinFDE,
    MinADE,
    MinFDE,
    MissRate,
    forecasting_metric_collection,
    forecasting_metrics,
    format_branch_table,
)

T = torch.arange(30, dtype=torch.float64)
GT = torch.stack([0.5 * T, 3.0 + T], dim=-1)  # [30, 2]
GOOD = GT + torch.tensor([1.0, 0.0], dtype=torch.float64)
BAD = GT + torch.tensor([6.0, 8.0], dtype=torch.float64) * ((T + 1.0) / 30.0)[:, None]
BAD_ADE, BAD_FDE = 31.0 / 6.0, 10.0


def _one(forecasts: list[torch.Tensor], probs: list[float] | None, k: int, threshold: float = 1.0):
    """Metrics of one sequence as python floats."""
    traj = torch.stack(forecasts)[None]  # [1, K, 30, 2]
    prob = None if probs is None else torch.tensor([probs], dtype=torch.float64)
    out = forecasting_metrics(traj, prob, GT[None], k=k, miss_threshold=threshold)
    return {key: float(value[0]) for key, value in out.items()}


# (forecasts, probs, K, minADE, minFDE, MR, p-minADE, p-MR, brier-minFDE); p-minFDE = minFDE + same
# term, brier-minADE = minADE + (1-p)^2.
CASES = [
    # 1: table row 1.00 1.00 0 1.22 0.20 1.04; p = .8 -> 1 - ln .8, 1 - .8, 1 + .2^2
    ([GOOD, BAD], [0.8, 0.2], 2, 1.0, 1.0, 0.0, 1.0 - math.log(0.8), 0.2, 1.04),
    # 2: one forecast, p = 1 -> -ln 1 = 0, p-MR = 1 on a miss, brier + 0
    ([BAD], [1.0], 2, BAD_ADE, BAD_FDE, 1.0, BAD_ADE, 1.0, BAD_FDE),
    # 3: top-1 keeps bad (p = .8, renormalised to 1)
    ([GOOD, BAD], [0.2, 0.8], 1, BAD_ADE, BAD_FDE, 1.0, BAD_ADE, 1.0, BAD_FDE),
    # 4: unnormalised [.3, .2] -> p_good = .6: table 1.00 1.00 0 1.51 0.40 1.16
    ([GOOD, BAD], [0.3, 0.2], 2, 1.0, 1.0, 0.0, 1.0 - math.log(0.6), 0.4, 1.16),
    # 5: [.5, .5]: table 1.00 1.00 0 1.69 0.50 1.25
    ([GOOD, BAD], [0.5, 0.5], 2, 1.0, 1.0, 0.0, 1.0 + math.log(2.0), 0.5, 1.25),
    # 6: no probabilities, first 2 in submission order are both bad
    ([BAD, BAD, GOOD], None, 2, BAD_ADE, BAD_FDE, 1.0, None, None, None),
]
TABLE = {1: (1.22, 0.20, 1.04), 4: (1.51, 0.40, 1.16), 5: (1.69, 0.50, 1.25)}


def test_trajectory_construction() -> None:
    out = _one([GOOD, BAD], None, k=2)
    assert out["minFDE"] == pytest.approx(1.0)
    only_bad = _one([BAD], None, k=1)
    assert only_bad["minADE"] == pytest.approx(BAD_ADE) and only_bad["minFDE"] == pytest.approx(BAD_FDE)


@pytest.mark.parametrize("case", range(1, 7))
def test_av1_reference_cases(case: int) -> None:
    forecasts, probs, k, min_ade, min_fde, mr, p_min_ade, p_mr, brier = CASES[case - 1]
    out = _one(forecasts, probs, k)
    assert out["minADE"] == pytest.approx(min_ade)
    assert out["minFDE"] == pytest.approx(min_fde)
    assert out["MR"] == mr  # case 1: minFDE = 1.0 is not a miss at threshold 1.0 (strict)
    if probs is None:
        assert "brier_minFDE" not in out
        return
    assert out["p_minADE"] == pytest.approx(p_min_ade)
    assert out["p_minFDE"] == pytest.approx(min_fde - min_ade + p_min_ade)
    assert out["p_MR"] == pytest.approx(p_mr)
    assert out["brier_minFDE"] == pytest.approx(brier)
    assert out["brier_minADE"] == pytest.approx(min_ade + brier - min_fde)
    if case in TABLE:  # rounded values printed in FORMATS.md
        for key, value in zip(("p_minADE", "p_MR", "brier_minFDE"), TABLE[case]):
            assert out[key] == pytest.approx(value, abs=5e-3)


def test_metric_classes_on_reference_case_4() -> None:
    traj = torch.stack([GOOD, BAD])[None]
    prob = torch.tensor([[0.3, 0.2]], dtype=torch.float64)
    for cls, value in [(MinADE, 1.0), (MinFDE, 1.0), (MissRate, 0.0), (BrierMinFDE, 1.16)]:
        metric = cls(k=2, miss_threshold=1.0)
        metric.update(traj, prob, GT[None])
        assert metric.compute().item() == pytest.approx(value)


def test_probability_ties_keep_submission_order() -> None:
    # [bad, good, good] with p [.4, .4, .2]: top-1 must keep index 0 (bad), not the equally likely good
    out = _one([BAD, GOOD, GOOD], [0.4, 0.4, 0.2], k=1)
    assert out["best"] == 0 and out["minFDE"] == pytest.approx(BAD_FDE)
    # top-2 keeps 0 and 1: good wins, p = .4 / .8 = .5
    out = _one([BAD, GOOD, GOOD], [0.4, 0.4, 0.2], k=2)
    assert out["best"] == 1 and out["brier_minFDE"] == pytest.approx(1.0 + 0.25)
    # six equal probabilities: top-5 keeps the first five (all bad), top-6 reaches the good one
    six = [BAD] * 5 + [GOOD]
    assert _one(six, [1 / 6] * 6, k=5)["minFDE"] == pytest.approx(BAD_FDE)
    assert _one(six, [1 / 6] * 6, k=6)["best"] == 5


def test_fde_ties_go_to_the_more_probable() -> None:
    # two identical forecasts, p [.3, .5]: the sorted order is (1, 0), so best = 1, p = .5 / .8
    out = _one([GOOD, GOOD], [0.3, 0.5], k=2)
    assert out["best"] == 1
    assert out["brier_minFDE"] == pytest.approx(1.0 + (1.0 - 0.625) ** 2)
    # without probabilities: the first one
    assert _one([GOOD, GOOD], None, k=2)["best"] == 0


def test_min_ade_is_ade_of_best_by_fde() -> None:
    # gt = 0; A: (4,0) (1,0) -> ADE 2.5, FDE 1; B: (0,0) (2,0) -> ADE 1, FDE 2
    traj = torch.tensor([[[[4.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]]])
    out = forecasting_metrics(traj, torch.tensor([[0.5, 0.5]]), torch.zeros(1, 2, 2), k=6)
    assert out["minFDE"].item() == pytest.approx(1.0)
    assert out["minADE"].item() == pytest.approx(2.5)  # not min ADE = 1


def _six_mode_batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """B = 2, K = 6, F = 30; mode j = gt + a constant offset, so ADE_j = FDE_j = |offset_j|.

    sample 0: distances (5, 1, 2.5, 10, 0.5, 1.5), p (.3, .1, .2, .05, .25, .1)
    sample 1: distances (2, 3, 4, 6, 7, 8),       p (.1, .5, .1, .1, .1, .1)
    """
    dist = torch.tensor([[5.0, 1.0, 2.5, 10.0, 0.5, 1.5], [2.0, 3.0, 4.0, 6.0, 7.0, 8.0]])
    direction = torch.tensor([0.6, 0.8])
    y = GT.float()[None].repeat(2, 1, 1)
    traj = y[:, None] + dist[:, :, None, None] * direction
    prob = torch.tensor([[0.3, 0.1, 0.2, 0.05, 0.25, 0.1], [0.1, 0.5, 0.1, 0.1, 0.1, 0.1]])
    return traj, prob, y


def test_k6_versus_k1() -> None:
    traj, prob, y = _six_mode_batch()
    six = forecasting_metrics(traj, prob, y, k=6)
    # sample 0: mode 4 (0.5 m, p .25); sample 1: mode 0 (2.0 m, p .1), not a miss (strict > 2)
    assert six["best"].tolist() == [4, 0]
    torch.testing.assert_close(six["minFDE"], torch.tensor([0.5, 2.0]))
    torch.testing.assert_close(six["MR"], torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(six["brier_minFDE"], torch.tensor([0.5 + 0.75**2, 2.0 + 0.9**2]))
    one = forecasting_metrics(traj, prob, y, k=1)
    # the most probable mode, renormalised p = 1
    assert one["best"].tolist() == [0, 1]
    torch.testing.assert_close(one["minFDE"], torch.tensor([5.0, 3.0]))
    torch.testing.assert_close(one["MR"], torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(one["brier_minFDE"], one["minFDE"])

    metrics = forecasting_metric_collection(ks=(6, 1))
    metrics.update(traj, prob, y)
    values = {key: value.item() for key, value in metrics.compute().items()}
    expected = {
        "minADE_6": 1.25, "minFDE_6": 1.25, "MR_6": 0.0, "brier_minFDE_6": (1.0625 + 2.81) / 2,
        "minADE_1": 4.0, "minFDE_1": 4.0, "MR_1": 1.0, "brier_minFDE_1": 4.0,
    }  # fmt: skip
    assert values == pytest.approx(expected)


def test_horizon_uses_first_rows() -> None:
    traj, prob, y = _six_mode_batch()
    longer = torch.cat([traj, traj[:, :, -1:].expand(-1, -1, 5, -1) + 100.0], dim=2)
    longer_y = torch.cat([y, y[:, -1:].expand(-1, 5, -1)], dim=1)
    a = forecasting_metrics(longer, prob, longer_y, k=6, horizon=30)
    b = forecasting_metrics(traj, prob, y, k=6)
    for key in b:
        torch.testing.assert_close(a[key], b[key])


def test_state_merge_equals_single_update() -> None:
    """Two halves merged by the state reductions (what DDP sync does) == one update on all."""
    gen = torch.Generator().manual_seed(0)
    traj = torch.randn(10, 6, 30, 2, generator=gen).cumsum(dim=2)
    prob = torch.rand(10, 6, generator=gen)
    y = torch.randn(10, 30, 2, generator=gen).cumsum(dim=1)
    for make in (lambda: forecasting_metric_collection(), lambda: BranchStats(num_modes=6)):
        whole, first, second, sequential = make(), make(), make(), make()
        whole.update(traj, prob, y)
        first.update(traj[:4], prob[:4], y[:4])
        second.update(traj[4:], prob[4:], y[4:])
        sequential.update(traj[:4], prob[:4], y[:4])
        sequential.update(traj[4:], prob[4:], y[4:])
        metrics = [first] if isinstance(first, BranchStats) else list(first.values())
        others = [second] if isinstance(second, BranchStats) else list(second.values())
        for m, o in zip(metrics, others):
            m.merge_state(o)
        for other in (first, sequential):
            a, b = whole.compute(), other.compute()
            if isinstance(a, dict):
                assert a.keys() == b.keys()
                a, b = list(a.values()), [b[key] for key in a]
            torch.testing.assert_close(a, b, equal_nan=True)


def test_states_reduce_by_sum() -> None:
    for metric in (MinFDE(k=6), BranchStats(num_modes=6)):
        assert metric._reductions and all(fn is not None for fn in metric._reductions.values())
        for name, fn in metric._reductions.items():
            assert fn(torch.stack([torch.tensor(1.0), torch.tensor(2.0)])).item() == 3.0, name


def test_branch_stats_and_table() -> None:
    # gt = 0, mode k ends at (d, 0) -> FDE_k = d. Per-sample FDEs:
    #   s0 (1, 2, 3) -> branch 0 (1.0)   s1 (2, 0.5, 3) -> branch 1 (0.5)
    #   s2 (4, 1.5, 2) -> branch 1 (1.5) s3 (3, 3, 5) tie -> branch 0 (3.0)
    # Hit Rate (2/4, 2/4, 0); FDE ((1 + 3)/2, (0.5 + 1.5)/2, NaN) = (2, 1, NaN)
    fde = torch.tensor([[1.0, 2.0, 3.0], [2.0, 0.5, 3.0], [4.0, 1.5, 2.0], [3.0, 3.0, 5.0]])
    traj = torch.zeros(4, 3, 2, 2)
    traj[:, :, 1, 0] = fde
    prob = torch.tensor([[0.0, 0.0, 1.0]]).repeat(4, 1)  # probabilities play no part
    stats = BranchStats(num_modes=3)
    stats.update(traj[:2], prob[:2], torch.zeros(2, 2, 2))
    stats.update(traj[2:], prob[2:], torch.zeros(2, 2, 2))
    branch_fde, hit_rate = stats.compute()
    torch.testing.assert_close(hit_rate, torch.tensor([0.5, 0.5, 0.0]))
    torch.testing.assert_close(branch_fde, torch.tensor([2.0, 1.0, float("nan")]), equal_nan=True)

    table = format_branch_table(branch_fde, hit_rate)
    rows = table.splitlines()
    assert rows[0].split() == ["rank", "branch", "FDE", "HR(%)"]
    assert rows[1].split() == ["1", "1", "1.00", "50.00"]  # sorted by FDE
    assert rows[2].split() == ["2", "0", "2.00", "50.00"]
    assert rows[3].split() == ["3", "2", "-", "0.00"]  # never best: last, its FDE a dash
    assert rows[-1] == "FDE/HR(%): 1.00/50 2.00/50 -/0"
    assert "nan" not in table.lower()


def test_non_finite_forecasts_are_misses_and_missing_distances() -> None:
    """Issue 23 item 5: a forecast holding NaN or inf (in a kept trajectory or in a probability) is
    a miss, and is left out of minADE / minFDE / brier-minFDE (never a perfect score)."""
    nan_good = GOOD.clone()
    nan_good[5, 0] = float("nan")  # an early row: the FDE alone would not see it
    inf_bad = BAD.clone()
    inf_bad[-1, 1] = float("inf")
    traj = torch.stack([torch.stack(f) for f in ([GOOD, BAD], [nan_good, BAD], [GOOD, inf_bad],
                                                 [GOOD, BAD])])  # [4, 2, 30, 2]
    prob = torch.tensor([[0.8, 0.2], [0.5, 0.5], [0.9, 0.1], [float("nan"), 0.5]], dtype=torch.float64)
    y = GT[None].expand(4, -1, -1)
    # K = 2: only s0 is finite (ADE = FDE = 1, p_best .8, no miss at 2 m)
    two = forecasting_metrics(traj, prob, y, k=2, miss_threshold=2.0)
    assert two["non_finite"].tolist() == [False, True, True, True]
    assert two["MR"].tolist() == [0.0, 1.0, 1.0, 1.0]
    assert two["p_MR"][1:].tolist() == [1.0, 1.0, 1.0]
    for key in ("minADE", "minFDE", "brier_minFDE"):
        assert math.isclose(float(two[key][0]), {"brier_minFDE": 1.04}.get(key, 1.0))
        assert torch.isnan(two[key][1:]).all(), key
    # K = 1 keeps only the most probable: s2's inf forecast is not kept, s1's NaN one is
    one = forecasting_metrics(traj, prob, y, k=1, miss_threshold=2.0)
    assert one["non_finite"].tolist() == [False, True, False, True]
    assert one["MR"].tolist() == [0.0, 1.0, 0.0, 1.0]

    metrics = forecasting_metric_collection(ks=(2, 1), miss_threshold=2.0)
    metrics.update(traj, prob, y)
    values = {key: float(v) for key, v in metrics.compute().items()}
    assert values["MR_2"] == pytest.approx(0.75) and values["MR_1"] == pytest.approx(0.5)
    assert values["minFDE_2"] == pytest.approx(1.0) and values["minADE_2"] == pytest.approx(1.0)
    assert values["brier_minFDE_2"] == pytest.approx(1.04)
    assert values["minFDE_1"] == pytest.approx(1.0)  # s0 and s2, both 1 m

    stats = BranchStats(num_modes=2)
    stats.update(traj, prob, y)
    branch_fde, hit_rate = stats.compute()
    # probabilities play no part: s0 and s3 (finite trajectories) hit branch 0; s1 and s2 no branch
    torch.testing.assert_close(hit_rate, torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(branch_fde, torch.tensor([1.0, float("nan")]), equal_nan=True)


def test_all_non_finite_forecasts_score_nothing() -> None:
    traj = torch.full((3, 6, 30, 2), float("nan"))
    metrics = forecasting_metric_collection()
    metrics.update(traj, torch.full((3, 6), 1 / 6), GT[None].expand(3, -1, -1).float())
    values = metrics.compute()
    assert float(values["MR_6"]) == 1.0 and float(values["MR_1"]) == 1.0
    assert all(torch.isnan(values[f"{m}_{k}"]) for m in ("minADE", "minFDE", "brier_minFDE") for k in (6, 1))
    stats = BranchStats(num_modes=6)
    stats.update(traj, None, GT[None].expand(3, -1, -1).float())
    assert float(stats.compute()[1].max()) == 0.0
