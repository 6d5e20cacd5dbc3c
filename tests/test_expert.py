"""The scripted demonstrator: it grasps for physical reasons in the twin (real PyBullet, the
robot service's own servo code, the planner's T_m), its failures are detected, and its
object-relative manipulation stays consistent across placements — the property OFA exploits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ofa.expert import Expert, load_programs
from ofa.rollout import run_expert_episode
from services.planner.core import Planner
from services.sim.world import SimWorld
from shared.geometry import make_transform
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics
from shared.success import tilt_deg
from shared.workcell import TABLE


@pytest.fixture(scope="module")
def world():
    w = SimWorld(renderer="tiny", camera_size=(320, 180))
    yield w
    w.close()


@pytest.fixture(scope="module")
def planner():
    return Planner()


# Seeds 0-4 of each task whose demonstrator works, and how many of them it must get right:
# a little under what `ofa expert TASK --episodes 30` measured (docs/dataset.md), so a change
# that breaks a grasp fails here.
EXPERT_FLOOR = {"grasp_cup": 4, "grasp_sanitizer": 4, "catch_loopy": 4, "hold_scanner": 4, "take_mug": 4,
                "lift_tray": 4, "pinch_toy": 4}


@pytest.mark.parametrize("task", sorted(EXPERT_FLOOR))
def test_the_expert_succeeds_on_seeded_placements(world, planner, task):
    results = []
    for seed in range(5):
        try:
            results.append(run_expert_episode(world, task, seed, planner=planner))
        except ValueError as exc:  # no path the demonstrator can follow: a failed attempt, as in `ofa expert`
            results.append({"seed": seed, "success": False, "status": str(exc)})
    successes = [r["seed"] for r in results if r["success"]]
    assert len(successes) >= EXPERT_FLOOR[task], [(r["seed"], r["status"]) for r in results]
    if task == "grasp_cup":  # the cup is still in the hand at the end (Loopy and the scanner may tip once held)
        for r in results:
            if r["success"]:
                assert r["status"]["height"] >= 0.05


def test_a_grasp_that_does_not_close_is_reported_as_a_failure(world, planner):
    programs = load_programs()
    programs["cylinder"] = dataclasses.replace(programs["cylinder"], closure=np.zeros(6), jitter_closure=0.0)
    result = run_expert_episode(world, "grasp_cup", 0, planner=planner, programs=programs)
    assert not result["success"] and not result["status"]["lifted"]


def test_the_moves_after_the_arrival_keep_every_joint_within_its_speed(world, planner):
    """Sanitizer seed 20's side grasp lies by the wrist singularity: its 8 cm descent turns
    joints 4 and 6 by a radian. Streamed at the program's pace the sim's motors lagged and the
    palm fell onto the bottle; the demonstrator slows such a move until the servo's IK keeps
    every arm joint within JOINT_SPEED of its velocity limit. Its lift passes through the
    singularity (no pace helps there), so the planner prefers the shoulder grasp, whose whole
    demonstration stays within the speed."""
    from ofa.expert import FPS, JOINT_SPEED, _servo_path
    from services.planner.core import ObjectGoal
    from shared.geometry import transform_from_pose
    from shared.messages import CameraFrame
    from shared.objects.scenes import make_scene

    world.reset(make_scene("grasp_sanitizer", "in", 20))
    truth = world.object_poses()["sanitizer"]
    T_object = transform_from_pose(truth["position"], truth["quaternion_xyzw"])
    q_start, image = world.joint_state()[0], world.render_camera("left")
    planner.update_obstacles(CameraFrame("left", 0, world.time, image.rgb, image.depth, image.K,
                                         image.T_world_camera), q_start)
    kinematics, arm = RobotKinematics(), d.arm_slice("right")

    def speeds_by_segment(candidate):
        goal = ObjectGoal(T_object, "bottle", "sanitizer", ("right",), candidate)
        chosen = planner.rank_candidates(goal, q_start)[0]
        rng = np.random.default_rng([20, 0xE4])  # as `ofa expert` draws it for seed 20
        steps, _ = Expert("grasp_sanitizer", rng).plan(T_object, q_start, kinematics, chosen.pose)
        right = d.SIDES.index("right")
        palms = [transform_from_pose(s.poses[right, :3], s.poses[right, 3:]) for s in steps]
        q = np.vstack([q_start[None], _servo_path(kinematics, q_start, ["right"], {"right": palms})[0]])
        speed = np.max(np.abs(np.diff(q[:, arm], axis=0)) * FPS / d.VELOCITY_LIMIT[arm], axis=1)
        out = {}
        for k, step in enumerate(steps):
            out.setdefault(step.segment, []).append(speed[k])
        return chosen.pose.name, {name: (len(v), max(v)) for name, v in out.items()}

    name, side = speeds_by_segment("side")
    frames, fastest = side["descend"]
    assert fastest <= JOINT_SPEED + 1e-3
    assert frames > 2 * FPS * load_programs()["bottle"].descend_s / 1.2   # slowed down
    name, preferred = speeds_by_segment(None)
    assert name == "shoulder"
    assert all(fastest <= JOINT_SPEED + 1e-3 for _, fastest in preferred.values())


def _manipulation_in_object_frame(steps, T_object):
    """The right palm's manipulation-phase positions in the object frame."""
    inverse = np.linalg.inv(T_object)
    out = [inverse @ np.r_[s.poses[d.SIDES.index("right")][:3], 1.0] for s in steps if s.phase == 1]
    return np.array(out)[:, :3]


