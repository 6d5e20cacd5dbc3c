"""Kinematics of the platform: the URDF against the published modified-DH table, pinocchio
against PyBullet, IK accuracy and speed, and the mounting design's reach and camera view."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from shared.geometry import invert_transform, make_transform, rotation_angle, rpy_to_matrix, transform_points
from shared.robot import description as d
from shared.robot.kinematics import IKOptions, robot_kinematics
from shared.workcell import TABLE, WORK_AREA
from tests.conftest import bullet_robot

# RM65-B modified (Craig) DH from Realman's published table: a(i-1) m, alpha(i-1) deg, d(i) m,
# offset deg (model angle = joint angle + offset).
RM65_MDH = ((0.0, 0.0, 0.2405, 0.0), (0.0, 90.0, 0.0, 90.0), (0.256, 0.0, 0.0, 90.0),
            (0.0, 90.0, 0.21, 0.0), (0.0, -90.0, 0.0, 0.0), (0.0, 90.0, 0.144, 0.0))


def mdh_flange(q) -> np.ndarray:
    """Arm base → flange by the modified-DH convention: RotX(α) TransX(a) RotZ(θ) TransZ(d)."""
    T = np.eye(4)
    for (a, alpha, offset_d, offset), angle in zip(RM65_MDH, q):
        alpha, theta = math.radians(alpha), angle + math.radians(offset)
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
        T = T @ np.array([[ct, -st, 0.0, a],
                          [st * ca, ct * ca, -sa, -sa * offset_d],
                          [st * sa, ct * sa, ca, ca * offset_d],
                          [0.0, 0.0, 0.0, 1.0]])
    return T


def mount(side: str) -> np.ndarray:
    origin = d.ARM_MOUNTS[side]
    return make_transform(rpy_to_matrix(origin.rpy), origin.xyz)


def random_configuration(rng, margin: float = 0.0) -> np.ndarray:
    lower = np.maximum(d.POSITION_LOWER + margin, -math.pi)
    upper = np.minimum(d.POSITION_UPPER - margin, math.pi)
    return rng.uniform(lower, upper)


@pytest.fixture(scope="module")
def kin():
    return robot_kinematics()


# --- forward kinematics ----------------------------------------------------------------------


def test_flange_is_0_8505_m_above_the_arm_base_at_zero(kin):
    for side in d.SIDES:
        base_to_wrist = invert_transform(mount(side)) @ kin.frame_pose(np.zeros(24), d.wrist_frame(side))
        np.testing.assert_allclose(base_to_wrist[:3, 3], [0.0, 0.0, 0.8505], atol=1e-9)


@pytest.mark.parametrize("side", d.SIDES)
def test_urdf_matches_the_published_modified_dh(kin, side):
    """The DH flange frame is the URDF's wrist frame (through the arm's mount), within 1 mm /
    0.01 rad at random configurations."""
    rng = np.random.default_rng(7)
    arm = d.arm_slice(side)
    for _ in range(50):
        q = random_configuration(rng)
        expected = mount(side) @ mdh_flange(q[arm])
        actual = kin.frame_pose(q, d.wrist_frame(side))
        assert np.linalg.norm(actual[:3, 3] - expected[:3, 3]) < 1e-3
        assert rotation_angle(actual[:3, :3], expected[:3, :3]) < 0.01


def test_reach_is_610_mm_from_the_shoulder(kin):
    q = np.zeros(24)
    for side in d.SIDES:
        shoulder = kin.frame_pose(q, d.arm_link_name(side, 1))[:3, 3]
        assert np.linalg.norm(kin.frame_pose(q, d.wrist_frame(side))[:3, 3] - shoulder) == pytest.approx(0.61)


def test_pinocchio_and_pybullet_agree_on_every_link(kin):
    with bullet_robot() as (p, client, body, joints):
        links = [info[12].decode() for info in joints]
        moving = {info[1].decode(): info[0] for info in joints if info[2] == p.JOINT_REVOLUTE}
        rng = np.random.default_rng(3)
        for _ in range(10):
            q = random_configuration(rng)
            positions = kin.all_joint_positions(q)    # coupled joints set explicitly
            assert set(positions) == set(moving)
            p.resetJointStatesMultiDof(body, list(moving.values()), [[positions[n]] for n in moving],
                                       physicsClientId=client)
            states = p.getLinkStates(body, list(range(len(links))), computeForwardKinematics=True,
                                     physicsClientId=client)
            expected = kin.frame_poses(q, links)
            for name, state in zip(links, states):
                T = expected[name]
                R_bullet = rpy_to_matrix(p.getEulerFromQuaternion(state[5]))
                assert np.linalg.norm(np.subtract(state[4], T[:3, 3])) < 1e-3, name
                assert rotation_angle(R_bullet, T[:3, :3]) < 0.01, name


def test_coupled_joints_follow_their_actuator_in_pinocchio(kin):
    q = np.zeros(24)
    q[d.joint_index("right_index")] = 1.2
    base = kin.frame_pose(q, d.hand_link_name("right_index"))
    tip_link = kin.frame_pose(q, d.hand_link_name("right_index_intermediate"))
    relative = invert_transform(base) @ tip_link
    angle = math.atan2(relative[1, 0], relative[0, 0])
    assert angle == pytest.approx(1.06399 * 1.2 - 0.04545, abs=1e-9)


@pytest.mark.parametrize("side", d.SIDES)
def test_palm_frame_z_is_the_side_the_hand_closes_toward(kin, side):
    """Palm frame: x toward the fingers, z the palm normal; closing the fingers brings the tips
    to +z, and the hardware's thumb rotation 1000 swings the thumb in front of the palm."""

    def in_palm(q, finger):
        palm, tip = kin.frame_pose(q, d.palm_frame(side)), kin.frame_pose(q, d.fingertip_frame(side, finger))
        return (invert_transform(palm) @ tip)[:3, 3]

    q_open = np.zeros(24)
    q_closed = q_open.copy()
    q_closed[d.hand_slice(side)] = d.hardware_to_radians([0, 0, 0, 0, 1000, 0])
    assert in_palm(q_open, "middle")[0] > 0.1                       # straight out along x
    assert in_palm(q_closed, "middle")[2] > in_palm(q_open, "middle")[2] + 0.02
    q_across = q_open.copy()
    q_across[d.hand_slice(side)] = d.hardware_to_radians([1000, 1000, 1000, 1000, 1000, 1000])
    assert in_palm(q_across, "thumb")[2] > in_palm(q_open, "thumb")[2] + 0.05
    index_side = np.sign(in_palm(q_open, "index")[1] - in_palm(q_open, "little")[1])
    assert index_side == (1 if side == "left" else -1)             # y = z × x


