"""The twin's physics: determinism, the hand linkage, and grasps that hold for physical reasons."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.world import SimWorld
from shared.geometry import make_transform
from shared.objects.scenes import make_scene
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics

CONTROL_TICKS = 2  # physics ticks per control tick (240 Hz physics, 120 Hz control)


@pytest.fixture(scope="module")
def kin():
    return RobotKinematics()


@pytest.fixture
def world():
    w = SimWorld(renderer="tiny")
    yield w
    w.close()


def move(world: SimWorld, kin, goals, duration=1.0, settle_s=0.2):
    """Joint-space move to palm poses ``goals = [(side, T, hand or None)]`` (smooth profile)."""
    start = world.targets
    goal = start.copy()
    for side, T, hand in goals:
        result = kin.solve_ik_multi_seed(side, T, goal, frame=d.palm_frame(side))
        assert result.success, result.reason
        goal[d.arm_slice(side)] = result.q[d.arm_slice(side)]
        if hand is not None:
            goal[d.hand_slice(side)] = hand
    n = int(duration * 120)
    for i in range(1, n + 1):
        s = 0.5 - 0.5 * np.cos(np.pi * i / n)
        world.set_targets(start + s * (goal - start))
        world.step(CONTROL_TICKS)
    world.step(int(settle_s * 240))


def close_hand(world: SimWorld, side: str, hand, duration=0.8):
    """Drive only the hand actuators to ``hand`` (the arm keeps its targets)."""
    start = world.targets
    goal = start.copy()
    goal[d.hand_slice(side)] = hand
    n = int(duration * 120)
    for i in range(1, n + 1):
        world.set_targets(start + (i / n) * (goal - start))
        world.step(CONTROL_TICKS)


def random_targets(rng, n=40):
    """A reproducible command sequence: random joint targets inside the limits."""
    lo, hi = d.POSITION_LOWER, d.POSITION_UPPER
    base = d.initial_configuration()
    return [np.clip(base + rng.normal(0, 0.3, base.shape), lo, hi) for _ in range(n)]


def run(world, scene, commands):
    world.reset(scene)
    trace = []
    for q in commands:
        world.set_targets(q)
        world.step(6)
        pos, vel = world.joint_state()
        trace.append(np.concatenate([pos, vel, *[np.array(v["position"] + v["quaternion_xyzw"])
                                                 for v in world.object_poses().values()]]))
    return np.array(trace)


def test_lockstep_is_deterministic_bit_for_bit(world):
    scene = make_scene("take_mug", "background", 4)
    commands = random_targets(np.random.default_rng(7))
    first = run(world, scene, commands)
    second = run(world, scene, commands)  # same world, after a reset
    other = SimWorld(renderer="tiny")
    try:
        third = run(other, scene, commands)  # a fresh world
    finally:
        other.close()
    assert np.array_equal(first, second) and np.array_equal(first, third)
    different = run(world, scene, random_targets(np.random.default_rng(8)))
    assert not np.array_equal(first, different)


def test_hand_linkage_holds_while_closing(world):
    world.reset(make_scene("grasp_cup", "in", 0))
    q = world.targets
    for hand in ([0.4, 0.8, 1.2, 1.47, 0.3, 0.6], [1.47, 1.47, 1.47, 1.47, 0.6, 1.308]):
        q[d.hand_slice("right")] = hand
        world.set_targets(q)
        world.step(240)
        joints = world.hand_joint_positions("right")
        for joint in d.hand_joints("right"):
            if joint.coupling is not None:
                expected = joint.coupling(joints[f"right_{joint.coupling.actuator}"])
                assert abs(joints[f"right_{joint.name}"] - expected) < 0.01, joint.name
        measured = np.array([joints[f"right_{a}"] for a in d.HAND_ACTUATORS])
        np.testing.assert_allclose(measured, hand, atol=0.02)


def test_joint_targets_are_tracked_and_clipped_to_limits(world):
    world.reset(make_scene("grasp_cup", "in", 0))
    q = world.targets
    q[d.arm_slice("left")] += np.array([0.2, -0.1, 0.15, 0.1, -0.1, 0.2])
    q[d.joint_index("right_joint_5")] = 10.0  # far past its limit: clipped, not obeyed
    world.set_targets(q)
    world.step(480)
    pos, _ = world.joint_state()
    np.testing.assert_allclose(pos[d.arm_slice("left")], q[d.arm_slice("left")], atol=5e-3)
    assert pos[d.joint_index("right_joint_5")] <= d.POSITION_UPPER[d.joint_index("right_joint_5")] + 1e-3
    with pytest.raises(ValueError, match="finite"):
        world.set_targets(np.full(d.CANONICAL_DOF, np.nan))


@pytest.mark.parametrize("joint", ["right_joint_1", "right_joint_4", "left_joint_6"])
def test_every_arm_joint_keeps_up_with_a_ramp_at_95_percent_of_its_speed_limit(world, joint):
    """The planner times moves up to the published limits (3.14 and 3.93 rad/s): an arm that
    could not follow (PyBullet held them all at the thumb's 1.64 rad/s) lagged up to 0.8 rad
    on long moves and swept its hand into the table."""
    world.reset(make_scene("grasp_cup", "in", 0))
    i = d.joint_index(joint)
    speed = 0.95 * d.VELOCITY_LIMIT[i]
    start = world.targets
    lags = []
    for k in range(1, 61):                        # 0.5 s of ramp
        q = start.copy()
        q[i] += speed * k * CONTROL_TICKS / 240
        world.set_targets(q)
        world.step(CONTROL_TICKS)
        lags.append(q[i] - world.joint_state()[0][i])
    assert max(lags) < 0.05


def test_objects_rest_stably_under_the_robot(world):
    for task in ("grasp_cup", "take_mug", "hold_scanner", "grasp_sanitizer", "lift_tray", "pinch_toy"):
        world.reset(make_scene(task, "in", 3))
        before = world.object_poses()
        world.step(240)
        after = world.object_poses()
        for name in before:
            moved = np.linalg.norm(np.subtract(after[name]["position"], before[name]["position"]))
            assert moved < 0.002, (task, name, moved)


def test_a_scripted_power_grasp_lifts_the_cup(world, kin):
    """Palm beside the cup, fingers forward: closing the hand wraps the cup; lifting raises it."""
    world.reset(make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.48, -0.18], "yaw": 0.0}}))
    world.step(60)
    cup = np.array(world.object_poses()["cup"]["position"])
    # palm frame: x (fingers) forward, z (normal) toward +y (the cup), thumb up
    R = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    grasp = make_transform(R, cup + [-0.055, -0.05, 0.05])
    hand = np.array([1.1, 1.1, 1.1, 1.1, 0.5, 1.2])
    move(world, kin, [("right", make_transform(R, grasp[:3, 3] + [0, -0.08, 0.03]), None)], 1.5)
    move(world, kin, [("right", grasp, None)], 1.0)
    close_hand(world, "right", hand)
    z0 = world.object_poses()["cup"]["position"][2]
    lifted = grasp.copy()
    lifted[2, 3] += 0.12
    move(world, kin, [("right", lifted, hand)], 1.5, settle_s=2.0)  # and hold for 2 s
    assert world.object_poses()["cup"]["position"][2] - z0 > 0.07
    # Physics, not a script: the same motion with an open hand leaves the cup on the table.
    world.reset(make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.48, -0.18], "yaw": 0.0}}))
    world.step(60)
    move(world, kin, [("right", make_transform(R, grasp[:3, 3] + [0, -0.08, 0.03]), None)], 1.5)
    move(world, kin, [("right", grasp, None)], 1.0)
    move(world, kin, [("right", lifted, None)], 1.5, settle_s=0.5)
    assert world.object_poses()["cup"]["position"][2] - z0 < 0.01
