"""The start of a live policy run: the hand takes its pre-manipulation shape at T_m (real
PyBullet, the robot service's own servo code), as every demonstration of its task began."""

from __future__ import annotations

import numpy as np
import pytest

from ofa.rollout import LocalRobot
from services.policy.node import PolicyNode
from services.policy.runner import HAND_SHAPING_SPEED, hand_shaping
from services.sim.world import SimWorld
from shared.errors import RequestError
from shared.geometry import pose_from_transform
from shared.messages import RobotState, ServoTarget
from shared.objects.scenes import make_scene
from shared.pre_manipulation import hand_shape
from shared.robot import description as d

FPS = 15


def _state(world: SimWorld, kinematics) -> RobotState:
    q = world.joint_state()[0]
    palms = np.array([np.concatenate(pose_from_transform(kinematics.frame_pose(q, d.palm_frame(s)))) for s in d.SIDES])
    wrists = np.array([np.concatenate(pose_from_transform(kinematics.frame_pose(q, d.wrist_frame(s)))) for s in d.SIDES])
    return RobotState(world.time, 0, "idle", 0, q, np.zeros_like(q), wrists, palms)


def test_the_hand_takes_its_pre_manipulation_shape_with_the_palm_held_still():
    world = SimWorld(renderer="tiny", camera_size=(320, 180))
    try:
        world.reset(make_scene("hold_scanner", "in", 0))
        robot = LocalRobot(world)
        before = _state(world, robot.kinematics)
        shape = hand_shape("handheld")   # the thumb turned across, as the scanner's demonstrations start
        poses, hands = hand_shaping(before, ["right"], shape, FPS)
        right, left = d.SIDES.index("right"), d.SIDES.index("left")
        np.testing.assert_allclose(hands[-1, right], shape)
        np.testing.assert_allclose(hands[:, left], np.repeat(before.position[None, d.hand_slice("left")], len(hands), 0))
        steps = np.abs(np.diff(np.vstack([before.position[None, d.hand_slice("right")], hands[:, right]]), axis=0))
        assert np.all(steps <= HAND_SHAPING_SPEED * d.VELOCITY_LIMIT[d.hand_slice("right")] / FPS + 1e-9)

        msg = ServoTarget(1, world.time, 1.0 / FPS, "palm", ["right"], poses, hands)
        robot.controller.start_servo(msg, world.time)
        robot.controller.run_servo(msg, before.position, robot.step)
        for _ in range(5):   # let the fingers settle on their last target
            robot.step(robot.controller.last_target)
        after = _state(world, robot.kinematics)
        np.testing.assert_allclose(after.position[d.hand_slice("right")], shape, atol=0.05)
        np.testing.assert_allclose(after.palm_poses[right, :3], before.palm_poses[right, :3], atol=0.003)
    finally:
        world.close()


@pytest.mark.parametrize("shape", [[0.0, 1.2], [0.0, 0.0, 0.0, 0.0, 0.0, float("nan")], [0.0, 0.0, 0.0, 0.0, 0.0, 9.0], "open"])
def test_a_bad_hand_shape_in_a_run_request_is_refused(shape):
    with pytest.raises(RequestError, match="hand_shape"):
        PolicyNode._hand_shape({"pre_manipulation": {"hand_shape": shape}})
    assert PolicyNode._hand_shape({"pre_manipulation": {"poses": {}}}) is None
