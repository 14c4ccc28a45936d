"""Self-ensemble of hydra heads by k-means (paper §IV-D: 8 decoders, k-means into 6 modes).

All the ``M = H * K`` candidate trajectories of an agent are clustered into ``num_modes`` clusters,
batched over agents (no loop over agents). Choices, all deterministic (no randomness):

* **Features** (``features=``): ``'endpoint'`` (default) clusters the final positions ``[F-1]``,
  the quantity minFDE / MR are scored on; ``'trajectory'`` clusters the flattened ``F * 2`` path.
* **Weighted k-means**: every candidate is weighted by its probability, so centres are the
  probability-weighted means of their members (unweighted mean if all members have probability 0).
* **Initialisation**: the highest-probability candidate first, then greedy weighted farthest-point
  (the argmax of ``p_i * min_c ||f_i - c||^2``, i.e. k-means++ with the sampling replaced by an
  argmax); ties go to the lowest index.
* **Iterations**: Lloyd steps, at most ``iters``, stopping early once no assignment changes.
  Assignment ties go to the lowest cluster index.
* **Empty clusters**: during the iterations an empty cluster is re-seeded with the candidate
  farthest from its own centre (the j-th empty cluster, in index order, takes the j-th farthest);
  one that stays empty (fewer distinct candidates than clusters) is output as a copy of the
  candidate nearest its centre, with probability 0.
* **Output**: cluster trajectory = probability-weighted mean of the member trajectories; cluster
  probability = sum of member probabilities / sum of all probabilities (so it sums to 1 even though
  H softmaxed heads sum to H); clusters are sorted by probability, highest first (stable).
"""
from __future__ import annotations

import torch
from torch import Tensor

FEATURES = ("endpoint", "trajectory")


def _features(traj: Tensor, features: str) -> Tensor:
    """``traj [N, M, F, 2]`` -> ``[N, M, D]`` (D = 2 or F*2)."""
    if features == "endpoint":
        return traj[:, :, -1, :]
    if features == "trajectory":
        return traj.flatten(2)
    raise ValueError(f"features must be one of {FEATURES}, got {features!r}")


def _sq_dist(x: Tensor, c: Tensor) -> Tensor:
    """Squared distances ``x [N, M, D]``, ``c [N, K, D]`` -> ``[N, M, K]`` (explicit differences,
    exact and order-independent unlike the matmul expansion)."""
    return (x[:, :, None, :] - c[:, None, :, :]).pow(2).sum(-1)


def _init_centres(x: Tensor, w: Tensor, k: int) -> Tensor:
    """Deterministic weighted farthest-point seeding. ``x [N, M, D]``, ``w [N, M]`` -> ``[N, K, D]``."""
    n, _, d = x.shape
    ar = torch.arange(n, device=x.device)
    first = w.argmax(dim=1)
    centres = [x[ar, first]]
    min_d = (x - centres[0][:, None]).pow(2).sum(-1)  # [N, M]
    for _ in range(1, k):
        score = w * min_d
        # if every weighted score is 0 (e.g. zero-probability candidates), fall back to distances
        score = torch.where(score.amax(1, keepdim=True) > 0, score, min_d)
        nxt = x[ar, score.argmax(dim=1)]
        centres.append(nxt)
        min_d = torch.minimum(min_d, (x - nxt[:, None]).pow(2).sum(-1))
    return torch.stack(centres, dim=1).reshape(n, k, d)


