"""Pinhole camera math shared by the sim, perception, planner and policy (OpenCV convention).

``K`` is the 3x3 intrinsic matrix with pixel centres at integer coordinates; the optical frame
``T_world_camera`` has z forward, x right, y down. Depth images hold camera-axis z in metres,
0 where nothing was measured.
"""

from __future__ import annotations

import numpy as np


def project(K: np.ndarray, T_world_camera: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and camera-axis depths (N,) of world points (N, 3)."""
    T_cam_world = np.linalg.inv(T_world_camera)
    pc = np.asarray(points_world, dtype=np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pc[:, :2] / z[:, None] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def backproject(K: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Camera-frame points (h, w, 3) of a depth image; pixels with depth 0 map to the origin."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth.astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def backproject_pixels(K: np.ndarray, depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (N, 3) of the valid (depth > 0) pixels, optionally inside ``mask``."""
    valid = depth > 0
    if mask is not None:
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
