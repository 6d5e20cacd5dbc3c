"""The shared observation code: hand-focus box and crop on rendered frames, relative ↔ absolute
poses and actions that invert exactly, layouts, and the cost of one observation."""

from __future__ import annotations

import math
import time

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from services.sim.camera import projection_matrix, view_matrix
from services.sim.world import SimWorld
from shared import observation as ob
from shared import pre_manipulation as pm
from shared.camera import project
from shared.geometry import relative_pose, transform_from_pose
from shared.objects.scenes import make_scene, task_spec
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics

CONFIGS = [ob.ObservationConfig(focus=f, relative=r, sides=s)
           for f in (True, False) for r in (True, False) for s in (("right",), ("left", "right"))]


@pytest.fixture(scope="module")
def kin():
    return RobotKinematics()


def random_poses(rng, n) -> np.ndarray:
    """(n, 4, 4) poses around the workspace, rotations anywhere."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    T[:, :3, 3] = rng.uniform([0.2, -0.6, 0.7], [0.8, 0.6, 1.2], size=(n, 3))
    return T


def random_actions(rng, shape=()) -> np.ndarray:
    poses = ob.pose_vectors(random_poses(rng, int(np.prod(shape, dtype=int)) * 2)).reshape(*shape, 2, 7)
    fingers = rng.uniform(0.0, 1.3, size=(*shape, 2, 6))
    return np.concatenate([poses, fingers], axis=-1)


def same_rotation(q_a, q_b, atol) -> bool:
    """Quaternions equal up to sign."""
    dots = np.abs(np.sum(np.asarray(q_a) * np.asarray(q_b), axis=-1))
    return bool(np.all(dots > 1 - atol))


# --------------------------------------------------------------------------- poses


def test_relative_and_absolute_poses_invert_exactly():
    rng = np.random.default_rng(0)
    T_m, T = random_poses(rng, 500), random_poses(rng, 500)
    vectors = ob.relative_pose_vector(T_m, T)
    np.testing.assert_allclose(ob.absolute_pose(T_m, vectors), T, atol=1e-12)
    # vector → pose → vector, for rotations short of the half turn (where axis-angle is ambiguous)
    v = np.concatenate([rng.normal(scale=0.2, size=(500, 3)),
                        Rotation.random(500, random_state=rng).as_rotvec() * 0.999], axis=1)
    np.testing.assert_allclose(ob.relative_pose_vector(T_m, ob.absolute_pose(T_m, v)), v, atol=1e-12)
    np.testing.assert_allclose(ob.pose_from_absolute_vector(ob.absolute_pose_vector(T)), T, atol=1e-12)


def test_the_relative_pose_is_expressed_in_the_pre_manipulation_frame():
    T_m = np.eye(4)
    T_m[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T = T_m.copy()
    T[0, 3] += 0.1                                  # 10 cm along world x = T_m's -y
    np.testing.assert_allclose(ob.relative_pose_vector(T_m, T), [0, -0.1, 0, 0, 0, 0], atol=1e-15)
    rng = np.random.default_rng(1)
    for T_m, T in zip(random_poses(rng, 20), random_poses(rng, 20)):   # agrees with shared.geometry
        dp, dw = relative_pose(T_m, T)
        np.testing.assert_allclose(ob.relative_pose_vector(T_m, T), np.concatenate([dp, dw]), atol=1e-12)


def test_absolute_orientations_stay_clear_of_the_axis_angle_flip(kin):
    """Palm-down hands are a half turn from the world axes; the absolute vector measures from
    a palm-down reference instead, so the initial pose sits 30 degrees from it."""
    q = d.initial_configuration()
    for side in d.SIDES:
        palm = kin.frame_pose(q, d.palm_frame(side))
        assert abs(np.linalg.norm(Rotation.from_matrix(palm[:3, :3]).as_rotvec()) - math.pi) < 0.01
        angle = np.linalg.norm(ob.absolute_pose_vector(palm)[3:])
        assert angle == pytest.approx(math.radians(30), abs=0.01)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"focus={c.focus}-rel={c.relative}-{'+'.join(c.sides)}")
def test_action_vectors_invert_exactly(cfg):
    rng = np.random.default_rng(2)
    pre_manipulation = random_actions(rng)[:, :7]
    current = random_actions(rng)
    chunk = random_actions(rng, (16,))
    vectors = ob.action_vector(cfg, chunk, pre_manipulation)
    assert vectors.shape == (16, cfg.action_dim) and vectors.dtype == np.float32
    back = ob.action_from_vector(cfg, vectors, pre_manipulation, current)
    assert back.shape == (16, 2, 13)
    for k, side in enumerate(d.SIDES):
        if side in cfg.sides:
            np.testing.assert_allclose(back[:, k, :3], chunk[:, k, :3], atol=1e-6)
            assert same_rotation(back[:, k, 3:7], chunk[:, k, 3:7], atol=1e-10)
            np.testing.assert_allclose(back[:, k, 7:], chunk[:, k, 7:], atol=1e-6)
        else:   # the idle hand holds the current command
            np.testing.assert_array_equal(back[:, k], np.broadcast_to(current[k], (16, 13)))
    again = ob.action_from_vector(cfg, ob.action_vector(cfg, back, pre_manipulation), pre_manipulation, current)
    np.testing.assert_allclose(ob.action_vector(cfg, again, pre_manipulation), vectors, atol=2e-6)
    single = ob.action_from_vector(cfg, vectors[3], pre_manipulation, current)
    np.testing.assert_array_equal(single, back[3])


def test_state_layout_and_the_state_at_the_pre_manipulation_pose(kin):
    q = d.initial_configuration()
    q[d.hand_slice("right")] = np.linspace(0.1, 0.6, 6)
    palms = np.stack([ob.pose_vectors(kin.frame_pose(q, d.palm_frame(s))) for s in d.SIDES])
    cfg = ob.ObservationConfig(sides=("right", "left"))
    assert cfg.sides == ("left", "right")            # always in SIDES order
    state = ob.state_vector(cfg, q, palms, palms)
    assert state.shape == (24,) and state.dtype == np.float32 and len(cfg.state_names()) == 24
    right = slice(12, 24)
    np.testing.assert_allclose(state[right][:6], 0.0, atol=1e-6)    # at T_m: no offset
    np.testing.assert_array_equal(state[right][6:], q[d.hand_slice("right")].astype(np.float32))
    assert cfg.state_names()[12] == "right.dp_x" and cfg.state_names()[-1] == "right.thumb_rotation"
    absolute = ob.state_vector(ob.ObservationConfig(relative=False), q, palms, None)
    np.testing.assert_allclose(absolute[:3], palms[1, :3], atol=1e-6)
    with pytest.raises(ValueError, match="pre-manipulation"):
        ob.state_vector(ob.ObservationConfig(), q, palms, None)


def test_config_round_trips_and_rejects_nonsense():
    cfg = ob.ObservationConfig(focus=False, relative=True, sides=("left",), crop_size=96,
                               full_image_size=(320, 180), enlarge=2.5)
    assert ob.ObservationConfig.from_json(cfg.to_json()) == cfg
    assert cfg.image_shape == (1, 180, 320, 3)
    assert cfg.layout()["images"] == [1, 180, 320, 3]
    assert ob.ObservationConfig(sides=("left", "right")).image_shape == (2, 128, 128, 3)
    for bad in ({"sides": ()}, {"sides": ("middle",)}, {"sides": ("left", "left")}, {"enlarge": 0.5},
                {"crop_size": 2}):
        with pytest.raises(ValueError):
            ob.ObservationConfig(**bad)


# --------------------------------------------------------------------------- crop and box


def test_the_crop_is_the_box_resized_and_zero_outside_the_image():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(360, 640, 3), dtype=np.uint8)
    np.testing.assert_array_equal(ob.hand_focus_crop(rgb, (100, 50, 164, 114), 64), rgb[50:114, 100:164])
    corner = ob.hand_focus_crop(rgb, (-10, -20, 30, 20), 40)
    assert not corner[:20].any() and not corner[:, :10].any()
    np.testing.assert_array_equal(corner[20:, 10:], rgb[:20, :30])
    assert not ob.hand_focus_crop(rgb, (700, 400, 800, 500), 32).any()
    assert ob.hand_focus_crop(rgb, (0, 0, 300, 300), 128).shape == (128, 128, 3)


def test_the_box_is_the_square_twice_the_projected_hand(kin):
    q = d.initial_configuration()
    K = d.camera_intrinsics()
    T_cam = kin.frame_pose(q, d.HEAD_CAMERA_LEFT)
    uv, _ = project(K, T_cam, ob.hand_points(q, "right", kin))
    extent = (uv.max(axis=0) - uv.min(axis=0) + 1.0).max()
    x0, y0, x1, y1 = ob.hand_focus_box(K, T_cam, q, "right", kin)
    assert x1 - x0 == y1 - y0 == pytest.approx(2 * extent, abs=1)
    centre = (uv.max(axis=0) + uv.min(axis=0)) / 2
    np.testing.assert_allclose([(x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2], centre, atol=0.5)
    assert len(ob.hand_points(q, "right", kin)) > 400    # every primitive, not a few points
    behind = T_cam.copy()      # the camera turned round: no hand point in front of it
    behind[:3, :3] = T_cam[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
    assert ob.hand_focus_box(K, behind, q, "right", kin) == (140, 0, 500, 360)


def segmentation(world: SimWorld, T_world_camera) -> np.ndarray:
    """PyBullet's per-pixel (body, link) segmentation from the head camera's pinhole."""
    width, height = world.camera_size
    _, _, _, _, seg = p.getCameraImage(
        width, height, viewMatrix=view_matrix(T_world_camera).T.reshape(-1).tolist(),
        projectionMatrix=projection_matrix(world.K, width, height, 0.05, 20.0).T.reshape(-1).tolist(),
        renderer=p.ER_TINY_RENDERER, flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
        physicsClientId=world.client)
    return np.asarray(seg).reshape(height, width)


@pytest.fixture(scope="module")
def world():
    # The box is computed from the reported joints and the nominal camera, the silhouette rendered
    # there: the geometry compared needs the twin without its calibration error.
    w = SimWorld(renderer="tiny", sensor="ideal", calibration="exact")
    yield w
    w.close()


def at_pre_manipulation(world, kin, task: str, seed: int):
    """The scene with the hand(s) at the pre-manipulation pose; returns (q, pose candidate)."""
    scene = make_scene(task, "in", seed)
    world.reset(scene)
    target = scene.target
    best = pm.for_object(target.name, transform_from_pose(target.position, target.quat_xyzw),
                         task_spec(task).hands)[0]
    q = d.initial_configuration()
    for side, T_m in best.poses.items():
        result = kin.solve_ik_multi_seed(side, T_m, q)
        assert result.success, result.reason
        q[d.arm_slice(side)] = result.q[d.arm_slice(side)]
    world.teleport(q)
    return q, best, target.name


@pytest.mark.parametrize("task, seed", [("grasp_cup", 0), ("pinch_toy", 1), ("hold_scanner", 2), ("lift_tray", 0)])
def test_the_hand_focus_crop_holds_the_hand_and_the_object(world, kin, task, seed):
    q, best, name = at_pre_manipulation(world, kin, task, seed)
    image = world.render_camera("left")
    seg = segmentation(world, image.T_world_camera)
    body, link = seg & ((1 << 24) - 1), (seg >> 24) - 1
    target = body == world.bodies[name]
    crop_size = ob.ObservationConfig().crop_size
    for side in best.poses:
        links = [world.link_ids[d.hand_base_frame(side)]]
        links += [world.link_ids[d.hand_link_name(n)] for n in d.all_hand_joint_names(side)]
        hand = (body == world.robot) & np.isin(link, links)
        x0, y0, x1, y1 = ob.hand_focus_box(image.K, image.T_world_camera, q, side, kin)
        inside = np.zeros_like(hand)
        inside[max(y0, 0):y1, max(x0, 0):x1] = True
        rows, cols = np.nonzero(hand)
        silhouette = max(cols.max() - cols.min(), rows.max() - rows.min()) + 1
        object_inside = (target & inside).sum()
        print(f"{task} {side}: box {x1 - x0} px, hand silhouette {silhouette} px, hand inside "
              f"{(hand & inside).sum() / hand.sum():.3f}, object inside {object_inside / target.sum():.3f}")
        # the tray's hooking hands hang fingers down at its ends and show the camera their edge
        assert hand.sum() > (200 if name == "tray" else 500) and (hand & inside).sum() == hand.sum()
        assert 1.9 <= (x1 - x0) / silhouette <= 2.6          # the geometry matches what is rendered
        if name == "tray":      # larger than the hand: each crop holds its end of the tray
            assert object_inside >= 0.05 * (x1 - x0) ** 2
        else:
            assert object_inside >= 0.95 * target.sum()
        crop = ob.hand_focus_crop(image.rgb, (x0, y0, x1, y1), crop_size)
        assert crop.std() > 5       # real content, not padding


def test_episode_observations_equal_frame_by_frame_ones(kin):
    """Training's batched path gives what the live policy computes per frame."""
    rng = np.random.default_rng(4)
    q0 = d.initial_configuration()
    T_cam = kin.frame_pose(q0, d.HEAD_CAMERA_LEFT)
    frames = 5
    qs = q0 + rng.normal(scale=0.05, size=(frames, 24))
    qs[:, 12:] = np.abs(qs[:, 12:])
    palms = np.stack([[ob.pose_vectors(kin.frame_pose(q, d.palm_frame(s))) for s in d.SIDES] for q in qs])
    episode = {
        "frame_index": np.arange(frames),
        "observation.images.head_left": rng.integers(0, 256, size=(frames, 360, 640, 3), dtype=np.uint8),
        "observation.camera_intrinsics": np.tile(d.camera_intrinsics(), (frames, 1, 1)).astype(np.float32),
        "observation.camera_pose": np.tile(T_cam, (frames, 1, 1)).astype(np.float32),
        "observation.state": qs.astype(np.float32), "observation.palm_pose": palms.astype(np.float32),
        "pre_manipulation_pose": np.tile(palms[0], (frames, 1, 1)).astype(np.float32),
        "action": random_actions(rng, (frames,)).astype(np.float32),
    }
    for cfg in CONFIGS:
        batch = ob.episode_observations(cfg, episode, kin)
        for t in range(frames):
            single = ob.build_observation(
                cfg, episode["observation.images.head_left"][t], episode["observation.camera_intrinsics"][t],
                episode["observation.camera_pose"][t], episode["observation.state"][t],
                episode["observation.palm_pose"][t], episode["pre_manipulation_pose"][t], kin)
            np.testing.assert_array_equal(batch["images"][t], single["images"])
            np.testing.assert_array_equal(batch["boxes"][t], single["boxes"])
            np.testing.assert_allclose(batch["state"][t], single["state"], rtol=0, atol=1e-7)
            action = ob.action_vector(cfg, episode["action"][t], episode["pre_manipulation_pose"][t])
            np.testing.assert_allclose(batch["action"][t], action, rtol=0, atol=1e-7)


