"""The planner core: kinematics, the sphere model and checker, camera obstacles, plans checked
independently in PyBullet, limits after time parameterisation, and the errors."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest

from ofa.bench.planner import PyBulletVerifier, limit_violations
from services.planner.analytic_ik import arm_ik
from services.planner.camera import Frame
from services.planner.collision import CollisionChecker, Environment, box_distance, table_box
from services.planner.core import JointGoal, ObjectGoal, Planner, PlanningError, PoseGoal
from services.planner.ik import solve_arm
from services.planner.robot_model import LINKS
from services.planner.timing import parameterize, stop_at_corners
from services.sim.world import SimWorld
from shared.geometry import invert_transform, make_transform, rotation_angle, rpy_to_matrix, transform_from_pose
from shared.objects.catalog import load_catalog
from shared.objects.scenes import make_scene, task_spec
import shared.pre_manipulation as pm_data
from shared.robot import description as d


@pytest.fixture(scope="module")
def planner():
    p = Planner()
    p.warm_up()
    return p


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    yield w
    w.close()


def random_arm(rng, side, margin=0.2):
    arm = d.arm_slice(side)
    return rng.uniform(np.maximum(d.POSITION_LOWER[arm] + margin, -3.0), np.minimum(d.POSITION_UPPER[arm] - margin, 3.0))


def observe(planner, world, scene, q=None):
    world.reset(scene, q)
    image = world.render_camera("left")
    q_now = world.joint_state()[0] if q is None else q
    planner.update_obstacles(Frame(image.depth, image.K, image.T_world_camera), q_now)
    return q_now


def object_goal(scene):
    target = scene.target
    obj = load_catalog().get(target.name)
    return ObjectGoal(transform_from_pose(target.position, target.quat_xyzw), obj.category, obj.name,
                      task_spec(scene.task).hands)


# --- kinematics ---------------------------------------------------------------------------------


def test_batched_forward_kinematics_matches_pinocchio(planner):
    rng = np.random.default_rng(0)
    for side in d.SIDES:
        Q = np.array([random_arm(rng, side) for _ in range(20)])
        poses = planner.robot.link_poses(side, Q)
        for q_arm, links in zip(Q, poses):
            q = d.initial_configuration()
            q[d.arm_slice(side)] = q_arm
            for k in range(LINKS):
                expected = planner.kin.frame_pose(q, d.arm_link_name(side, k + 1))
                np.testing.assert_allclose(links[k], expected[:3], atol=1e-12)


def test_closed_form_ik_gives_every_branch_exactly(planner):
    rng = np.random.default_rng(1)
    kin = planner.kin
    for side in d.SIDES:
        for _ in range(40):
            q = d.initial_configuration()
            q[d.arm_slice(side)] = random_arm(rng, side, margin=0.05)
            T_base = kin.frame_pose(q, d.arm_link_name(side, 0))
            T_flange = kin.frame_pose(q, d.wrist_frame(side))
            solutions = arm_ik(invert_transform(T_base) @ T_flange)
            assert 2 <= len(solutions) <= 8
            found_original = False
            for s in solutions:
                qq = q.copy()
                qq[d.arm_slice(side)] = s
                T = kin.frame_pose(qq, d.wrist_frame(side))
                assert np.linalg.norm(T[:3, 3] - T_flange[:3, 3]) < 1e-9
                assert np.abs(T[:3, :3] - T_flange[:3, :3]).max() < 1e-9
                delta = np.angle(np.exp(1j * (s - q[d.arm_slice(side)])))
                found_original |= bool(np.max(np.abs(delta)) < 1e-6)
            assert found_original


def test_collision_free_ik_is_accurate(planner):
    """IK of palm poses that the arm reaches (FK of random configurations) in the table-only
    world: 0.1 mm and 0.06 degrees, collision-free and within the limits."""
    rng = np.random.default_rng(2)
    kin, config = planner.kin, planner.config
    env = Environment()
    solved = 0
    for _ in range(40):
        side = d.SIDES[int(rng.integers(2))]
        q = d.initial_configuration()
        q[d.arm_slice(side)] = random_arm(rng, side, margin=0.1)
        checker = planner.checker(env, (side,), q)
        if not checker.states_valid(q[d.arm_slice(side)][None]):
            continue
        target = kin.frame_pose(q, d.palm_frame(side))
        solutions = solve_arm(kin, checker, side, target, d.initial_configuration(), config, rng, wanted=2)
        assert solutions, "a configuration that is free has a free IK solution"
        for s in solutions:
            qq = d.initial_configuration()
            qq[d.arm_slice(side)] = s.q
            T = kin.frame_pose(qq, d.palm_frame(side))
            assert np.linalg.norm(T[:3, 3] - target[:3, 3]) <= 1e-4
            assert rotation_angle(T[:3, :3], target[:3, :3]) <= 1e-3
            assert checker.states_valid(s.q[None])
        solved += 1
    assert solved >= 15


# --- the sphere model and the checker -----------------------------------------------------------


def _points_in(geometry, rng, count):
    """Points inside a coal primitive (its frame)."""
    if isinstance(geometry, coal.Cylinder):
        r = geometry.radius * np.sqrt(rng.uniform(0, 1, count))
        a = rng.uniform(0, 2 * np.pi, count)
        return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1, 1, count) * geometry.halfLength])
    if isinstance(geometry, coal.Box):
        return rng.uniform(-1, 1, (count, 3)) * np.asarray(geometry.halfSide)
    v = rng.normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * geometry.radius * rng.uniform(0, 1, (count, 1)) ** (1 / 3)


def test_the_spheres_contain_every_collision_primitive_of_the_arms(planner):
    robot = planner.robot
    rng = np.random.default_rng(3)
    data = robot.model.createData()
    gdata = robot.collision_model.createData()
    for _ in range(5):
        q = d.initial_configuration()
        for side in d.SIDES:
            q[d.arm_slice(side)] = random_arm(rng, side)
        pin.forwardKinematics(robot.model, data, robot.to_pinocchio(q))
        pin.updateGeometryPlacements(robot.model, data, robot.collision_model, gdata)
        centres = np.concatenate([robot.world_spheres(s, q)[0] for s in d.SIDES])
        radii = np.concatenate([robot.world_spheres(s, q)[1] for s in d.SIDES])
        for k, obj in enumerate(robot.collision_model.geometryObjects):
            if obj.parentJoint == 0:
                continue          # the fixed body is a set of boxes, not spheres
            M = gdata.oMg[k]
            points = _points_in(obj.geometry, rng, 200) @ M.rotation.T + M.translation
            inside = np.linalg.norm(points[:, None] - centres[None], axis=-1) <= radii[None] + 1e-9
            assert inside.any(axis=1).all(), f"{obj.name} sticks out of the spheres"


def test_the_culled_checker_agrees_with_every_sphere_pair(planner):
    """The bounding-sphere culling and the distance grid change nothing: validity matches a
    brute-force sphere check (all non-adjacent pairs, every sphere against the fixed boxes)."""
    robot, config = planner.robot, planner.config
    rng = np.random.default_rng(4)
    q0 = d.initial_configuration()
    checker = CollisionChecker(robot, Environment(), ("right",), q0, config)
    spheres = robot.arm_spheres("right", q0[d.hand_slice("right")])
    left_c, left_r, _ = robot.world_spheres("left", q0)
    boxes = [(b, config.body_clearance) for b in robot.boxes] + [(table_box(), config.table_clearance)]
    Q = np.array([random_arm(rng, "right", margin=0.05) for _ in range(150)])
    result = checker.check(Q)
    for q_arm, valid in zip(Q, result.valid):
        q = q0.copy()
        q[d.arm_slice("right")] = q_arm
        c, r, _ = robot.world_spheres("right", q)
        worst = np.inf
        for box, clearance in boxes:
            keep = ~((spheres.link == 0) & (box.name == "right_arm_base"))
            worst = min(worst, float(np.min(box_distance(c[keep], box) - r[keep] - clearance)))
        for i in range(LINKS):
            for j in range(i + 2, LINKS):
                a, b = spheres.link == i, spheres.link == j
                gap = np.linalg.norm(c[a][:, None] - c[b][None], axis=-1) - r[a][:, None] - r[b][None]
                worst = min(worst, float(gap.min()) - config.self_clearance)
        gap = np.linalg.norm(c[:, None] - left_c[None], axis=-1) - r[:, None] - left_r[None]
        worst = min(worst, float(gap.min()) - config.self_clearance)
        assert (worst >= 0) == valid


def test_what_the_checker_passes_pybullet_finds_clear(planner):
    """The sphere model is conservative: configurations it passes (at its clearances) are free
    of contacts for PyBullet's own collision detection on the URDF."""
    rng = np.random.default_rng(5)
    checker = planner.checker(Environment(), ("left", "right"), d.initial_configuration())
    verifier = PyBulletVerifier(make_scene("grasp_cup", "in", 0))
    Q = np.concatenate([np.array([random_arm(rng, "left", 0.1) for _ in range(400)]),
                        np.array([random_arm(rng, "right", 0.1) for _ in range(400)])], axis=1)
    valid = checker.check(Q).valid & checker.within_limits(Q)
    assert valid.sum() >= 40
    scene_objects = {"cup"}
    for q_arms in Q[valid]:
        q = d.initial_configuration()
        q[checker.arm_index] = q_arms
        contacts = [c for c in verifier.contacts(q) if not any(n in c for n in scene_objects)]
        assert contacts == [], contacts
    verifier.close()


