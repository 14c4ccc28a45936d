"""Paired-arm statistics: exact t quantiles and the smallest effect a run count detects."""
from __future__ import annotations

import numpy as np
import pytest

from proin_pyg.paired import detectable_in_sds, paired, paired_power, t975

# two-sided 95 % Student t quantiles from printed tables (e.g. Fisher & Yates)
PRINTED = {1: 12.706, 2: 4.303, 3: 3.182, 9: 2.262, 10: 2.228, 15: 2.131, 30: 2.042, 60: 2.000, 120: 1.980}


@pytest.mark.parametrize("df", sorted(PRINTED))
def test_t975_is_exact_for_every_df(df: int) -> None:
    assert t975(df) == pytest.approx(PRINTED[df], abs=6e-4)
    assert t975(df) > 1.96  # never the normal's anticonservative 1.96


@pytest.mark.parametrize("pairs", [2, 3, 5])
def test_detectable_effect_has_80_percent_power_by_simulation(pairs: int) -> None:
    delta = detectable_in_sds(pairs)
    rng = np.random.default_rng(pairs)
    diffs = rng.normal(delta, 1.0, (40_000, pairs))
    t = diffs.mean(1) / (diffs.std(1, ddof=1) / np.sqrt(pairs))
    rejected = float((np.abs(t) > t975(pairs - 1)).mean())
    assert rejected == pytest.approx(0.8, abs=0.01)
    assert paired_power(delta, pairs) == pytest.approx(0.8, abs=1e-6)
    assert paired_power(0.0, pairs) == pytest.approx(0.05, abs=1e-6)  # no effect: the test's size


def test_paired_summary_and_its_compact_form() -> None:
    s = paired([-0.1, -0.2, 0.06])  # mean -0.08, std 0.1311
    half = 4.302653 * 0.131149 / np.sqrt(3)
    assert (s.pairs, s.mean) == (3, pytest.approx(-0.08))
    assert (s.low, s.high) == (pytest.approx(-0.08 - half, abs=1e-5), pytest.approx(-0.08 + half, abs=1e-5))
    assert s.detectable == pytest.approx(3.264 * 0.131149, abs=1e-3)
    assert s.verdict == "undetermined at this power"
    assert s.compact() == "Δ -0.080 m [-0.406, +0.246], 3 pairs, detectable ≥ 0.428 m"
    assert paired([-0.3, -0.32, -0.31]).verdict == "better"
    with pytest.raises(ValueError):
        paired([0.1])