def _weighted_means(values: Tensor, onehot: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-cluster probability-weighted means (unweighted if a cluster's weight is 0).

    ``values [N, M, D]``, ``onehot [N, M, K]``, ``w [N, M]`` -> means ``[N, K, D]``,
    weight sums ``[N, K]``, member counts ``[N, K]``.
    """
    ww = onehot * w[:, :, None]
    wsum = ww.sum(1)
    count = onehot.sum(1)
    weighted = torch.einsum("nmk,nmd->nkd", ww, values) / wsum.clamp_min(1e-30)[..., None]
    plain = torch.einsum("nmk,nmd->nkd", onehot, values) / count.clamp_min(1.0)[..., None]
    return torch.where((wsum > 0)[..., None], weighted, plain), wsum, count


def _reseed_empty(x: Tensor, centres: Tensor, labels: Tensor, count: Tensor) -> Tensor:
    """Move empty clusters' centres onto the candidates farthest from their own centre."""
    empty = count == 0  # [N, K]
    if not bool(empty.any()):
        return centres
    n, m, _ = x.shape
    k = centres.shape[1]
    own = (x - centres.gather(1, labels[..., None].expand_as(x))).pow(2).sum(-1)  # [N, M]
    far_d, far_i = own.sort(dim=1, descending=True, stable=True)
    rank = (empty.cumsum(1) - 1).clamp(0, m - 1)  # j-th empty cluster -> j-th farthest
    cand_i = far_i.gather(1, rank)
    ok = empty & (far_d.gather(1, rank) > 0) & (empty.cumsum(1) <= m)
    cand = x.gather(1, cand_i[..., None].expand(n, k, x.shape[2]))
    return torch.where(ok[..., None], cand, centres)


def kmeans_ensemble(traj: Tensor, prob: Tensor, num_modes: int = 6, iters: int = 50,
                    features: str = "endpoint") -> tuple[Tensor, Tensor]:
    """Cluster ``M`` candidate trajectories per agent into ``num_modes`` (see the module docstring).

    Args:
        traj: ``[N, M, F, 2]`` candidates (e.g. ``M = H * K`` from H heads).
        prob: ``[N, M]`` candidate probabilities (>= 0).
        num_modes: K, the number of output modes (``M >= K`` required).
        iters: maximum number of Lloyd iterations.
        features: ``'endpoint'`` or ``'trajectory'``.

    Returns:
        ``traj [N, K, F, 2]`` (weighted means of the members) and ``prob [N, K]`` (summing to 1),
        sorted by probability, highest first.
    """
    if traj.ndim != 4 or traj.shape[-1] != 2 or prob.shape != traj.shape[:2]:
        raise ValueError(f"need traj [N, M, F, 2] and prob [N, M], got {tuple(traj.shape)} "
                         f"and {tuple(prob.shape)}")
    n, m, f, _ = traj.shape
    k = num_modes
    if m < k:
        raise ValueError(f"cannot cluster {m} candidates into {k} modes")
    if n == 0:
        return traj.new_zeros(0, k, f, 2), prob.new_zeros(0, k)
    x = _features(traj.detach(), features).float()
    w = prob.detach().float().clamp_min(0)
    centres = _init_centres(x, w, k)
    labels = _sq_dist(x, centres).argmin(-1)
    for _ in range(iters):
        onehot = torch.nn.functional.one_hot(labels, k).to(x.dtype)
        centres, _, count = _weighted_means(x, onehot, w)
        centres = _reseed_empty(x, centres, labels, count)
        new_labels = _sq_dist(x, centres).argmin(-1)
        if torch.equal(new_labels, labels):
            break
        labels = new_labels
    return _finalise(traj, prob, x, centres, labels, k)


def _finalise(traj: Tensor, prob: Tensor, x: Tensor, centres: Tensor, labels: Tensor,
              k: int) -> tuple[Tensor, Tensor]:
    n, m, f, _ = traj.shape
    onehot = torch.nn.functional.one_hot(labels, k).to(traj.dtype)
    w = prob.clamp_min(0).to(traj.dtype)
    mean_traj, wsum, count = _weighted_means(traj.reshape(n, m, f * 2), onehot, w)
    # clusters that stayed empty: copy of the candidate nearest their centre, probability 0
    nearest = _sq_dist(x, centres).argmin(1)  # [N, K]
    fallback = traj.reshape(n, m, f * 2).gather(1, nearest[..., None].expand(n, k, f * 2))
    empty = count == 0
    mean_traj = torch.where(empty[..., None], fallback, mean_traj).reshape(n, k, f, 2)
    total = wsum.sum(1, keepdim=True)
    out_prob = torch.where(total > 0, wsum / total.clamp_min(1e-30), count / m)
    out_prob, order = out_prob.sort(dim=1, descending=True, stable=True)
    mean_traj = mean_traj.gather(1, order[:, :, None, None].expand(n, k, f, 2))
    return mean_traj, out_prob


def flatten_heads(traj: Tensor, prob: Tensor) -> tuple[Tensor, Tensor]:
    """``traj [H, N, K, F, 2]``, ``prob [H, N, K]`` -> every agent's H·K candidates, head-major:
    ``[N, H*K, F, 2]``, ``[N, H*K]``."""
    h, n, k, f, _ = traj.shape
    return traj.permute(1, 0, 2, 3, 4).reshape(n, h * k, f, 2), prob.permute(1, 0, 2).reshape(n, h * k)


def ensemble_heads(traj: Tensor, prob: Tensor, num_modes: int = 6, iters: int = 50,
                   features: str = "endpoint") -> tuple[Tensor, Tensor]:
    """Network output layout ``traj [H, N, K, F, 2]``, ``prob [H, N, K]`` -> ``[N, K', F, 2]``, ``[N, K']``.

    With H = 1 and ``num_modes == K`` the clustering is skipped and the head is returned as is
    (sorted by probability, no clustering needed).
    """
    h, _, k, _, _ = traj.shape
    flat_t, flat_p = flatten_heads(traj, prob)
    if h * k == num_modes:
        p = flat_p / flat_p.sum(1, keepdim=True).clamp_min(1e-30)
        p, order = p.sort(dim=1, descending=True, stable=True)
        return flat_t.gather(1, order[:, :, None, None].expand_as(flat_t)), p
    return kmeans_ensemble(flat_t, flat_p, num_modes, iters, features)