# --- camera obstacles ---------------------------------------------------------------------------


def test_camera_obstacles_keep_the_distractors_and_drop_robot_table_and_target(planner, world):
    scene = make_scene("grasp_cup", "background", 3)
    q = observe(planner, world, scene)
    voxels = planner.obstacles.voxels
    assert len(voxels) > 20
    catalog = load_catalog()
    near_object = np.zeros(len(voxels), dtype=bool)
    for o in scene.objects:
        radius = catalog.get(o.name).footprint_radius + 0.03
        near_object |= np.linalg.norm(voxels[:, :2] - np.array(o.position[:2]), axis=1) < radius
    assert near_object.all(), "every voxel belongs to an object (no robot, table or stray points)"
    env = planner.environment(scene.target.name, object_goal(scene).T_object)
    target_xy = np.array(scene.target.position[:2])
    assert np.min(np.linalg.norm(env.voxels[:, :2] - target_xy, axis=1)) > catalog.get("cup").footprint_radius
    for side in d.SIDES:
        centres, radii, _ = planner.robot.world_spheres(side, q)
        gap = np.linalg.norm(voxels[:, None] - centres[None], axis=-1) - radii[None]
        assert gap.min() > 0.02
    assert np.all(env.voxels[:, 2] > 0.75)


# --- plans --------------------------------------------------------------------------------------


