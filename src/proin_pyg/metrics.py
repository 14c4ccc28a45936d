"""Forecasting metrics with the exact Argoverse 1 ``eval_forecasting`` semantics.

Predictions are those of the focal agents: ``traj`` [B, K, F, 2], ``prob`` [B, K] (need not sum to
one), ``y`` [B, F, 2] (complete futures). The definitions live in one place,
:func:`forecasting_metrics`; the ``torchmetrics`` classes only accumulate its per-sample outputs in
sum states (``dist_reduce_fx="sum"``), so the result is exact under DDP.

Per sample (``docs``: FORMATS.md §A3):

1. keep ``n = min(k, K)`` forecasts: the most probable ones, by a **stable** descending sort
   (equal probabilities keep submission order); without probabilities the first n;
2. renormalise the kept probabilities to sum to 1;
3. FDE_j at the last horizon row; best = the first kept j with the smallest FDE (ties -> the more
   probable);
4. minFDE = FDE_best; minADE = ADE of that best-by-FDE forecast (not the smallest ADE);
   MR = minFDE > threshold (strict); brier-minFDE = minFDE + (1 − p_best)² (no clipping);
   p-minADE/p-minFDE add min(−ln p_best, −ln 0.05); p-MR = 1 on a miss, else 1 − p_best.

The same convention is used for Argoverse 2 (the QCNet convention of FORMATS.md §B5).

A **non-finite** forecast (NaN or inf in a kept trajectory or in any probability, e.g. of a network
with NaN weights) is a miss (MR = p-MR = 1) and a *missing value* of every distance metric (NaN per
sample; the means leave it out and the classes count it in ``num_non_finite``), and it is no
branch's hit (:class:`BranchStats`). So a broken model never reports a perfect score.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric, MetricCollection

__all__ = [
    "MISS_KEYS",
    "BranchStats",
    "BrierMinFDE",
    "MinADE",
    "MinFDE",
    "MissRate",
    "displacement_errors",
    "forecasting_metric_collection",
    "forecasting_metrics",
    "format_branch_table",
    "non_finite_forecasts",
    "select_best",
]

LOW_PROB_THRESHOLD = 0.05
"""p-minADE / p-minFDE clamp p_best below at this value (AV1 ``LOW_PROB_THRESHOLD_FOR_METRICS``)."""
MISS_KEYS = ("MR", "p_MR")
"""Per-sample outputs that score a non-finite forecast (as a miss); the others leave it out."""


# ----------------------------------------------------------------------------------------------
# pure functions
# ----------------------------------------------------------------------------------------------
def displacement_errors(traj: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """ADE and FDE of every forecast.

    Args:
        traj: [B, K, F, 2]; y: [B, F, 2].

    Returns:
        (ade, fde), each [B, K]: mean L2 distance over the F rows, L2 distance at row F − 1.
    """
    dist = torch.linalg.vector_norm(traj - y.unsqueeze(1), dim=-1)  # [B, K, F]
    return dist.mean(dim=-1), dist[..., -1]


def select_best(fde: Tensor) -> Tensor:
    """Per-sample best forecast: the first index with the smallest FDE (a strict ``<`` scan).

    Args:
        fde: [B, K].

    Returns:
        long [B].
    """
    # torch.argmin returns the first occurrence of the minimum.
    return fde.argmin(dim=-1)


def non_finite_forecasts(traj: Tensor, prob: Tensor | None, kept: Tensor | None = None) -> Tensor:
    """Which samples' forecasts hold a NaN or inf.

    Args:
        traj: [B, K, F, 2]; prob: [B, K] or None (every probability counts: they order the kept);
        kept: long [B, n], the forecasts to look at (default all K).

    Returns:
        bool [B].
    """
    finite = torch.isfinite(traj).flatten(2).all(dim=-1)  # [B, K]
    if kept is not None:
        finite = finite.gather(1, kept)
    bad = ~finite.all(dim=-1)
    return bad if prob is None else bad | ~torch.isfinite(prob).all(dim=-1)


def _kept_order(prob: Tensor | None, batch: int, n: int, device: torch.device) -> Tensor:
    """Indices [B, n] of the kept forecasts, most probable first (stable), or submission order."""
    if prob is None:
        return torch.arange(n, device=device).expand(batch, n)
    order = torch.sort(prob, dim=-1, descending=True, stable=True).indices
    return order[:, :n]


def forecasting_metrics(
    traj: Tensor,
    prob: Tensor | None,
    y: Tensor,
    k: int,
    miss_threshold: float = 2.0,
    horizon: int | None = None,
) -> dict[str, Tensor]:
    """Per-sample AV1 forecasting metrics (see the module docstring for the rules).

    Args:
        traj: [B, K, F, 2] forecasts.
        prob: [B, K] non-negative scores (renormalised over the kept forecasts), or None.
        y: [B, F, 2] ground truth.
        k: max number of guesses (6 or 1 on the leaderboards); ``n = min(k, K)`` are kept.
        miss_threshold: metres; a miss is minFDE > threshold.
        horizon: evaluate the first ``horizon`` rows (default: all F).

    Returns:
        dict of [B] tensors: ``minADE``, ``minFDE``, ``MR`` (float 0/1), ``best`` (long, index into
        the K submitted forecasts), ``non_finite`` (bool: the kept forecasts or the probabilities
        hold NaN / inf; then MR = p-MR = 1 and every other value is NaN) and, when ``prob`` is
        given, ``p_best`` (renormalised), ``brier_minFDE``, ``brier_minADE``, ``p_minADE``,
        ``p_minFDE``, ``p_MR``.
    """
    if horizon is not None:
        traj, y = traj[..., :horizon, :], y[..., :horizon, :]
    batch, num_forecasts = traj.shape[:2]
    n = min(k, num_forecasts)
    kept = _kept_order(prob, batch, n, traj.device)  # [B, n]
    ade, fde = displacement_errors(traj, y)  # [B, K]
    kept_fde = fde.gather(1, kept)
    j = select_best(kept_fde).unsqueeze(1)  # [B, 1] position among the kept
    best = kept.gather(1, j)  # [B, 1] index among the submitted
    min_fde = kept_fde.gather(1, j).squeeze(1)
    bad = non_finite_forecasts(traj, prob, kept)
    miss = ((min_fde > miss_threshold) | bad).to(min_fde.dtype)
    out = {
        "minADE": ade.gather(1, best).squeeze(1),
        "minFDE": min_fde,
        "MR": miss,
        "best": best.squeeze(1),
        "non_finite": bad,
    }
    if prob is not None:
        kept_prob = prob.gather(1, kept)
        p_best = (kept_prob.gather(1, j).squeeze(1) / kept_prob.sum(dim=-1)).to(min_fde.dtype)
        neg_log_p = -torch.log(p_best.clamp(min=LOW_PROB_THRESHOLD))
        brier = (1.0 - p_best).pow(2)
        out.update(
            p_best=p_best,
            brier_minFDE=min_fde + brier,
            brier_minADE=out["minADE"] + brier,
            p_minADE=out["minADE"] + neg_log_p,
            p_minFDE=min_fde + neg_log_p,
            p_MR=torch.where(miss > 0, torch.ones_like(p_best), 1.0 - p_best),
        )
    nan = torch.full_like(min_fde, float("nan"))
    for key, value in out.items():
        if value.is_floating_point() and key not in MISS_KEYS:
            out[key] = torch.where(bad, nan, value)
    return out


# ----------------------------------------------------------------------------------------------
# torchmetrics classes
# ----------------------------------------------------------------------------------------------
class _MeanOfForecastingMetric(Metric):
    """Mean over samples of one per-sample output of :func:`forecasting_metrics`.

    A non-finite forecast counts in the mean of a miss rate (as a miss) and is left out of the mean
    of a distance; ``num_non_finite`` counts such samples. Subclasses set ``key``. The state names carry the key and k (``minFDE_6_sum``), so a
    ``MetricCollection`` never merges two different metrics into one compute group.
    """

    key: str = ""
    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, k: int = 6, miss_threshold: float = 2.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.k = k
        self.miss_threshold = miss_threshold
        self._sum_name = f"{self.key}_{k}_sum"
        self.add_state(self._sum_name, torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_samples", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("num_non_finite", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, traj: Tensor, prob: Tensor | None, y: Tensor) -> None:
        """Accumulate a batch: traj [B, K, F, 2], prob [B, K] (None: submission order), y [B, F, 2]."""
        prob = None if prob is None else prob.detach()
        values = forecasting_metrics(traj.detach(), prob, y, self.k, self.miss_threshold)
        if self.key not in values:
            raise ValueError(f"{type(self).__name__} needs probabilities")
        value, bad = values[self.key], values["non_finite"]
        scored = torch.ones_like(bad) if self.key in MISS_KEYS else ~bad
        total = getattr(self, self._sum_name) + torch.where(scored, value, 0.0).sum().to(torch.float64)
        setattr(self, self._sum_name, total)
        self.num_samples += scored.sum()
        self.num_non_finite += bad.sum()

    def compute(self) -> Tensor:
        """Mean over the scored samples, float32 (NaN before any update, or for a distance when
        every forecast was non-finite)."""
        return (getattr(self, self._sum_name) / self.num_samples).float()


class MinADE(_MeanOfForecastingMetric):
    """minADE_k: ADE of the best-by-FDE forecast among the top-k."""

    key = "minADE"


class MinFDE(_MeanOfForecastingMetric):
    """minFDE_k."""

    key = "minFDE"


class MissRate(_MeanOfForecastingMetric):
    """MR_k: fraction of samples with minFDE > ``miss_threshold`` (strict)."""

    key = "MR"


class BrierMinFDE(_MeanOfForecastingMetric):
    """brier-minFDE_k = minFDE + (1 − p_best)², p_best renormalised over the top-k."""

    key = "brier_minFDE"


def forecasting_metric_collection(
    ks: tuple[int, ...] = (6, 1), miss_threshold: float = 2.0
) -> MetricCollection:
    """The leaderboard metrics for each k, keyed ``minADE_6``, ``minFDE_6``, ``MR_6``,
    ``brier_minFDE_6``, ``minADE_1``, ...; ``update(traj, prob, y)`` as for each metric."""
    metrics: dict[str, Metric] = {}
    for k in ks:
        for cls in (MinADE, MinFDE, MissRate, BrierMinFDE):
            metrics[f"{cls.key}_{k}"] = cls(k=k, miss_threshold=miss_threshold)
    return MetricCollection(metrics, compute_groups=False)


class BranchStats(Metric):
    """Per-branch Hit Rate and FDE (paper §IV-A and Table III).

    For each branch (mode index) k: Hit Rate = fraction of samples where k is the best-by-FDE
    forecast among all K (first index on ties), and FDE = the mean FDE of branch k over the
    samples where it is the best. Probabilities play no part. A sample whose K trajectories hold
    NaN or inf has no best branch: it counts in the samples, in no branch's hits.

    Args:
        num_modes: K.
    """

    is_differentiable = False
    full_state_update = False

    def __init__(self, num_modes: int = 6, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_modes = num_modes
        zeros = torch.zeros(num_modes, dtype=torch.float64)
        self.add_state("branch_hits", zeros.clone(), dist_reduce_fx="sum")
        self.add_state("branch_fde_sum", zeros.clone(), dist_reduce_fx="sum")
        self.add_state("branch_samples", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, traj: Tensor, prob: Tensor | None, y: Tensor) -> None:
        """Accumulate a batch: traj [B, K, F, 2], prob (unused), y [B, F, 2]."""
        _, fde = displacement_errors(traj.detach(), y)  # [B, K]
        best = select_best(fde)  # [B]
        finite = ~non_finite_forecasts(traj.detach(), None)
        min_fde = fde.gather(1, best.unsqueeze(1)).squeeze(1).to(torch.float64)
        hit = finite.to(torch.float64)
        self.branch_hits.index_add_(0, best, hit)
        self.branch_fde_sum.index_add_(0, best, torch.where(finite, min_fde, 0.0))
        self.branch_samples += best.numel()

    def compute(self) -> tuple[Tensor, Tensor]:
        """Returns ``(fde, hit_rate)``, each float32 [K]; fde is NaN for a branch that never wins."""
        fde = self.branch_fde_sum / self.branch_hits
        hit_rate = self.branch_hits / self.branch_samples
        return fde.float(), hit_rate.float()


def format_branch_table(fde: Tensor, hit_rate: Tensor) -> str:
    """A Table-III style text table, branches sorted by FDE (branches never best go last).

    Args:
        fde: [K] per-branch FDE; hit_rate: [K] fractions in [0, 1].

    Returns:
        Lines ``rank  branch  FDE  HR(%)`` (branch = 0-based mode index) and a last line
        ``FDE/HR(%): 0.69/27.4 ...`` in the paper's layout. A branch that is never best has no FDE:
        its cell is ``-``.
    """
    fde_list = [float(v) for v in fde.reshape(-1)]  # torchmetrics squeezes K = 1 to a 0-d tensor
    hit_rate = hit_rate.reshape(-1)
    order = sorted(range(len(fde_list)), key=lambda b: (math.isnan(fde_list[b]), fde_list[b]))
    lines = [f"{'rank':>4}  {'branch':>6}  {'FDE':>6}  {'HR(%)':>6}"]
    cells = []
    for rank, b in enumerate(order, start=1):
        hr = 100.0 * float(hit_rate[b])
        value = f"{fde_list[b]:.2f}" if math.isfinite(fde_list[b]) else "-"
        lines.append(f"{rank:>4}  {b:>6}  {value:>6}  {hr:>6.2f}")
        cells.append(f"{value}/{hr:.3g}")
    lines.append("FDE/HR(%): " + " ".join(cells))
    return "\n".join(lines)