def test_jacobian_matches_finite_differences(kin):
    rng = np.random.default_rng(11)
    q = random_configuration(rng)
    frame = d.fingertip_frame("left", "index")
    jacobian = kin.frame_jacobian(q, frame)
    eps = 1e-6
    for i in range(d.CANONICAL_DOF):
        dq = np.zeros(24)
        dq[i] = eps
        plus, minus = kin.frame_pose(q + dq, frame), kin.frame_pose(q - dq, frame)
        np.testing.assert_allclose((plus[:3, 3] - minus[:3, 3]) / (2 * eps), jacobian[:3, i], atol=1e-6)


def test_canonical_and_pinocchio_vectors_round_trip(kin):
    q = np.arange(24, dtype=float) / 24
    np.testing.assert_array_equal(kin.from_pinocchio(kin.to_pinocchio(q)), q)
    with pytest.raises(ValueError):
        kin.to_pinocchio(np.full(24, np.nan))
    with pytest.raises(KeyError):
        kin.frame_pose(q, "no_such_frame")


# --- inverse kinematics ----------------------------------------------------------------------


def ik_errors(kin, q, side, target, frame=None):
    actual = kin.frame_pose(q, frame or d.palm_frame(side))
    return np.linalg.norm(actual[:3, 3] - target[:3, 3]), rotation_angle(actual[:3, :3], target[:3, :3])


@pytest.mark.parametrize("side", d.SIDES)
def test_ik_reaches_random_reachable_targets(kin, side):
    rng = np.random.default_rng(5)
    seed = d.initial_configuration()
    for trial in range(40):
        q_true = random_configuration(rng, margin=0.1)
        frame = d.palm_frame(side) if trial % 2 else d.fingertip_frame(side, "middle")
        target = kin.frame_pose(q_true, frame)
        seed[d.hand_slice(side)] = q_true[d.hand_slice(side)]      # the fingers are given
        result = kin.solve_ik_multi_seed(side, target, seed, frame, rng=trial)
        assert result.success, result.reason
        position_error, rotation_error = ik_errors(kin, result.q, side, target, frame)
        assert position_error < 1e-3 and rotation_error < 0.01
        assert np.all(result.q >= d.POSITION_LOWER) and np.all(result.q <= d.POSITION_UPPER)
        untouched = np.ones(24, dtype=bool)
        untouched[d.arm_slice(side)] = False
        np.testing.assert_array_equal(result.q[untouched], seed[untouched])


def test_ik_explains_an_unreachable_target(kin):
    target = make_transform(np.eye(3), (2.0, -1.0, 1.0))
    result = kin.solve_ik_multi_seed("right", target, d.initial_configuration(), random_seeds=2)
    assert not result.success
    assert "no seed" in result.reason and "mm" in result.reason