def _verify(result, scene, boxes=()):
    verifier = PyBulletVerifier(scene)
    for centre, half in boxes:
        verifier.add_box(centre, half)
    contacts = verifier.check_positions(result.joints, result.trajectory.position, result.start)
    verifier.close()
    return contacts


@pytest.mark.parametrize("task,split,seed", [("grasp_cup", "background", 3), ("take_mug", "in", 1),
                                             ("hold_scanner", "position", 2), ("pinch_toy", "background", 4),
                                             ("lift_tray", "in", 0)])
def test_plans_reach_the_pre_manipulation_pose_clear_and_within_limits(planner, world, task, split, seed):
    scene = make_scene(task, split, seed)
    q = observe(planner, world, scene)
    result = planner.plan(object_goal(scene), q)
    msg = result.trajectory_message()
    assert msg.joints == result.joints and len(msg.time) >= 2
    assert _verify(result, scene) == []
    assert limit_violations(msg.joints, msg.time, msg.velocity) == []
    # Positions within the joint limits, and the last sample at T_m for every moving hand,
    # at the same instant (one trajectory for both arms of the tray).
    index = np.array([d.joint_index(j) for j in msg.joints])
    assert np.all(msg.position >= d.POSITION_LOWER[index]) and np.all(msg.position <= d.POSITION_UPPER[index])
    q_end = np.array(q)
    q_end[index] = msg.position[-1]
    assert set(result.sides) == set(task_spec(task).hands)
    for side, T_m in result.candidate.pose.poses.items():
        T = planner.kin.frame_pose(q_end, d.palm_frame(side))
        assert np.linalg.norm(T[:3, 3] - T_m[:3, 3]) < 1e-3
        assert rotation_angle(T[:3, :3], T_m[:3, :3]) < 2e-3
    np.testing.assert_allclose(msg.velocity[[0, -1]], 0.0, atol=1e-9)
    assert result.summary["checks"]["collision_free"] and result.summary["duration_s"] > 0


