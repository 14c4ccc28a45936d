"""Argoverse 2 multi-agent ("multi-world") metrics: hand-computed cases and the official av2 values.

The hand cases use small coordinates, so every distance below is exact in float64. The av2 values
come from ``tests/fixtures/world_metrics_av2.json``, written by
``tests/fixtures/make_world_metrics_fixture.py`` with the official ``av2`` package's
``compute_world_*`` functions; the forecasts are regenerated here from the real AV2 scenes (read
with the project's reader) and the seeds in the fixture.
"""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from proin_pyg.metrics_multi import (
    ActorCollisionRate,
    ActorMissRate,
    AvgBrierMinFDE,
    AvgMinADE,
    AvgMinFDE,
    world_metric_collection,
    world_metrics,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures"
F = 3  # future steps of the hand cases


def _const(offsets: list[tuple[float, float]]) -> torch.Tensor:
    """[K, F, 2]: world k at the constant position offsets[k] (gt = 0 gives ADE = FDE = |offset|)."""
    return torch.tensor(offsets, dtype=torch.float64)[:, None, :].expand(-1, F, -1).clone()


def _path(points: list[tuple[float, float]]) -> torch.Tensor:
    """[F, 2] from F points."""
    return torch.tensor(points, dtype=torch.float64)


def _scene(traj: torch.Tensor, prob: list[float], y: torch.Tensor | None = None,
           valid: torch.Tensor | None = None, k: int = 6) -> dict[str, torch.Tensor]:
    """World metrics of one scene: traj [A, K, F, 2], gt zeros unless given."""
    y = torch.zeros(traj.shape[0], traj.shape[2], 2, dtype=torch.float64) if y is None else y
    valid = torch.ones(y.shape[:2], dtype=torch.bool) if valid is None else valid
    return world_metrics(traj, torch.tensor([prob], dtype=torch.float64), y, valid, k=k)


def _two_agents_joint() -> torch.Tensor:
    """Agent 0 and 1 (gt 0): world 0 errors (0, 3), mean 1.5; world 1 errors (1, 1), mean 1."""
    return torch.stack([_const([(0.0, 0.0), (1.0, 0.0)]), _const([(3.0, 0.0), (0.0, 1.0)])])


# ----------------------------------------------------------------------------------------------
# hand-computed rules
# ----------------------------------------------------------------------------------------------
def test_best_world_is_the_smallest_mean_fde_not_each_agents_best() -> None:
    out = _scene(_two_agents_joint(), [0.6, 0.2])
    assert out["best"].tolist() == [1]  # agent 0 alone would pick world 0
    assert out["avgMinFDE"].item() == pytest.approx(1.0)
    assert out["avgMinADE"].item() == pytest.approx(1.0)
    # p renormalised over the kept worlds: 0.2 / 0.8 = 0.25
    assert out["avgBrierMinFDE"].item() == pytest.approx(1.0 + 0.75**2)
    assert out["missed"].tolist() == [False, False]


def test_top_1_keeps_the_most_probable_world() -> None:
    out = _scene(_two_agents_joint(), [0.6, 0.2], k=1)
    assert out["best"].tolist() == [0]
    assert out["avgMinFDE"].item() == pytest.approx(1.5)
    assert out["avgBrierMinFDE"].item() == pytest.approx(1.5)  # p = 1 after renormalising
    assert out["missed"].tolist() == [False, True]  # agent 1 is 3 m off


def test_min_ade_is_the_world_ade_of_the_best_by_fde_world() -> None:
    # one agent, gt 0. World 0: (4,0) (4,0) (1,0): ADE 3, FDE 1. World 1: 0, 0, (2,0): ADE 2/3, FDE 2
    traj = torch.stack([_path([(4, 0), (4, 0), (1, 0)]), _path([(0, 0), (0, 0), (2, 0)])])[None]
    out = _scene(traj, [0.5, 0.5])
    assert out["best"].item() == 0 and out["avgMinFDE"].item() == pytest.approx(1.0)
    assert out["avgMinADE"].item() == pytest.approx(3.0)  # not the smaller world ADE 2/3
    # an FDE of exactly 2 m is not a miss (strict >)
    assert _scene(traj, [0.1, 0.9], k=1)["missed"].tolist() == [False]


def test_fde_ties_go_to_the_more_probable_world() -> None:
    traj = _const([(1.0, 0.0), (1.0, 0.0)])[None]  # two identical worlds
    out = _scene(traj, [0.3, 0.5])
    assert out["best"].item() == 1
    assert out["avgBrierMinFDE"].item() == pytest.approx(1.0 + (1.0 - 0.5 / 0.8) ** 2)


def test_probability_ties_keep_submission_order() -> None:
    six = _const([(3.0, 0.0)] * 5 + [(1.0, 0.0)])[None]
    assert _scene(six, [1 / 6] * 6, k=5)["avgMinFDE"].item() == pytest.approx(3.0)
    assert _scene(six, [1 / 6] * 6, k=6)["best"].item() == 5
    assert _scene(six, [0.2] * 6, k=1)["best"].item() == 0


def test_probabilities_need_not_sum_to_one() -> None:
    traj = _two_agents_joint()
    base = _scene(traj, [0.6, 0.2])
    for scale in (7.0, 0.01):
        scaled = _scene(traj, [0.6 * scale, 0.2 * scale])
        for key in ("avgMinFDE", "avgMinADE", "avgBrierMinFDE", "p_best"):
            assert scaled[key].item() == pytest.approx(base[key].item())
    assert base["p_best"].item() == pytest.approx(0.25)


def test_collisions_are_forecast_against_forecast_at_the_same_step_under_1m() -> None:
    a = _path([(0, 0), (1, 0), (2, 0)])
    y = torch.zeros(2, F, 2, dtype=torch.float64)
    cases = {  # agent 1's forecast -> collided
        "crosses at step 1 (0.5 m)": (_path([(2, 0), (1, 0.5), (0, 0)]), True),
        "same places, other steps": (_path([(2, 0), (5, 5), (0, 0)]), False),
        "exactly 1 m away": (a + torch.tensor([1.0, 0.0], dtype=torch.float64), False),
        "0.5 m away": (a + torch.tensor([0.0, 0.5], dtype=torch.float64), True),
    }
    for name, (b, collided) in cases.items():
        out = _scene(torch.stack([a, b])[:, None], [1.0], y=y)
        assert out["collided"].tolist() == [collided, collided], name
    # the ground truth plays no part: identical gts, forecasts 3 m apart
    far = torch.stack([a, a + 3.0])[:, None]
    assert _scene(far, [1.0], y=torch.stack([a, a]))["collided"].tolist() == [False, False]
    # one agent never collides
    assert _scene(a[None, None], [1.0], y=y[:1])["collided"].tolist() == [False]


def test_collisions_are_those_of_the_best_world_only() -> None:
    a = _path([(0, 0), (1, 0), (2, 0)])
    c = a + torch.tensor([0.0, 10.0], dtype=torch.float64)
    y = torch.stack([a, a, c])  # agents 0 and 1 share a ground truth; agent 2 is 10 m away
    # world 0: agents 0 and 1 on top of each other, 7 m off; world 1: 4.2 m and 0.85 m off, 3.4 m apart
    traj = torch.stack([torch.stack([a + 5.0, a + 3.0]), torch.stack([a + 5.0, a + 0.6]),
                        torch.stack([c, c])])
    out = _scene(traj, [0.5, 0.5], y=y)
    assert out["best"].item() == 1 and out["collided"].tolist() == [False, False, False]
    assert _scene(traj, [0.5, 0.5], y=y, k=1)["collided"].tolist() == [True, True, False]
    # world 1 exact: agents 0 and 1 now meet in the best world
    traj[0, 1], traj[1, 1] = a, a
    out = _scene(traj, [0.5, 0.5], y=y)
    assert out["best"].item() == 1 and out["collided"].tolist() == [True, True, False]


def test_an_agent_without_a_full_future_is_left_out_and_counted() -> None:
    traj = _two_agents_joint()
    extra = torch.full((1, 2, F, 2), float("nan"), dtype=torch.float64)  # its forecast is ignored
    y = torch.zeros(3, F, 2, dtype=torch.float64)
    valid = torch.ones(3, F, dtype=torch.bool)
    valid[2, 1] = False
    out = _scene(torch.cat([traj, extra]), [0.6, 0.2], y=y, valid=valid)
    # the values of the two-agent scene (test_best_world_is_the_smallest_mean_fde_...)
    for key, value in (("avgMinFDE", 1.0), ("avgMinADE", 1.0), ("avgBrierMinFDE", 1.5625), ("best", 1)):
        assert out[key].item() == pytest.approx(value), key
    assert out["collided"].tolist() == [False, False, False]
    assert out["counted"].tolist() == [True, True, False] and out["num_agents"].tolist() == [2]
    metric = ActorMissRate(k=1)
    metric.update(torch.cat([traj, extra]), torch.tensor([[0.6, 0.2]]), y, valid)
    assert metric.compute().item() == pytest.approx(0.5) and metric.num_incomplete.item() == 1


def test_a_non_finite_forecast_is_a_miss_and_left_out_of_the_means() -> None:
    traj = torch.stack([_two_agents_joint(), _two_agents_joint()]).flatten(0, 1)  # 2 scenes
    scene = torch.tensor([0, 0, 1, 1])
    prob = torch.tensor([[0.6, 0.2], [0.6, 0.2]], dtype=torch.float64)
    y = torch.zeros(4, F, 2, dtype=torch.float64)
    valid = torch.ones(4, F, dtype=torch.bool)
    for bad in (float("nan"), float("inf")):
        broken = traj.clone()
        broken[3, 1, 2, 0] = bad  # scene 1, agent 1, world 1 (the less probable one)
        six = world_metrics(broken, prob, y, valid, scene, k=6)
        assert six["non_finite"].tolist() == [False, True]
        assert six["missed"].tolist() == [False, False, True, True]
        assert torch.isnan(six["avgMinFDE"][1])
        one = world_metrics(broken, prob, y, valid, scene, k=1)  # world 1 is not kept at K = 1
        assert one["non_finite"].tolist() == [False, False]
        assert one["avgMinFDE"].tolist() == pytest.approx([1.5, 1.5])
        metrics = world_metric_collection()
        metrics.update(broken, prob, y, valid, scene)
        values = {key: value.item() for key, value in metrics.compute().items()}
        assert values["avgMinFDE_6"] == pytest.approx(1.0)  # the finite scene only, not NaN
        assert values["avgBrierMinFDE_6"] == pytest.approx(1.5625)
        assert values["actorMR_6"] == pytest.approx(0.5)  # scene 1's two agents count as misses
        assert values["actorMR_1"] == pytest.approx(0.5)  # agent 1 of each scene, 3 m off
        assert values["avgMinFDE_1"] == pytest.approx(1.5)
        assert metrics["avgMinFDE_6"].num_non_finite.item() == 1
    broken_prob = prob.clone()
    broken_prob[0, 1] = float("nan")  # a probability orders the kept worlds at every K
    for k in (6, 1):
        assert world_metrics(traj, broken_prob, y, valid, scene, k=k)["non_finite"].tolist() == [True, False]


def test_scenes_of_a_batch_do_not_mix() -> None:
    a = _path([(0, 0), (1, 0), (2, 0)])
    traj = torch.stack([a, a, a + 0.5])[:, None]  # agents 0 | 1, 2: agents 0 and 1 overlap
    y = torch.stack([a, a, a])
    out = world_metrics(traj, torch.ones(2, 1), y, torch.ones(3, F, dtype=torch.bool),
                        torch.tensor([0, 1, 1]))
    assert out["collided"].tolist() == [False, True, True]
    assert out["avgMinFDE"].tolist() == pytest.approx([0.0, 0.5 * 2**0.5 / 2])


def test_metric_classes_average_scenes_and_count_agents() -> None:
    a = _path([(0, 0), (1, 0), (2, 0)])
    # scene 0: the joint two-agent case (K = 2). Scene 1: one agent, 3 m off in both worlds.
    traj = torch.cat([_two_agents_joint(), _const([(3.0, 0.0), (0.0, 3.0)])[None] + a])
    y = torch.cat([torch.zeros(2, F, 2, dtype=torch.float64), a[None]])
    prob = torch.tensor([[0.6, 0.2], [0.5, 0.5]], dtype=torch.float64)
    valid = torch.ones(3, F, dtype=torch.bool)
    expected = {
        "avgMinFDE_6": (1.0 + 3.0) / 2, "avgMinADE_6": (1.0 + 3.0) / 2,
        "avgBrierMinFDE_6": (1.5625 + 3.25) / 2, "actorMR_6": 1 / 3, "actorCR_6": 0.0,
        "avgMinFDE_1": (1.5 + 3.0) / 2, "avgBrierMinFDE_1": (1.5 + 3.0) / 2, "actorMR_1": 2 / 3,
    }
    metrics = world_metric_collection()
    metrics.update(traj, prob, y, valid, torch.tensor([0, 0, 1]))
    values = metrics.compute()
    for key, value in expected.items():
        assert values[key].item() == pytest.approx(value), key
    assert set(values) == {f"{m}_{k}" for k in (6, 1) for m in
                           ("avgMinADE", "avgMinFDE", "avgBrierMinFDE", "actorMR", "actorCR")}
    for cls, key in ((AvgMinADE, "avgMinADE_6"), (AvgMinFDE, "avgMinFDE_6"),
                     (AvgBrierMinFDE, "avgBrierMinFDE_6"), (ActorMissRate, "actorMR_6"),
                     (ActorCollisionRate, "actorCR_6")):
        single = cls(k=6)
        single.update(traj, prob, y, valid, torch.tensor([0, 0, 1]))
        assert single.compute().item() == pytest.approx(expected[key])


def test_states_merge_and_reduce_by_sum() -> None:
    """Two halves merged by the state reductions (what DDP sync does) == one update on all."""
    gen = torch.Generator().manual_seed(0)
    scene = torch.tensor([0, 0, 0, 1, 2, 2, 3, 3, 3, 3])
    traj = torch.randn(10, 6, 5, 2, generator=gen, dtype=torch.float64).cumsum(dim=2)
    prob = torch.rand(4, 6, generator=gen, dtype=torch.float64)
    y = torch.randn(10, 5, 2, generator=gen, dtype=torch.float64).cumsum(dim=1)
    valid = torch.ones(10, 5, dtype=torch.bool)
    whole, first, second = world_metric_collection(), world_metric_collection(), world_metric_collection()
    whole.update(traj, prob, y, valid, scene)
    first.update(traj[:4], prob[:2], y[:4], valid[:4], scene[:4])
    second.update(traj[4:], prob[2:], y[4:], valid[4:], scene[4:] - 2)
    for m, o in zip(first.values(), second.values()):
        m.merge_state(o)
        assert all(fn is not None for fn in m._reductions.values())
        for name, fn in m._reductions.items():
            assert fn(torch.stack([torch.tensor(1.0), torch.tensor(2.0)])).item() == 3.0, name
    a, b = whole.compute(), first.compute()
    for key in a:
        torch.testing.assert_close(a[key], b[key])


def test_the_function_needs_no_host_sync() -> None:
    """On meta tensors any .item(), nonzero or bool() of a value raises: none is used."""
    meta = torch.device("meta")
    out = world_metrics(torch.empty(7, 6, 60, 2, device=meta), torch.empty(3, 6, device=meta),
                        torch.empty(7, 60, 2, device=meta),
                        torch.empty(7, 60, dtype=torch.bool, device=meta),
                        torch.empty(7, dtype=torch.long, device=meta), k=6)
    assert out["avgMinFDE"].shape == (3,) and out["missed"].shape == (7,)


# ----------------------------------------------------------------------------------------------
# the official av2 values on real scenes
# ----------------------------------------------------------------------------------------------
def _fixture_module():
    spec = importlib.util.spec_from_file_location("make_world_metrics_fixture",
                                                  FIXTURES / "make_world_metrics_fixture.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def av2_reference() -> dict:
    return json.loads((FIXTURES / "world_metrics_av2.json").read_text())


@pytest.fixture(scope="module")
def real_scenes(av2_root: Path, av2_reference: dict) -> dict[str, tuple[list[str], np.ndarray]]:
    """scenario id -> (scored track ids, gt float64 [A, 60, 2]), read with the project's reader."""
    from proin_pyg.data.av2 import read_av2_scenario

    scenes = {}
    for entry in av2_reference["scenes"]:
        tracks = read_av2_scenario(av2_root / entry["path"])
        scored = np.flatnonzero(tracks.scored)
        assert tracks.valid[scored, tracks.num_hist:].all()
        ids = [tracks.track_ids[i] for i in scored]
        scenes[entry["scenario_id"]] = (ids, tracks.positions[scored, tracks.num_hist:])
    return scenes


def test_real_scenes_match_the_fixture(av2_reference: dict, real_scenes: dict) -> None:
    """The project's reader gives the scored agents and futures that av2's loader gave."""
    make = _fixture_module()
    assert len(av2_reference["scenes"]) == 22  # 16 train + 6 val
    for entry in av2_reference["scenes"]:
        ids, gt = real_scenes[entry["scenario_id"]]
        assert ids == entry["scored_track_ids"]
        assert make.digest(gt) == entry["gt_sha256"]


def test_world_metrics_equal_av2_on_real_scenes(av2_reference: dict, real_scenes: dict) -> None:
    make = _fixture_module()
    worst = 0.0
    per_metric = {"avgMinFDE": [], "avgMinADE": [], "avgBrierMinFDE": []}
    for case in av2_reference["cases"]:
        ids, gt = real_scenes[case["scenario_id"]]
        traj, prob, keep = make.make_case(gt, case["kind"], case["seed"])
        assert make.digest(traj) == case["traj_sha256"] and make.digest(prob) == case["prob_sha256"]
        valid = np.ones(gt.shape[:2], dtype=bool)
        valid[~keep] = False
        for k in (6, 1):
            ref = case[f"k{k}"]
            out = world_metrics(torch.from_numpy(traj), torch.from_numpy(prob)[None],
                                torch.from_numpy(gt), torch.from_numpy(valid), k=k)
            where = f"{case['scenario_id']} {case['kind']} K={k}"
            if ref["non_finite"]:  # av2 gives NaN there; the project's rule: misses, left out
                assert out["non_finite"].item() and out["missed"][keep].all(), where
                assert torch.isnan(out["avgMinFDE"]).item(), where
                continue
            assert out["best"].item() == ref["best"], where
            for key in per_metric:
                worst = max(worst, abs(out[key].item() - ref[key]))
            assert out["missed"][keep].tolist() == ref["missed"], where
            assert out["collided"][keep].tolist() == ref["collided"], where
    print(f"max deviation from av2: {worst:.3g} m")
    assert worst < 1e-9


def test_metric_classes_equal_av2_aggregates(av2_reference: dict, real_scenes: dict) -> None:
    """All cases in batches of scenes, against av2's per-scene values averaged (and agents counted)."""
    make = _fixture_module()
    metrics = world_metric_collection()
    cases = av2_reference["cases"]
    for start in range(0, len(cases), 5):
        batch = cases[start:start + 5]
        parts = [make.make_case(real_scenes[c["scenario_id"]][1], c["kind"], c["seed"]) for c in batch]
        gts = [real_scenes[c["scenario_id"]][1] for c in batch]
        scene = torch.cat([torch.full((len(g),), i) for i, g in enumerate(gts)])
        valid = torch.from_numpy(np.concatenate([np.repeat(keep[:, None], g.shape[1], 1)
                                                 for (_, _, keep), g in zip(parts, gts)]))
        metrics.update(torch.from_numpy(np.concatenate([p[0] for p in parts])),
                       torch.from_numpy(np.stack([p[1] for p in parts])),
                       torch.from_numpy(np.concatenate(gts)), valid, scene)
    values = metrics.compute()
    worst = 0.0
    for key, ref in av2_reference["aggregates"].items():
        metric = metrics[key]  # the float64 mean of its sum states, before compute's float32
        exact = getattr(metric, metric._sum_name) / getattr(metric, metric._count_name)
        worst = max(worst, abs(exact.item() - ref))
        assert values[key].item() == pytest.approx(ref, rel=1e-6), key
    print(f"max deviation of the aggregates from av2: {worst:.3g}")
    assert worst < 1e-12
    assert metrics["actorMR_6"].num_incomplete.item() == av2_reference["num_left_out"]
