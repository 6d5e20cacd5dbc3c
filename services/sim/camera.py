"""Render a pinhole camera in PyBullet: RGB and metric depth for given intrinsics and pose.

The camera model is OpenCV's: ``K`` with pixel centres at integer coordinates, the optical frame
``T_world_camera`` with z forward, x right, y down. PyBullet wants OpenGL matrices, so the
intrinsics become an off-axis frustum and the optical frame is flipped to OpenGL's (y up,
looking down -z). Depth comes back as camera-axis z in metres, 0 where nothing was hit.
"""

from __future__ import annotations

import numpy as np
import pybullet as p

# OpenCV optical frame -> OpenGL camera frame (flip y and z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float,
                      pixel_corners: bool = False) -> np.ndarray:
    """OpenGL projection (4x4) of the pinhole ``K``.

    OpenGL (the EGL renderer) samples pixel centres: column u at NDC x = (2u + 1)/w - 1 and
    image row v (rows counted from the bottom) at NDC y = 1 - (2v + 1)/h. PyBullet's
    TinyRenderer samples pixel corners instead (x = 2u/w - 1, y = 1 - (2v + 2)/h), half a pixel
    off — ``pixel_corners=True`` compensates. Either way the rendered image agrees with
    ``shared.camera.project`` to a small fraction of a pixel (tests/test_sim_camera.py).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width
    P[1, 1] = 2 * fy / height
    if pixel_corners:
        P[0, 2] = 1 - 2 * cx / width
        P[1, 2] = (2 * cy + 2) / height - 1
    else:
        P[0, 2] = 1 - (2 * cx + 1) / width
        P[1, 2] = (2 * cy + 1) / height - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def view_matrix(T_world_camera: np.ndarray) -> np.ndarray:
    """OpenGL view matrix (world -> GL camera) of an OpenCV optical frame."""
    T_world_gl = np.asarray(T_world_camera) @ _CV_TO_GL
    return np.linalg.inv(T_world_gl)


def depth_from_buffer(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """PyBullet's non-linear depth buffer -> camera-axis depth in metres; 0 beyond ``far``."""
    d = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * d)
    z[z >= far * 0.999] = 0.0  # the cleared buffer reads a hair under 1.0, not 1.0
    return z.astype(np.float32)


def render(client: int, K: np.ndarray, T_world_camera: np.ndarray, width: int, height: int, *,
           near: float = 0.05, far: float = 10.0, lighting: dict | None = None,
           renderer: int = p.ER_TINY_RENDERER) -> tuple[np.ndarray, np.ndarray]:
    """Render (rgb uint8 (h, w, 3), depth float32 metres (h, w)) from the camera.

    ``renderer`` must name the renderer that will actually draw: once the EGL plugin is loaded
    into a client, PyBullet draws every request of that client with it."""
    view = view_matrix(T_world_camera)
    proj = projection_matrix(K, width, height, near, far, pixel_corners=renderer == p.ER_TINY_RENDERER)
    _, _, rgba, depth, _ = p.getCameraImage(
        width, height,
        viewMatrix=view.T.reshape(-1).tolist(),
        projectionMatrix=proj.T.reshape(-1).tolist(),
        renderer=renderer,
        flags=p.ER_NO_SEGMENTATION_MASK,
        physicsClientId=client,
        **(lighting or {}),
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
    return np.ascontiguousarray(rgb), depth_from_buffer(np.asarray(depth).reshape(height, width), near, far)