def test_a_box_in_the_way_is_avoided(planner, world):
    """A 6 x 6 x 14 cm box stood on the table half way (in x, y) between where the palm starts
    and where it ends on the free plan, seen by the camera: the free path is blocked now, the
    new plan goes around the box, and PyBullet agrees it is clear."""
    import pybullet as p

    scene = make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.5, -0.28], "yaw": 0.0}})
    q = observe(planner, world, scene)
    free = planner.plan(object_goal(scene), q)
    palms = free.palm_path["right"]
    middle = (palms[0] + palms[-1]) / 2
    centre, half = (float(middle[0]), float(middle[1]), 0.82), (0.03, 0.03, 0.07)
    world.reset(scene)
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=world.client)
    visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.5, 0.5, 0.5, 1], physicsClientId=world.client)
    p.createMultiBody(0, shape, visual, basePosition=centre, physicsClientId=world.client)
    image = world.render_camera("left")
    planner.update_obstacles(Frame(image.depth, image.K, image.T_world_camera), q)
    result = planner.plan(object_goal(scene), q)
    blocked = planner.checker(result.env, ("right",), q)
    assert not all(blocked.motion_valid(a, b) for a, b in zip(free.path, free.path[1:]))
    assert _verify(result, scene, [(centre, half)]) == []


def test_limits_hold_after_time_parameterisation(planner):
    rng = np.random.default_rng(6)
    checker = planner.checker(Environment(), ("right",), d.initial_configuration())
    arm = d.arm_slice("right")
    vlim, alim = d.VELOCITY_LIMIT[arm], d.ACCELERATION_LIMIT[arm]
    for _ in range(6):
        path = [rng.uniform(-1.0, 1.0, 6) for _ in range(int(rng.integers(2, 6)))]
        trajectory = parameterize(path, checker, vlim, alim, 0.01, 100, check=False)
        joints = list(d.arm_joint_names("right"))
        assert limit_violations(joints, trajectory.time, trajectory.velocity) == []
        assert trajectory.max_velocity_ratio <= 1 + 1e-6 and trajectory.max_acceleration_ratio <= 1 + 1e-6
        np.testing.assert_allclose(trajectory.position[0], path[0])
        np.testing.assert_allclose(trajectory.position[-1], path[-1])


def test_stopping_at_corners_stays_on_the_checked_segments():
    rng = np.random.default_rng(7)
    arm = d.arm_slice("right")
    vlim, alim = d.VELOCITY_LIMIT[arm], d.ACCELERATION_LIMIT[arm]
    path = [rng.uniform(-1.0, 1.0, 6) for _ in range(4)]
    trajectory = stop_at_corners(path, vlim, alim, 0.01)
    for q in trajectory.position:
        gaps = []
        for a, b in zip(path, path[1:]):
            t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
            gaps.append(np.linalg.norm(q - (a + t * (b - a))))
        assert min(gaps) < 1e-9
    assert limit_violations(list(d.arm_joint_names("right")), trajectory.time, trajectory.velocity) == []


# --- errors -------------------------------------------------------------------------------------


