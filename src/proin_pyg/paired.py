"""Statistics of paired experiment arms: the 95 % t interval and the smallest detectable effect.

An experiment claim in this project compares two arms run on the same seeds on one machine. The
per-seed differences d_1..d_n (arm minus reference) give the paired mean, its sample standard
deviation s, the two-sided 95 % Student t interval ``mean ± t_{0.975, n-1} · s / √n``, and the
smallest true difference a paired t test of n pairs at α = 0.05 detects with 80 % power: the δ
solving ``P(|T'| > t_{0.975, n-1}) = 0.8`` for T' non-central t with n − 1 degrees of freedom and
non-centrality δ √n / s. A difference whose interval holds 0 is *undetermined at this power*, not
"no effect".
"""
from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from scipy import integrate, optimize, stats

#: the power at which the detectable effect is stated
POWER = 0.8


def t975(df: int) -> float:
    """The two-sided 95 % Student t quantile ``t_{0.975, df}`` (exact, every df ≥ 1)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    return float(stats.t.ppf(0.975, df))


def paired_power(effect_in_sds: float, pairs: int) -> float:
    """Power of the two-sided 5 % paired t test of ``pairs`` pairs for a true mean difference of
    ``effect_in_sds`` pair standard deviations (integrated over the χ² of the variance estimate,
    which stays accurate where scipy's non-central t does not, e.g. one degree of freedom)."""
    df = pairs - 1
    crit, shift = t975(df), effect_in_sds * math.sqrt(pairs)

    def density(v: float) -> float:
        scale = crit * math.sqrt(v / df)
        return (stats.norm.cdf(shift - scale) + stats.norm.cdf(-shift - scale)) * stats.chi2.pdf(v, df)

    return float(integrate.quad(density, 0.0, math.inf, limit=200)[0])


def detectable_in_sds(pairs: int, power: float = POWER) -> float:
    """The smallest true difference, in pair standard deviations, that ``pairs`` pairs detect at
    ``power`` (3 pairs: 3.26; 5 pairs: 1.68; 10 pairs: 1.00)."""
    if pairs < 2:
        raise ValueError("a detectable effect needs at least 2 pairs")
    high = 1.0
    while paired_power(high, pairs) < power:
        high *= 2.0
    return float(optimize.brentq(lambda d: paired_power(d, pairs) - power, 0.0, high, xtol=1e-6))


@dataclass(frozen=True)
class Paired:
    """The summary of paired differences (arm minus reference; negative is better)."""

    pairs: int
    mean: float
    std: float
    low: float
    high: float
    detectable: float

    @property
    def verdict(self) -> str:
        if self.low <= 0.0 <= self.high:
            return "undetermined at this power"
        return "better" if self.mean < 0 else "worse"

    def compact(self, unit: str = "m") -> str:
        """``Δ −0.08 m [−0.26, 0.11], 3 pairs, detectable ≥ 0.29 m``."""
        return (f"Δ {self.mean:+.3f} {unit} [{self.low:+.3f}, {self.high:+.3f}], {self.pairs} pairs, "
                f"detectable ≥ {self.detectable:.3f} {unit}")


def paired(diffs: Sequence[float]) -> Paired:
    """Mean, standard deviation, 95 % t interval and the effect detectable at 80 % power.

    Raises ``ValueError`` for fewer than 2 differences (one pair has no interval).
    """
    if len(diffs) < 2:
        raise ValueError("a paired interval needs at least 2 pairs")
    mean, std = statistics.mean(diffs), statistics.stdev(diffs)
    half = t975(len(diffs) - 1) * std / math.sqrt(len(diffs))
    return Paired(len(diffs), mean, std, mean - half, mean + half, detectable_in_sds(len(diffs)) * std)
