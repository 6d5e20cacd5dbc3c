"""The ZED2-like camera without a render of its partner: the partner's view reconstructed from the
camera's own render (continued past the border) gives the rendered partner's occlusion holes, the
per-scene noise field gives unit normal noise that differs frame to frame, and a zed2 frame
renders its own camera only."""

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
FB = float(K[0, 0]) * HEAD_CAMERA.baseline
R_CAM = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])   # looking along world +x, camera x = world -y
T_LEFT = make_transform(R_CAM, [0, 0, 1.0])
T_RIGHT = make_transform(R_CAM, [0, -HEAD_CAMERA.baseline, 1.0])
BEYOND = round(zed.BEYOND_FRACTION * W)


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


def box(client, half, position):
    shape = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=(0.8, 0.6, 0.4, 1), physicsClientId=client)
    return p.createMultiBody(0, -1, shape, basePosition=position, physicsClientId=client)


def masks(client):
    """(seen, matchable by the right camera's render, reconstructed with the strip, without)."""
    _, wide = render(client, K, T_LEFT, W + BEYOND, H)
    depth, beyond = np.ascontiguousarray(wide[:, :W]), wide[:, W:]
    _, right = render(client, K, T_RIGHT, W, H)
    disparity = np.zeros_like(depth)
    np.divide(np.float32(FB), depth, out=disparity, where=depth > 0)
    return (depth > 0, zed.matchable(disparity, depth, right, FB, +1),
            zed.matchable(disparity, depth, None, FB, +1, beyond), zed.matchable(disparity, depth, None, FB, +1))


def test_a_thin_occluder_hides_a_strip_as_wide_as_itself(client):
    """A 2 cm pole at 0.8 m before a wall at 1.5 m hides from the right camera a strip of the wall
    as wide as the pole (~7 px), ~20 px left of it, not everything between the two."""
    box(client, [0.01, 3, 3], [1.51, 0, 1])
    box(client, [0.01, 0.01, 0.5], [0.81, 0, 1])
    seen, rendered, reconstructed, _ = masks(client)
    rows = slice(H // 2 - 40, H // 2 + 40)
    np.testing.assert_array_equal(reconstructed[rows], rendered[rows])
    hidden = (seen & ~reconstructed)[H // 2, 80:]   # past the left border strip (u < d)
    assert 5 <= hidden.sum() <= 9


def test_the_reconstructed_partner_gives_the_rendered_partners_holes(client):
    box(client, [0.01, 3, 3], [1.51, 0, 1])
    box(client, [0.05, 0.15, 0.15], [0.85, 0, 1])
    box(client, [0.05, 0.03, 0.2], [0.65, 0.25, 0.9])
    seen, rendered, reconstructed, _ = masks(client)
    assert (seen & ~rendered).sum() > 10_000
    assert (rendered[seen] == reconstructed[seen]).mean() > 0.998


def test_an_occluder_past_the_border_needs_the_strip(client):
    """A box at 0.4 m just past the left image's right border, which the right camera sees: it
    hides the wall behind from the right camera, and only the render past the border knows."""
    box(client, [0.01, 3, 3], [1.51, 0, 1])
    box(client, [0.01, 0.07, 0.5], [0.41, -0.53, 1])
    seen, rendered, reconstructed, without = masks(client)
    region = (slice(H // 2 - 40, H // 2 + 40), slice(595, 636))
    assert seen[region].all()
    assert not rendered[region].any() and not reconstructed[region].any()
    assert without[region].all()


def test_the_noise_field_gives_unit_normal_noise_that_differs_per_frame():
    field = zed.NoiseField(np.random.default_rng(0), (H, W))
    frames = [field.sample(np.random.default_rng(seq)) for seq in range(4)]
    for rgb, depth in frames:
        assert rgb.shape == (H, W, 3) and depth.shape == (H, W)
        for x in (rgb, depth):
            assert abs(float(x.mean())) < 0.01 and abs(float(x.std()) - 1) < 0.01
        assert abs(np.corrcoef(rgb[..., 0].ravel(), depth.ravel())[0, 1]) < 0.01
    a, b = frames[0][0], frames[1][0]
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.01   # another window: independent cells
    assert np.array_equal(field.sample(np.random.default_rng(2))[0], frames[2][0])


def test_a_zed2_frame_renders_its_own_camera_only(monkeypatch):
    w = SimWorld(renderer="tiny", camera_size=(320, 180))
    try:
        w.reset(make_scene("grasp_cup", "in", 1000))
        calls = []
        real = w._render
        monkeypatch.setattr(w, "_render", lambda T, extend=0: calls.append(extend) or real(T, extend))
        left = w.render_camera("left", 3)
        right = w.render_camera("right", 3)
        assert calls == [64, -64]
        assert left.rgb.shape == right.rgb.shape == (180, 320, 3) and left.depth.shape == (180, 320)
        assert (left.depth > 0).mean() > 0.5 and (right.depth > 0).mean() > 0.5
    finally:
        w.close()


def test_a_frame_that_reuses_depth_carries_the_last_stereo_depth_never_the_render():
    w = SimWorld(renderer="tiny", camera_size=(320, 180))
    try:
        w.reset(make_scene("grasp_cup", "in", 1000))
        first = w.render_camera("left", 0)
        w.step(16)
        again = w.render_cameras(("left",), 1, reuse_depth=True)["left"]
        assert np.array_equal(again.depth, first.depth)
        assert not np.array_equal(again.rgb, first.rgb)          # its own RGB (its own noise)
        fresh = w.render_camera("left", 1)
        assert np.array_equal(fresh.rgb, again.rgb) and not np.array_equal(fresh.depth, first.depth)
        w.reset(make_scene("grasp_cup", "in", 1001))             # a reset forgets the last depth
        after = w.render_cameras(("left",), 0, reuse_depth=True)["left"]
        assert np.array_equal(after.depth, w.render_camera("left", 0).depth)
        ideal = SimWorld(renderer="tiny", camera_size=(320, 180), sensor="ideal")
        try:
            ideal.reset(make_scene("grasp_cup", "in", 1001))
            assert not np.array_equal(after.depth, ideal.render_camera("left", 0).depth)
        finally:
            ideal.close()
    finally:
        w.close()