def test_unreachable_goals_say_why(planner, world):
    scene = make_scene("grasp_cup", "in", 0)
    q = observe(planner, world, scene)
    down = rpy_to_matrix((math.pi, 0.0, 0.0))
    with pytest.raises(PlanningError) as far:
        planner.plan(PoseGoal({"right": make_transform(down, (1.4, -0.2, 0.9))}), q)
    assert far.value.code == "unreachable" and far.value.details["reason"] == "no_ik"
    with pytest.raises(PlanningError) as inside:
        planner.plan(PoseGoal({"right": make_transform(down, (0.5, -0.3, 0.74))}), q)
    assert inside.value.code == "unreachable" and inside.value.details["reason"] == "in_collision"
    assert "table" in inside.value.message
    with pytest.raises(PlanningError) as limits:
        planner.plan(JointGoal({"right": [0.0, 0.0, 3.0, 0.0, 0.0, 0.0]}), q)
    assert limits.value.details["reason"] == "limits" and "right_joint_3" in limits.value.message
    bad_start = np.array(q)
    bad_start[d.arm_slice("right")] = [0.0, 2.2, 0.0, 0.0, 0.0, 0.0]     # the arm down through the table
    with pytest.raises(PlanningError) as start:
        planner.plan(object_goal(scene), bad_start)
    assert start.value.code == "start_invalid"
    with pytest.raises(PlanningError) as nan:
        planner.plan(object_goal(scene), np.full(24, np.nan))
    assert nan.value.code == "bad_request"


def test_candidates_out_of_reach_are_reported_with_the_reason(planner, world):
    scene = make_scene("catch_loopy", "in", 0)
    q = observe(planner, world, scene)
    ranked = planner.rank_candidates(object_goal(scene), q)
    assert ranked[0].reachable
    for candidate in ranked:
        if not candidate.reachable:
            assert candidate.code in ("no_ik", "in_collision", "limits", "out_of_reach") and candidate.reason
    far = ObjectGoal(make_transform(np.eye(3), (1.2, -0.2, 0.75)), "cylinder", "cup", ("right",))
    with pytest.raises(PlanningError) as error:
        planner.plan(far, q)
    assert error.value.code == "unreachable" and error.value.details["reason"] == "out_of_reach"


def test_a_candidate_by_the_wrist_singularity_yields_to_a_comfortable_one(planner, world):
    """Sanitizer seed 8: the side grasp is reachable only through the wrist singularity (its
    lift swings joints 4 and 6, the arm lags and the palm leaves its path); the shoulder grasp
    after it in the data's order has room, and is preferred."""
    scene = make_scene("grasp_sanitizer", "in", 8)
    q = observe(planner, world, scene)
    ranked = planner.rank_candidates(object_goal(scene), q)
    by_name, comfortable = {c.pose.name: c for c in ranked}, pm_data.comfortable_margin("bottle")
    assert comfortable > 0.0 and pm_data.comfortable_margin("mug") == 0.0   # a category's choice
    assert by_name["side"].reachable and by_name["side"].margin < comfortable
    assert ranked[0].pose.name == "shoulder" and ranked[0].margin >= comfortable
    first = planner.rank_candidates(object_goal(scene), q, first_only=True)
    assert first[0].pose.name == "shoulder"


def test_the_trays_turned_hook_is_taken_only_where_the_straight_one_is_out_of_reach(planner, world):
    """Tray seed 33: the right shoulder would pass its 178 degree limit for the straight hook's
    grasp, and both hands turn alike (fallback turns); seed 0 reaches the straight hook, and
    keeps it although turned variants would leave more room."""
    turns = pm_data.candidate_specs("tray", ["left", "right"])[0].turns
    assert turns.fallback and len(turns.angles) > 1
    for seed, straight in ((0, True), (33, False)):
        scene = make_scene("lift_tray", "in", seed)
        q = observe(planner, world, scene)
        best = planner.rank_candidates(object_goal(scene), q)[0]
        assert best.reachable, (seed, best.reason)
        assert (best.pose.turn == 0.0) == straight, (seed, best.pose.turn)
