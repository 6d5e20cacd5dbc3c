"""Image ablations (``ofa eval --image-ablation``): the model receives the replaced images."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from ofa.evaluate import check_arguments
from ofa.rollout import LocalRobot
from services.policy.ablation import GREY, ImageAblation
from services.policy.inference import Policy
from services.policy.node import SHIPPED_CHECKPOINT
from services.policy.runner import RunSettings, run_closed_loop
from services.sim.world import SimWorld
from shared.geometry import pose_from_transform
from shared.messages import RobotState
from shared.objects.scenes import EVAL_SEED, make_scene
from shared.robot import description as d


def observation(value: int, chunk: int = 0) -> dict:
    images = np.full((1, 8, 8, 3), value, dtype=np.uint8)
    images[0, 0, 0, 0] = chunk    # tells the chunks of a run apart
    return {"images": images, "state": np.arange(5, dtype=np.float32), "boxes": np.zeros((1, 4), int)}


def test_grey_replaces_every_image_and_keeps_the_proprioception():
    ablation = ImageAblation("grey")
    ablation.begin_run()
    seen = ablation.apply(observation(7))
    assert np.all(seen["images"] == GREY) and seen["images"].shape == (1, 8, 8, 3)
    np.testing.assert_array_equal(seen["state"], np.arange(5))
    assert ablation.ablated


def test_shuffle_gives_each_run_the_images_of_the_run_before_chunk_by_chunk():
    ablation = ImageAblation("shuffle")
    ablation.begin_run()                       # the first run has no run before it: it donates
    first = [ablation.apply(observation(10, chunk)) for chunk in range(3)]
    assert not ablation.ablated and all(o["images"][0, 1, 1, 0] == 10 for o in first)
    ablation.begin_run()
    second = [ablation.apply(observation(20, chunk)) for chunk in range(4)]
    assert ablation.ablated
    assert [int(o["images"][0, 0, 0, 0]) for o in second] == [0, 1, 2, 2]   # ran out: its last
    assert all(o["images"][0, 1, 1, 0] == 10 for o in second)
    ablation.begin_run()                       # and the second run donates to the third
    assert ablation.apply(observation(30))["images"][0, 1, 1, 0] == 20


def test_an_unknown_ablation_is_refused_before_anything_runs():
    with pytest.raises(ValueError, match="grey, shuffle"):
        ImageAblation("blur")
    with pytest.raises(ValueError, match="image ablation"):
        check_arguments(SHIPPED_CHECKPOINT, "grasp_cup", image_ablation="blur")


@pytest.mark.parametrize("kind", ["none", "grey"])
def test_the_model_receives_the_ablated_image_in_a_closed_loop_run(kind):
    """The shipped policy in the twin: what reaches its model is the camera's crop, or grey."""
    world = SimWorld(renderer="tiny", camera_size=(320, 180))
    try:
        world.reset(make_scene("grasp_cup", "in", EVAL_SEED))
        robot = LocalRobot(world)
        policy = Policy.load(SHIPPED_CHECKPOINT, device="cpu", threads=1)
        received = []
        predict = policy.predict
        policy.predict = lambda obs: (received.append(obs["images"].copy()), predict(obs))[1]

        def observe():
            q = world.joint_state()[0]
            palms = np.array([np.concatenate(pose_from_transform(robot.kinematics.frame_pose(q, d.palm_frame(s))))
                              for s in d.SIDES])
            return world.render_camera("left"), RobotState(world.time, world.tick, "idle", 0, q, np.zeros_like(q),
                                                           palms, palms)

        ablation = ImageAblation(kind)
        ablation.begin_run()
        start = observe()[1].palm_poses
        result = run_closed_loop(policy, np.array(start), observe, lambda action, step: None, robot.kinematics,
                                 RunSettings(max_duration_s=1.0 / policy.fps), threading.Event(),
                                 ablate=None if kind == "none" else ablation.apply)
        assert result.chunks == 1 and len(received) == 1
        if kind == "grey":
            assert np.all(received[0] == GREY)
        else:
            assert received[0].std() > 5     # a real crop: the table, the hand
    finally:
        world.close()


def test_a_run_says_which_images_its_model_saw():
    shuffle = ImageAblation("shuffle")
    shuffle.begin_run()
    shuffle.apply(observation(1))
    assert shuffle.images_seen == "camera"             # the donor run sees its own
    shuffle.begin_run()
    assert shuffle.images_seen == "another episode's"
    grey = ImageAblation("grey")
    grey.begin_run()
    assert grey.images_seen == "grey" and ImageAblation().images_seen == "camera"
