"""``ofa collect`` end to end: the sim, robot and planner on a private router, the scripted
expert streaming through the robot service, the episode recorded into a dataset on disk."""

from __future__ import annotations

import numpy as np

from ofa.collect import collect
from services.policy.dataset import Dataset
from shared.objects.catalog import load_catalog
from shared.objects.scenes import make_scene
from shared.robot import description as d


def test_collect_records_the_first_attempt_after_start_up_and_resumes_after_it(tmp_path):
    out = tmp_path / "grasp_cup"
    first = collect("grasp_cup", episodes=1, out=out, seed=0, runs_root=tmp_path / "runs", progress=False)
    # the very first query after start-up: the planner must already hold the reset's camera frame
    assert first["attempt_log"][0].get("error") is None, first["attempt_log"][0]
    assert first["attempts"] == 1 and first["episodes"] == 1

    dataset = Dataset(out)
    assert dataset.num_episodes == 1
    meta = dataset.episodes[0]
    # the instance the scene drew, never the held-out one; T_m came from perception's estimate,
    # whose error the demonstrator corrected (the camera's calibration error: millimetres)
    assert meta["seed"] == 0 and meta["success"] and meta["object"] == make_scene("grasp_cup", "in", 0).target.name
    assert not load_catalog().get(meta["object"]).held_out
    assert 0.0 < meta["estimate_error_mm"] < 20.0
    episode = dataset.episode(0)
    frames = len(episode["action"])
    assert frames > 20
    assert episode["observation.state"].shape == (frames, d.CANONICAL_DOF)
    assert np.all(np.isfinite(episode["action"]))
    # the arm moved: the recorded states follow the expert's commands
    assert np.ptp(episode["observation.state"], axis=0).max() > 0.2

    again = collect("grasp_cup", episodes=2, out=out, seed=0, runs_root=tmp_path / "runs", progress=False)
    assert again["attempt_log"][0]["seed"] == 1          # resumed after the saved attempt
    assert Dataset(out).num_episodes == 2
