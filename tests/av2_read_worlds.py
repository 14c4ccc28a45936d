"""Read a multi-agent submission back with the official av2 classes, and score it with av2.

Run with a Python that has av2 (0.3.x; the project never imports it), e.g. the venv of
``tests/fixtures/make_world_metrics_fixture.py``::

    /tmp/av2venv/bin/python tests/av2_read_worlds.py SUBMISSION.parquet OUT.json [SPLIT_DIR]

Writes ``OUT.json``: ``{"scenarios": {scenario_id: {"prob": [K], "tracks": {track_id: [K][60][2]}}}}``
as ``ChallengeSubmission.from_parquet`` returns them (its validation runs on construction). With
``SPLIT_DIR`` (``<root>/val``, holding ``<scenario_id>/scenario_<scenario_id>.parquet``) also
``"metrics"``: for k = 6 and 1, av2's ``compute_world_fde`` / ``_ade`` / ``_brier_fde``
(``normalize=True``) / ``_misses`` (2 m) / ``_collisions`` (1 m) on the top-k worlds (stable
descending sort of the read-back probabilities) at the first ``np.argmin`` of the world FDE,
against the ground truth of av2's own loader; means over scenarios, misses and collisions over all
scored agents (the names of ``test_metrics.json``). ``"scored"``: each scenario's scored track ids
by av2's loader (SCORED_TRACK and FOCAL_TRACK).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def _scored(path: Path) -> dict[str, np.ndarray]:
    """{track_id: ground truth [60, 2]} of the scored tracks, by av2's loader."""
    from av2.datasets.motion_forecasting.data_schema import TrackCategory
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

    scenario = load_argoverse_scenario_parquet(path)
    out = {}
    for track in scenario.tracks:
        if track.category not in (TrackCategory.SCORED_TRACK, TrackCategory.FOCAL_TRACK):
            continue
        gt = np.full((60, 2), np.nan)
        for state in track.object_states:
            if 50 <= state.timestep < 110:
                gt[state.timestep - 50] = state.position
        out[track.track_id] = gt
    return out


def _metrics(predictions: dict, split_dir: Path) -> tuple[dict[str, float], dict[str, list[str]]]:
    from av2.datasets.motion_forecasting.eval import metrics as av2m

    sums: dict[str, float] = {}
    scored_ids: dict[str, list[str]] = {}
    agents = 0
    for scenario_id, (prob, tracks) in predictions.items():
        truth = _scored(split_dir / scenario_id / f"scenario_{scenario_id}.parquet")
        scored_ids[scenario_id] = sorted(truth)
        ids = sorted(tracks)
        traj = np.stack([tracks[t] for t in ids])  # [M, K, 60, 2]
        gt = np.stack([truth[t] for t in ids])
        agents += len(ids)
        for k in (6, 1):
            order = np.argsort(-np.asarray(prob), kind="stable")[:k]
            worlds, probs = traj[:, order], np.asarray(prob)[order]
            fde = av2m.compute_world_fde(worlds, gt)
            brier = av2m.compute_world_brier_fde(worlds, gt, probs, normalize=True)
            j = int(np.argmin(fde))
            values = {
                f"test_avgMinFDE_{k}": fde[j],
                f"test_avgMinADE_{k}": av2m.compute_world_ade(worlds, gt)[j],
                f"test_avgBrierMinFDE_{k}": brier[j],
                f"test_actorMR_{k}": av2m.compute_world_misses(worlds, gt, 2.0)[:, j].sum(),
                f"test_actorCR_{k}": av2m.compute_world_collisions(worlds, 1.0)[:, j].sum(),
            }
            for name, value in values.items():
                sums[name] = sums.get(name, 0.0) + float(value)
    count = len(predictions)
    means = {name: value / (agents if "actor" in name else count) for name, value in sums.items()}
    return means, scored_ids


def main(argv: list[str]) -> None:
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    submission = ChallengeSubmission.from_parquet(Path(argv[0]))
    out: dict = {"scenarios": {
        sid: {"prob": np.asarray(prob).tolist(),
              "tracks": {tid: np.asarray(t).tolist() for tid, t in tracks.items()}}
        for sid, (prob, tracks) in submission.predictions.items()}}
    if len(argv) > 2:
        out["metrics"], out["scored"] = _metrics(submission.predictions, Path(argv[2]))
    Path(argv[1]).write_text(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