# --- the mounting design ---------------------------------------------------------------------


# Fingers yawed from straight forward toward the centre line (positive) or away from it: a
# 610 mm arm cannot keep a 24 cm wrist-to-palm hand pointing straight forward over the whole
# volume (near, high points would need the wrist inside the shoulder), so a grasp may pick its
# approach azimuth; object symmetry lets the planner do the same.
REACH_YAWS_DEG = (0, 15, -15, 30, -30, 45, -45, 60, -60)


def palm_rotation(side: str, kind: str, yaw_deg: float = 0.0) -> np.ndarray:
    """Grasp orientations of the design (palm frame: z normal, x toward the fingers).
    "side": fingers horizontal, palm facing the centre line; "down": palm down. yaw_deg turns
    the fingers toward the centre line about the vertical."""
    toward_centre = 1.0 if side == "right" else -1.0
    x = np.array([1.0, 0.0, 0.0])
    z = np.array([0.0, 0.0, -1.0]) if kind == "down" else np.array([0.0, toward_centre, 0.0])
    turn = rpy_to_matrix((0.0, 0.0, math.radians(toward_centre * yaw_deg)))
    return turn @ np.column_stack([x, np.cross(z, x), z])


def reach_grid(side: str) -> list[tuple[float, float, float]]:
    """The side's half of WORK_AREA plus 10 cm past the centre line, 3 to 30 cm above the table."""
    sign = 1.0 if side == "left" else -1.0
    half = WORK_AREA.y_max if side == "left" else -WORK_AREA.y_min
    ys = sign * np.array([-0.10, 0.0, half / 3, 2 * half / 3, half])
    xs = np.linspace(WORK_AREA.x_min, WORK_AREA.x_max, 4)
    zs = TABLE.top_z + np.array([0.03, 0.165, 0.30])
    return [(x, y, z) for x in xs for y in ys for z in zs]


def comfortable_reach(kin, side, target, seed):
    """IK 10 degrees clear of every joint limit with the elbow 5 cm above the table."""
    result = kin.solve_ik_multi_seed(side, target, seed, options=IKOptions(limit_margin=math.radians(10)),
                                     random_seeds=6)
    elbow = kin.frame_pose(result.q, d.arm_link_name(side, 3))[2, 3]
    return result if result.success and elbow > TABLE.top_z + 0.05 else None


def reach(kin, side: str, kind: str):
    """For every grid point, the first yaw (smallest turn) that reaches it comfortably: a list of
    (point, yaw, IKResult or None)."""
    seed, found = d.initial_configuration(), []
    for point in reach_grid(side):
        hit = None
        for yaw in REACH_YAWS_DEG:
            result = comfortable_reach(kin, side, make_transform(palm_rotation(side, kind, yaw), point), seed)
            if result is not None:
                seed, hit = result.q, (yaw, result)     # the neighbour's solution seeds the next
                break
        found.append((point, *(hit or (None, None))))
    return found


@pytest.mark.parametrize("side", d.SIDES)
@pytest.mark.parametrize("kind", ["side", "down"])
def test_each_hand_reaches_its_half_and_past_the_centre(kin, side, kind):
    found = reach(kin, side, kind)
    assert not [point for point, yaw, _ in found if yaw is None]
    assert np.mean([abs(yaw) for _, yaw, _ in found]) < 15     # mostly straight forward


def test_ik_is_fast(kin):
    """Tracking (seeded with a solution ~2 cm away, as a servo loop is): a few iterations and
    well under a millisecond. From the initial pose with restarts: a few milliseconds."""
    rng = np.random.default_rng(2)
    tracking_times, iterations, restart_times = [], [], []
    for point, yaw, solution in reach(kin, "right", "side"):
        target = kin.frame_pose(solution.q, d.palm_frame("right"))
        moved = solution.q.copy()
        moved[d.arm_slice("right")] += rng.uniform(-0.05, 0.05, 6)
        start = time.perf_counter()
        result = kin.solve_ik("right", kin.frame_pose(moved, d.palm_frame("right")), solution.q)
        tracking_times.append(time.perf_counter() - start)
        assert result.success, result.reason
        iterations.append(result.iterations)
        start = time.perf_counter()
        assert kin.solve_ik_multi_seed("right", target, d.initial_configuration()).success
        restart_times.append(time.perf_counter() - start)
    print(f"IK tracking: median {np.median(tracking_times) * 1e3:.3f} ms, {np.median(iterations)} "
          f"iterations; from the initial pose: median {np.median(restart_times) * 1e3:.2f} ms")
    assert np.median(iterations) <= 4
    assert np.median(tracking_times) < 1e-3   # ~0.1 ms here
    assert np.median(restart_times) < 20e-3


