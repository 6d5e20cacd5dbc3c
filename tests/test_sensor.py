"""The ZED2-like head camera: stereo depth error grows with z², holes where the right camera
cannot see, sensor effects drawn from the scene seed, frames reproducible byte for byte."""

import numpy as np
import pybullet as p
import pytest

from services.sim import sensor as zed
from services.sim.camera import render
from services.sim.world import SimWorld
from shared.geometry import make_transform
from shared.objects.scenes import make_scene
from shared.robot.description import HEAD_CAMERA, camera_intrinsics

W, H = 640, 360
K = camera_intrinsics(W, H)
# Left optical frame at (0, 0, 1) looking along world +x: camera x (right) = world -y.
R_CAM = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])
T_LEFT = make_transform(R_CAM, [0, 0, 1.0])
T_RIGHT = make_transform(R_CAM, [0, -HEAD_CAMERA.baseline, 1.0])


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


def box(client, half, position, rgba=(0.8, 0.6, 0.4, 1)):
    shape = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    return p.createMultiBody(0, -1, shape, basePosition=position, physicsClientId=client)


def stereo(client, seed=0):
    rgb, depth = render(client, K, T_LEFT, W, H)
    _, right = render(client, K, T_RIGHT, W, H)
    gray = rgb.mean(axis=2).astype(np.uint8)
    measured = zed.stereo_depth(depth, right, gray, K, HEAD_CAMERA.baseline, +1, np.random.default_rng(seed))
    return depth, measured


def test_depth_error_grows_with_the_square_of_the_distance(client):
    spread = {}
    for z in (0.6, 1.2):
        wall = box(client, [0.01, 3, 3], [z + 0.01, 0, 1])
        truth, measured = stereo(client)
        p.removeBody(wall, physicsClientId=client)
        centre = (slice(90, 270), slice(200, 440))
        t, m = truth[centre], measured[centre]
        ok = m > 0
        assert ok.mean() > 0.9   # a plane facing the camera is measured almost everywhere
        np.testing.assert_allclose(t, z, atol=1e-3)
        error = m[ok] - t[ok]
        assert abs(np.median(error)) < 0.002 * z * z / 0.36   # unbiased
        spread[z] = 1.4826 * np.median(np.abs(error - np.median(error)))
    # sigma_z = sigma_d z² / (f B): x4 from 0.6 to 1.2 m; ~1 % of range (<= 2 % untextured) at 1.2 m
    assert 3.0 < spread[1.2] / spread[0.6] < 5.5, spread
    assert 0.003 < spread[1.2] < 0.03, spread


