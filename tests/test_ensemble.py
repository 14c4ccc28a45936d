"""k-means self-ensemble (paper §IV-D)."""
from __future__ import annotations

import pytest
import torch

from proin_pyg.ensemble import _reseed_empty, ensemble_heads, kmeans_ensemble

F = 30


def _line(end: torch.Tensor) -> torch.Tensor:
    """[..., 2] endpoints -> [..., F, 2] straight paths from the origin."""
    s = torch.linspace(1.0 / F, 1.0, F, dtype=torch.float64)
    return end[..., None, :] * s[:, None]


def _separable(seed: int, groups: int = 6, per: int = 8):
    """6 groups of 8 candidates, endpoints ~100 m apart, shuffled; returns inputs and group labels."""
    g = torch.Generator().manual_seed(seed)
    angles = torch.arange(groups, dtype=torch.float64) * (2 * torch.pi / groups)
    centres = 100 * torch.stack([angles.cos(), angles.sin()], -1)
    labels = torch.arange(groups).repeat_interleave(per)[torch.randperm(groups * per, generator=g)]
    ends = centres[labels] + torch.randn(groups * per, 2, generator=g, dtype=torch.float64)
    traj = _line(ends) + 0.1 * torch.randn(groups * per, F, 2, generator=g, dtype=torch.float64)
    prob = 0.1 + torch.rand(groups * per, generator=g, dtype=torch.float64)
    return traj, prob, labels


def _by_hand(traj, prob, labels, groups=6):
    means, sums = [], []
    for c in range(groups):
        m = labels == c
        w = prob[m]
        means.append((traj[m] * w[:, None, None]).sum(0) / w.sum())
        sums.append(w.sum() / prob.sum())
    sums = torch.stack(sums)
    order = sums.argsort(descending=True)
    return torch.stack(means)[order], sums[order]


@pytest.mark.parametrize("features", ["endpoint", "trajectory"])
def test_recovers_separable_groups(features):
    cases = [_separable(s) for s in range(4)]
    traj = torch.stack([c[0] for c in cases])
    prob = torch.stack([c[1] for c in cases])
    out_t, out_p = kmeans_ensemble(traj, prob, num_modes=6, features=features)
    assert out_t.shape == (4, 6, F, 2) and out_p.shape == (4, 6)
    for n, (t, p, labels) in enumerate(cases):
        want_t, want_p = _by_hand(t, p, labels)
        torch.testing.assert_close(out_p[n], want_p)
        torch.testing.assert_close(out_t[n], want_t)
    torch.testing.assert_close(out_p.sum(1), torch.ones(4, dtype=torch.float64))


def test_deterministic_and_batched_equals_single():
    g = torch.Generator().manual_seed(0)
    traj = torch.randn(5, 48, F, 2, generator=g).cumsum(2)
    prob = torch.rand(5, 48, generator=g)
    a = kmeans_ensemble(traj, prob)
    b = kmeans_ensemble(traj.clone(), prob.clone())
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    for n in range(5):
        one = kmeans_ensemble(traj[n:n + 1], prob[n:n + 1])
        torch.testing.assert_close(one[0][0], a[0][n])
        torch.testing.assert_close(one[1][0], a[1][n])
    assert torch.all(a[1][:, :-1] >= a[1][:, 1:])  # sorted, highest first
    torch.testing.assert_close(a[1].sum(1), torch.ones(5))


def test_fewer_distinct_candidates_than_modes():
    """3 distinct candidates (each repeated 4x) into 6 modes: 3 clusters stay empty."""
    ends = torch.tensor([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0]]).repeat(4, 1)  # [12, 2]
    traj = _line(ends.double()).float()[None]
    prob = torch.tensor([0.4, 0.2, 0.1] * 4)[None]
    out_t, out_p = kmeans_ensemble(traj, prob)
    torch.testing.assert_close(out_p[0], torch.tensor([4 / 7, 2 / 7, 1 / 7, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(out_t[0, :3], traj[0, :3])
    assert torch.isfinite(out_t).all()
    # the empty modes are copies of candidates
    for k in range(3, 6):
        assert any(torch.equal(out_t[0, k], traj[0, i]) for i in range(3))
    again = kmeans_ensemble(traj, prob)
    assert torch.equal(out_t, again[0]) and torch.equal(out_p, again[1])


def test_reseed_empty_cluster_takes_farthest_candidate():
    x = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [0.0, 9.0]]])  # [1, 4, 2]
    centres = torch.tensor([[[0.5, 0.0], [100.0, 100.0], [4.0, 3.0]]])
    labels = torch.tensor([[0, 0, 2, 2]])
    count = torch.tensor([[2.0, 0.0, 2.0]])
    new = _reseed_empty(x, centres, labels, count)
    # distances to own centre: 0.25, 0.25, 10, 52 -> the empty cluster 1 takes candidate 3
    torch.testing.assert_close(new[0, 1], x[0, 3])
    torch.testing.assert_close(new[0, [0, 2]], centres[0, [0, 2]])


def test_zero_probabilities_and_errors():
    traj = torch.randn(2, 12, F, 2, generator=torch.Generator().manual_seed(3))
    out_t, out_p = kmeans_ensemble(traj, torch.zeros(2, 12))
    assert torch.isfinite(out_t).all()
    torch.testing.assert_close(out_p.sum(1), torch.ones(2))
    with pytest.raises(ValueError, match="cannot cluster"):
        kmeans_ensemble(traj[:, :4], torch.ones(2, 4))
    with pytest.raises(ValueError, match="features"):
        kmeans_ensemble(traj, torch.ones(2, 12), features="midpoint")
    with pytest.raises(ValueError, match="prob"):
        kmeans_ensemble(traj, torch.ones(2, 11))
    empty = kmeans_ensemble(torch.zeros(0, 12, F, 2), torch.zeros(0, 12))
    assert empty[0].shape == (0, 6, F, 2) and empty[1].shape == (0, 6)


def test_ensemble_heads_layout():
    g = torch.Generator().manual_seed(1)
    traj = torch.randn(8, 3, 6, F, 2, generator=g)
    prob = torch.softmax(torch.randn(8, 3, 6, generator=g), -1)
    out_t, out_p = ensemble_heads(traj, prob)
    assert out_t.shape == (3, 6, F, 2) and out_p.shape == (3, 6)
    flat_t = traj.permute(1, 0, 2, 3, 4).reshape(3, 48, F, 2)
    ref = kmeans_ensemble(flat_t, prob.permute(1, 0, 2).reshape(3, 48))
    assert torch.equal(out_t, ref[0]) and torch.equal(out_p, ref[1])
    single_t, single_p = ensemble_heads(traj[:1], prob[:1])  # H = 1: sorted head 0
    order = prob[0].argsort(dim=1, descending=True, stable=True)
    torch.testing.assert_close(single_p, prob[0].gather(1, order))
    torch.testing.assert_close(single_t[1, 0], traj[0, 1, order[1, 0]])
