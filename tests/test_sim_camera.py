"""The rendered camera agrees with the pinhole model: pixels where K predicts, exact depth."""

import pkgutil

import numpy as np
import pybullet as p
import pytest

from services.sim.camera import depth_from_buffer, render
from shared.camera import backproject, backproject_pixels, project
from shared.geometry import make_transform
from shared.robot.description import camera_intrinsics

# Optical frame at (0, 0, 1) looking along world +x (z forward, x right = world -y, y down).
T_CAM = make_transform(np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]]), [0, 0, 1.0])


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


def egl_client():
    c = p.connect(p.DIRECT)
    plugin = pkgutil.get_loader("eglRenderer")
    if plugin is None or p.loadPlugin(plugin.get_filename(), "_eglRendererPlugin", physicsClientId=c) < 0:
        p.disconnect(c)
        pytest.skip("the EGL renderer plugin does not load here")
    return c


# EGL's tessellated sphere makes its silhouette a few tenths of a pixel lopsided at 1280 px:
# there the check would measure the mesh, not the camera model.
@pytest.mark.parametrize("renderer, size", [("tiny", (640, 360)), ("tiny", (1280, 720)), ("tiny", (320, 180)),
                                            ("egl", (640, 360)), ("egl", (320, 180))])
def test_a_known_point_projects_to_the_pixel_the_intrinsics_predict(size, renderer):
    client = egl_client() if renderer == "egl" else p.connect(p.DIRECT)
    engine = p.ER_BULLET_HARDWARE_OPENGL if renderer == "egl" else p.ER_TINY_RENDERER
    w, h = size
    K = camera_intrinsics(w, h)
    for point in ([2.0, 0.0, 1.0], [1.5, -0.5, 0.7], [2.5, 0.9, 1.4]):
        body = p.createMultiBody(0, -1, p.createVisualShape(p.GEOM_SPHERE, radius=0.03, physicsClientId=client),
                                 basePosition=point, physicsClientId=client)
        _, depth = render(client, K, T_CAM, w, h, renderer=engine)
        p.removeBody(body, physicsClientId=client)
        v, u = np.nonzero(depth > 0)
        (uv,), _ = project(K, T_CAM, np.array([point]))
        # The silhouette of a sphere is centred on its centre's projection (to first order).
        assert abs(u.mean() - uv[0]) < 0.25 and abs(v.mean() - uv[1]) < 0.25, (renderer, u.mean() - uv[0], v.mean() - uv[1])
    p.disconnect(client)


def test_depth_is_metric_camera_axis_depth(client):
    w, h = 640, 360
    K = camera_intrinsics(w, h)
    # A wall 1.7 m in front of the camera: every pixel sees z = 1.7 exactly (planar in z).
    wall = p.createMultiBody(0, -1, p.createVisualShape(p.GEOM_BOX, halfExtents=[0.01, 5, 5], physicsClientId=client),
                             basePosition=[1.71, 0, 1], physicsClientId=client)
    _, depth = render(client, K, T_CAM, w, h)
    np.testing.assert_allclose(depth, 1.7, atol=2e-4)
    points = backproject(K, depth)
    np.testing.assert_allclose(points[..., 2], 1.7, atol=2e-4)
    world = points.reshape(-1, 3) @ T_CAM[:3, :3].T + T_CAM[:3, 3]
    np.testing.assert_allclose(world[:, 0], 1.7, atol=2e-4)  # back-projected onto the wall
    p.removeBody(wall, physicsClientId=client)
    _, empty = render(client, K, T_CAM, w, h)
    assert not empty.any()  # nothing hit -> 0, not the far plane
    assert backproject_pixels(K, empty).shape == (0, 3)


def test_depth_buffer_conversion_is_the_exact_inverse():
    near, far = 0.05, 10.0
    z = np.array([0.05, 0.3, 1.0, 4.2, 9.9])
    d = (far + near - 2 * far * near / z) / (far - near) * 0.5 + 0.5  # OpenGL window depth of z
    np.testing.assert_allclose(depth_from_buffer(d, near, far), z, rtol=1e-6)