def test_the_object_relative_manipulation_is_consistent_across_placements():
    kinematics = RobotKinematics()
    q0 = d.initial_configuration()
    paths = []
    for seed, (x, y) in enumerate([(0.45, -0.20), (0.52, -0.12), (0.48, -0.28)]):
        expert = Expert("grasp_cup", np.random.default_rng(seed))
        T_object = make_transform(np.eye(3), [x, y, TABLE.top_z])
        steps, _ = expert.plan(T_object, q0, kinematics)
        assert steps[0].phase == 0 and steps[-1].phase == 1  # arrival first, then manipulation
        paths.append(_manipulation_in_object_frame(steps, T_object))
    # speeds differ from episode to episode, so compare where the palm grasps and ends up
    grasp_starts = np.array([p[0] for p in paths])
    ends = np.array([p[-1] for p in paths])
    # symmetric cup: the approach azimuth may differ, the distance to the axis and height may not
    for points in (grasp_starts, ends):
        radial = np.linalg.norm(points[:, :2], axis=1)
        assert np.ptp(radial) < 0.015 and np.ptp(points[:, 2]) < 0.015
    assert np.all(ends[:, 2] - grasp_starts[:, 2] > 0.06)  # every demonstration lifts


def test_a_jittered_grasp_out_of_reach_falls_back_to_the_planned_grasp():
    # Jitter this large puts every drawn grasp metres off: the demonstrator must still start
    # the demonstration the planner vouched for, grasping exactly where it planned.
    programs = load_programs()
    programs["cylinder"] = dataclasses.replace(programs["cylinder"], jitter_position=5.0)
    kinematics = RobotKinematics()
    T_object = make_transform(np.eye(3), [0.50, -0.20, TABLE.top_z])
    expert = Expert("grasp_cup", np.random.default_rng(0), programs)
    steps, pm = expert.plan(T_object, d.initial_configuration(), kinematics)
    grasp = [s for s in steps if s.segment == "approach"][-1].poses[d.SIDES.index("right")]
    np.testing.assert_allclose(grasp[:3], pm.grasps["right"][:3, 3], atol=1e-9)