def test_build_observation_cost(kin):
    """Printed, not asserted: the live policy builds one observation per camera frame."""
    q = d.initial_configuration()
    K = d.camera_intrinsics()
    T_cam = kin.frame_pose(q, d.HEAD_CAMERA_LEFT)
    palms = np.stack([ob.pose_vectors(kin.frame_pose(q, d.palm_frame(s))) for s in d.SIDES])
    rgb = np.random.default_rng(5).integers(0, 256, size=(360, 640, 3), dtype=np.uint8)
    for cfg in (ob.ObservationConfig(), ob.ObservationConfig(sides=("left", "right")),
                ob.ObservationConfig(focus=False, relative=False)):
        ob.build_observation(cfg, rgb, K, T_cam, q, palms, palms, kin)
        start, runs = time.perf_counter(), 200
        for _ in range(runs):
            obs = ob.build_observation(cfg, rgb, K, T_cam, q, palms, palms, kin)
        elapsed = (time.perf_counter() - start) / runs * 1e3
        print(f"build_observation focus={cfg.focus} relative={cfg.relative} sides={'+'.join(cfg.sides)}: "
              f"{elapsed:.2f} ms, images {obs['images'].shape}, state {obs['state'].shape}")
        assert obs["images"].shape == cfg.image_shape and obs["state"].shape == (cfg.state_dim,)
