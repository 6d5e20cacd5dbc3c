"""Data-plane message types (binary codec). Control-plane requests and replies are plain JSON.

Each message validates its own shapes in ``__post_init__`` so that a malformed message is
rejected where it is built or decoded, never deep inside a consumer.
"""

from __future__ import annotations

import numpy as np

from shared.codec import message


def _require(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


def _check_shape(name: str, arr: np.ndarray, shape: tuple) -> None:
    ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape))
    _require(ok, f"{name} has shape {arr.shape}, expected {tuple('*' if s is None else s for s in shape)}")


@message("camera_frame", version=1)
class CameraFrame:
    """One rectified camera image with depth, intrinsics and extrinsics.

    ``depth`` is camera-axis depth in metres (0 where nothing was seen); ``K`` the 3x3 pinhole
    intrinsics; ``T_world_camera`` the optical frame (z forward, x right, y down) in ``world``.
    """

    camera: str
    seq: int
    stamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray

    def __post_init__(self):
        _check_shape("rgb", self.rgb, (None, None, 3))
        _require(self.rgb.dtype == np.uint8, f"rgb must be uint8, got {self.rgb.dtype}")
        h, w = self.rgb.shape[:2]
        _check_shape("depth", self.depth, (h, w))
        _require(self.depth.dtype == np.float32, f"depth must be float32, got {self.depth.dtype}")
        _check_shape("K", self.K, (3, 3))
        _check_shape("T_world_camera", self.T_world_camera, (4, 4))

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])