def test_an_arrival_that_sweeps_through_the_object_is_refused():
    from scipy.spatial import cKDTree

    from ofa.expert import _clear_of_object

    kinematics = RobotKinematics()
    q0 = d.initial_configuration()
    q1 = q0.copy()
    q1[d.arm_slice("right")] += np.array([0.4, 0.3, -0.3, 0.2, 0.3, 0.0])
    path = np.linspace(q0, q1, 20)[1:]
    middle = kinematics.frame_pose(path[9], d.palm_frame("right"))[:3, 3]
    end = kinematics.frame_pose(path[-1], d.palm_frame("right"))[:3, 3]
    blob = np.random.default_rng(0).normal(0.0, 0.01, (200, 3))
    assert not _clear_of_object("right", path, cKDTree(middle + blob))   # in the way
    assert _clear_of_object("right", path, cKDTree(middle + blob + [0.0, 0.0, -0.5]))  # far below
    # where the path ends next to the object, the way there may come as near, not nearer
    assert _clear_of_object("right", path, cKDTree(end + blob + [0.0, 0.0, 0.02]))
    assert _clear_of_object("right", path, None)


def test_the_arrival_is_one_the_servo_keeps_to(world, planner):
    """Loopy seed 12: the demonstrator's joint path swung the arm far round, and the servo,
    given its palm poses and seeded from its last solution, slid onto another elbow branch
    (4.3 rad off the path), fell 28 cm behind and swept the forearm into Loopy. An arrival is
    taken only where the servo keeps to the path that was checked against the object."""
    from ofa.expert import _clear_of_object, _servo_path
    from ofa.rollout import planner_paths, planner_pre_manipulation
    from shared.geometry import transform_from_pose
    from shared.objects.scenes import make_scene

    world.reset(make_scene("catch_loopy", "in", 12))
    truth = world.object_poses()["loopy"]
    T_object = transform_from_pose(truth["position"], truth["quaternion_xyzw"])
    pm = planner_pre_manipulation(planner, world, "catch_loopy", T_object)
    q_start, kinematics = world.joint_state()[0], RobotKinematics()
    expert = Expert("catch_loopy", np.random.default_rng([12, 0xE4]))
    steps, pm = expert.plan(T_object, q_start, kinematics, pm, planner_paths(planner, "loopy", T_object))
    (side,) = pm.sides
    arrival = [s for s in steps if s.segment == "arrive"]
    assert all(s.arm_seeds is None for s in arrival)   # the demonstrator's own path, not the planner's
    row = d.SIDES.index(side)
    palms = [transform_from_pose(s.poses[row, :3], s.poses[row, 3:]) for s in arrival]
    configurations, _ = _servo_path(kinematics, q_start, [side], {side: palms})
    # the servo follows it (where a pose is just out of its IK's reach, it comes within 1 cm)
    followed = [kinematics.frame_pose(q, d.palm_frame(side))[:3, 3] for q in configurations]
    assert max(np.linalg.norm(at - T[:3, 3]) for at, T in zip(followed, palms)) < 0.01
    assert _clear_of_object(side, configurations, expert._object_tree(T_object))


def test_both_hands_hook_the_tray_and_lift_it_level(world, planner):
    # Seed 1: both arms reach their T_m along the demonstrator's own joint-space paths.
    heights, tilts = [], []

    def watch(k, step, robot):
        pose = world.object_poses()["tray"]
        heights.append(pose["position"][2])
        tilts.append(tilt_deg(pose["quaternion_xyzw"]))

    result = run_expert_episode(world, "lift_tray", 1, planner=planner, on_step=watch)
    assert result["sides"] == ["left", "right"] and result["pre_manipulation"] == "hook"
    assert result["success"], result["status"]
    assert max(heights) - heights[0] > 0.05 and max(tilts) < 10.0


def test_the_tray_stays_on_the_fingertips_through_the_lift(world, planner):
    # Seed 2: lifted in 2 s, one end of the tray slid off its hand's fingertips 5.2 cm up and
    # the tray fell; a person lifts a tray held on four fingertips slowly, and so does the expert.
    result = run_expert_episode(world, "lift_tray", 2, planner=planner)
    assert result["success"], result["status"]
    assert result["status"]["height"] >= 0.05 and result["status"]["tilt_deg"] < 10.0