def test_both_hands_hold_a_tray_at_the_centre(kin):
    """A 0.4 m tray lifted at its two short sides, palms facing each other."""
    q = d.initial_configuration()
    for side, y in (("left", 0.21), ("right", -0.21)):
        for height in (0.05, 0.10, 0.15):
            target = make_transform(palm_rotation(side, "side"), (0.5, y, TABLE.top_z + height))
            assert comfortable_reach(kin, side, target, q) is not None, (side, height)


def test_initial_pose_raises_the_hands_above_the_near_table_edge(kin):
    q = d.initial_configuration()
    for side in d.SIDES:
        arm = d.arm_slice(side)
        clearance = np.minimum(q[arm] - d.POSITION_LOWER[arm], d.POSITION_UPPER[arm] - q[arm])
        assert np.all(clearance > math.radians(24))
        palm = kin.frame_pose(q, d.palm_frame(side))[:3, 3]
        assert TABLE.x_min <= palm[0] <= WORK_AREA.x_min + 0.01
        assert palm[2] >= TABLE.top_z + 0.15
        assert (palm[1] > 0) == (side == "left")
        links = [*(d.arm_link_name(side, i) for i in range(1, 7)),
                 *(d.hand_link_name(n) for n in d.all_hand_joint_names(side))]
        lowest = min(pose[2, 3] for pose in kin.frame_poses(q, links).values())
        assert lowest > TABLE.top_z + 0.10


def test_initial_pose_keeps_the_placement_rectangles_in_view(kin):
    """No hand or forearm point projects into the image region of any task's rectangles."""
    from matplotlib.path import Path as Polygon
    from scipy.spatial import ConvexHull

    from shared.objects.scenes import task_spec, tasks

    q = d.initial_configuration()
    K = d.camera_intrinsics()
    camera = kin.frame_pose(q, d.HEAD_CAMERA_LEFT)
    corners = []
    for name in tasks():
        spec = task_spec(name)
        for rect in (spec.collection, spec.position_test):
            for x in rect.x:
                for y in rect.y:
                    corners += [(x, y, TABLE.top_z), (x, y, TABLE.top_z + 0.20)]
    region = project(K, camera, np.array(corners))
    region = Polygon(region[ConvexHull(region).vertices])
    for side in d.SIDES:
        links = [*(d.arm_link_name(side, i) for i in range(3, 7)), d.palm_frame(side),
                 *(d.fingertip_frame(side, f) for f in d.FINGERTIPS)]
        points = np.array([pose[:3, 3] for pose in kin.frame_poses(q, links).values()])
        assert not region.contains_points(project(K, camera, points)).any(), side


def project(K, T_world_camera, points) -> np.ndarray:
    in_camera = transform_points(invert_transform(T_world_camera), points)
    assert np.all(in_camera[:, 2] > 0)
    pixels = in_camera @ K.T
    return pixels[:, :2] / pixels[:, 2:]


@pytest.mark.parametrize("camera", [d.HEAD_CAMERA_LEFT, d.HEAD_CAMERA_RIGHT])
def test_head_camera_sees_the_whole_work_area_with_margin(kin, camera):
    """Corners of WORK_AREA on the table and 30 cm above it, inside the central 90% of the image."""
    width, height = d.HEAD_CAMERA.default_size
    K = d.camera_intrinsics(width, height)
    T = kin.frame_pose(np.zeros(24), camera)
    corners = [(x, y, z) for x in (WORK_AREA.x_min, WORK_AREA.x_max)
               for y in (WORK_AREA.y_min, WORK_AREA.y_max) for z in (TABLE.top_z, TABLE.top_z + 0.30)]
    pixels = project(K, T, np.array(corners))
    assert np.all(pixels[:, 0] > 0.05 * width) and np.all(pixels[:, 0] < 0.95 * width), pixels
    assert np.all(pixels[:, 1] > 0.05 * height) and np.all(pixels[:, 1] < 0.95 * height), pixels


def test_camera_optical_frames_are_opencv(kin):
    T_left = kin.frame_pose(np.zeros(24), d.HEAD_CAMERA_LEFT)
    T_right = kin.frame_pose(np.zeros(24), d.HEAD_CAMERA_RIGHT)
    right_in_left = transform_points(invert_transform(T_left), T_right[:3, 3][None])[0]
    np.testing.assert_allclose(right_in_left, [0.12, 0.0, 0.0], atol=1e-9)   # x right
    assert T_left[:3, 2] @ np.array([1.0, 0.0, 0.0]) > 0.3      # z forward …
    assert T_left[:3, 2][2] < -0.3                                # … and down at the table
    assert T_left[:3, 1][2] < 0                                   # y down in the image