def test_holes_where_the_right_camera_cannot_see(client):
    """A box at 0.8 m in front of a wall at 1.5 m: the right camera (at the left camera's +x)
    cannot see the wall just left of the box's left edge in the left image, a strip as wide as
    the disparity difference f·B·(1/0.8 - 1/1.5) ≈ 20 px."""
    box(client, [0.01, 3, 3], [1.51, 0, 1])
    box(client, [0.05, 0.15, 0.15], [0.85, 0, 1], rgba=(0.2, 0.4, 0.9, 1))
    truth, measured = stereo(client)
    rows = slice(H // 2 - 20, H // 2 + 20)
    near = truth[H // 2] < 1.0
    left_edge, right_edge = np.nonzero(near)[0][[0, -1]]
    width = K[0, 0] * HEAD_CAMERA.baseline * (1 / 0.8 - 1 / 1.5)
    strip = measured[rows, int(left_edge - width) + 3:left_edge - 2]
    assert (strip == 0).mean() > 0.95
    beyond = measured[rows, right_edge + 3:int(right_edge + width) - 2]   # the other side: seen
    assert (beyond > 0).mean() > 0.85
    on_box = measured[rows, left_edge + 4:right_edge - 4]
    assert (on_box > 0).mean() > 0.9 and np.all(np.abs(on_box[on_box > 0] - 0.8) < 0.05)
    # Nothing at the image's left border the right camera does not cover (u < d).
    assert not measured[:, :int(K[0, 0] * HEAD_CAMERA.baseline / 1.5) - 1].any()


def test_flying_pixels_lie_between_foreground_and_background(client):
    box(client, [0.01, 3, 3], [1.51, 0, 1])
    box(client, [0.05, 0.15, 0.15], [0.85, 0, 1])
    truth, measured = stereo(client, seed=3)
    edge = np.abs(np.diff(truth, axis=1)) > 0.3
    between = (measured > 0.9) & (measured < 1.3)
    assert between[:, 1:][edge].any() or between[:, :-1][edge].any()
    assert between.mean() < 0.01   # only at the edges


def world(seed, **kw):
    w = SimWorld(renderer="tiny", camera_size=(320, 180), **kw)
    w.reset(make_scene("grasp_cup", "in", seed))
    return w


def frames(w):
    out = []
    for seq in range(2):
        w.set_targets(w.targets + 0.01)
        w.step(16)
        images = w.render_cameras(("left", "right"), seq)
        out += [images[c].rgb.tobytes() + images[c].depth.tobytes() for c in ("left", "right")]
    return out


def test_the_same_seed_gives_the_same_frames_byte_for_byte():
    a, b, c = world(1000), world(1000), world(1001)
    try:
        fa, fb, fc = frames(a), frames(b), frames(c)
        assert fa == fb
        assert all(x != y for x, y in zip(fa, fc))
        # The same scene and state, another frame number: other noise.
        assert a.render_camera("left", 7).rgb.tobytes() != a.render_camera("left", 8).rgb.tobytes()
    finally:
        for w in (a, b, c):
            w.close()


def test_ideal_exact_reproduces_the_perfect_render():
    w = world(1000, sensor="ideal", calibration="exact", physics="nominal")
    try:
        w.step(10)
        img = w.render_camera("left")
        rgb, depth = render(w.client, w.K, w.link_pose("head_camera_left"), 320, 180, lighting=w.lighting,
                            near=0.05, far=HEAD_CAMERA.max_depth, renderer=p.ER_TINY_RENDERER)
        assert img.rgb.tobytes() == rgb.tobytes() and img.depth.tobytes() == depth.tobytes()
        assert np.array_equal(img.T_world_camera, w.link_pose("head_camera_left"))
    finally:
        w.close()


@pytest.mark.parametrize("split, level", [("in", "moderate"), ("position", "moderate"), ("instance", "moderate"),
                                          ("background", "strong")])
def test_exposure_and_white_balance_stay_in_their_ranges(split, level):
    from services.sim.variation import strong
    assert strong(split) == (level == "strong")
    gains = []
    for seed in range(200):
        scene = make_scene("grasp_cup", "in", seed)
        scene = type(scene)(**{**scene.__dict__, "split": split}) if split != "in" else scene
        e = zed.draw_exposure(scene)
        assert zed.EXPOSURE_RANGE[level][0] <= e.gain <= zed.EXPOSURE_RANGE[level][1]
        assert e.white_balance[1] == 1.0
        assert all(zed.WHITE_BALANCE_RANGE[level][0] <= g <= zed.WHITE_BALANCE_RANGE[level][1]
                   for g in e.white_balance)
        gains.append(e.gain)
    assert np.std(np.log(gains)) > 0.5 * zed.EXPOSURE_SIGMA[level]


def test_rgb_noise_is_read_plus_shot_noise():
    grey = np.full((200, 200, 3), 128, np.uint8)
    out = zed.apply_rgb(grey, zed.Exposure(1.0, (1.0, 1.0, 1.0)), np.random.default_rng(0)).astype(float)
    expected = np.sqrt(zed.READ_NOISE_DN ** 2 + zed.SHOT_NOISE_GAIN * 128)
    assert abs(out.mean() - 128) < 0.1 and abs(out.std() - expected) < 0.1 * expected
    bright = zed.apply_rgb(grey, zed.Exposure(1.2, (1.0, 1.0, 1.0)), np.random.default_rng(0))
    assert abs(bright.mean() - 128 * 1.2) < 0.5