def test_the_sanitizer_stays_in_the_side_grasp_through_the_lift(world, planner):
    # Seed 11: lifted in 2 s by arms that reach their full speed, the bottle slid out of the
    # side grasp 3 cm up and fell on its side; lifted in 3 s it is held (30/30 on seeds 0-29).
    result = run_expert_episode(world, "grasp_sanitizer", 11, planner=planner)
    assert result["success"], result["status"]
    assert result["status"]["height"] >= 0.05 and result["status"]["tilt_deg"] < 30.0


def test_where_no_joint_space_arrival_is_clear_the_planners_path_is_taken(world, planner):
    """Tray seed 0: the left arm must swing its shoulder round, and every min-jerk joint path
    there dips the palm to the table. The planner's collision-free path gets it to T_m."""
    from ofa.rollout import planner_paths, planner_pre_manipulation
    from shared.geometry import transform_from_pose
    from shared.objects.scenes import make_scene

    world.reset(make_scene("lift_tray", "in", 0))
    truth = world.object_poses()["tray"]
    T_object = transform_from_pose(truth["position"], truth["quaternion_xyzw"])
    pm = planner_pre_manipulation(planner, world, "lift_tray", T_object)
    q_start, kinematics = world.joint_state()[0], RobotKinematics()
    with pytest.raises(ValueError, match="cannot reach T_m"):
        Expert("lift_tray", np.random.default_rng(0)).plan(T_object, q_start, kinematics, pm)
    steps, _ = Expert("lift_tray", np.random.default_rng(0)).plan(T_object, q_start, kinematics, pm,
                                                                 planner_paths(planner, "tray", T_object))
    k = next(k for k, s in enumerate(steps) if s.segment == "approach")
    for side in ("left", "right"):
        np.testing.assert_allclose(steps[k].poses[d.SIDES.index(side), :3], pm.poses[side][:3, 3], atol=0.01)
    assert all(s.phase == 0 for s in steps[:k])
    # Each arrival pose goes out with the configuration it came from (the servo starts its IK
    # there, and keeps to the planned path by the wrist singularity); later steps have none.
    arrival = [s for s in steps if s.segment == "arrive"]
    assert arrival and all(s.arm_seeds is None for s in steps[len(arrival):])
    for step in arrival[::5]:
        q = q_start.copy()
        for side in ("left", "right"):
            q[d.arm_slice(side)] = step.arm_seeds[d.SIDES.index(side)]
            palm = kinematics.frame_pose(q, d.palm_frame(side))
            np.testing.assert_allclose(palm[:3, 3], step.poses[d.SIDES.index(side), :3], atol=1e-6)


def test_ofa_expert_reports_each_placement_and_fails_when_one_fails(tmp_path):
    """`ofa expert` prints a line per seed and exits non-zero unless every placement succeeded;
    a programs file under trial replaces the shipped one (here: a hand that never closes)."""
    import json
    import subprocess
    import sys

    from ofa.expert import PROGRAMS_PATH

    ofa = [sys.executable, "-m", "ofa.cli", "expert", "grasp_cup", "--episodes", "1", "--seed", "1"]
    good = subprocess.run(ofa, capture_output=True, text=True, timeout=300)
    assert good.returncode == 0, good.stdout + good.stderr
    assert "seed 1: success" in good.stdout and "succeeded on 1/1" in good.stdout

    programs = json.loads(PROGRAMS_PATH.read_text())
    programs["categories"]["cylinder"]["closure"] = [0.0] * 6
    (tmp_path / "open.json").write_text(json.dumps(programs))
    bad = subprocess.run(ofa + ["--programs", str(tmp_path / "open.json")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and "seed 1: FAILED" in bad.stdout and "succeeded on 0/1" in bad.stdout
