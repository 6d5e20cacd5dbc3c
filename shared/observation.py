"""The OFA policy's observations and actions, built in one place for training and for serving.

Paper §3.4. Training (on recorded episodes) and the live policy service (on camera frames and
robot states) both call :func:`build_observation` and :func:`action_vector` /
:func:`action_from_vector`, so the two can never disagree on what the model sees or means.

- **Hand-focus image**: the hand's URDF geometry (every collision primitive of the hand base and
  its twelve finger links, placed by forward kinematics at the measured joints, plus the
  fingertips) is projected into the head camera; the enclosing rectangle is enlarged 2x about its
  centre, made square, cropped (zero padding where it leaves the image) and resized.
- **Relative pose** (``relative=True``): a palm pose T as [Δp, Δω] w.r.t. the episode's
  pre-manipulation pose T_m: Δp = R_mᵀ (p − p_m) (in T_m's frame), Δω = axis-angle of R_mᵀ R.
- **Absolute pose** (``relative=False``, the ablations and ACT): world xyz and the axis-angle of
  R_REFᵀ R, with R_REF a fixed palm-down orientation. Not the world axis-angle itself: a palm
  facing down is a half turn from the world axes, where axis-angle flips sign from frame to frame.

State and action vectors hold, for each used side in SIDES order, [pose (6), fingers (6)]:
finger angles are the measured actuators (state) or the commanded ones (action), in rad, in the
Inspire order. Poses on the bus and in datasets are (2, 7) arrays: rows left/right, xyz + quat
xyzw. No Zenoh, no torch: numpy, scipy, OpenCV and the robot model only.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from shared.camera import project
from shared.geometry import rpy_to_matrix
from shared.robot import description as d
from shared.robot import shapes

POSE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
FINGER_COUNT = len(d.HAND_ACTUATORS)
ACTION_WIDTH = len(POSE_NAMES) + FINGER_COUNT     # a side's row of a (2, 13) action
SIDE_DIM = 6 + FINGER_COUNT                       # a side's share of a state/action vector

# The absolute orientation reference: palm normal down, fingers forward (the same for both
# hands). Every palm orientation the tasks use is within ~120 degrees of it.
R_REF = np.diag([1.0, -1.0, -1.0])

_MIN_DEPTH = 0.01      # m: hand points closer to (or behind) the camera plane are not projected
_MIN_BOX_SIDE = 8      # px: a degenerate projection still gives a croppable box
_CYLINDER_RING = 12    # points on each end circle of a cylinder


# ---------------------------------------------------------------------------------------------
# The hand's geometry
# ---------------------------------------------------------------------------------------------


def _primitive_points(shape: shapes.Shape) -> np.ndarray:
    """Points (n, 3) in the shape's frame whose projection encloses the primitive's (a box's
    corners exactly; cylinders and spheres within a few percent of their radius)."""
    if shape.kind == "box":
        return np.array(list(itertools.product(*[(-s / 2, s / 2) for s in shape.size])))
    if shape.kind == "cylinder":
        radius, length = shape.size
        angles = np.linspace(0.0, 2 * math.pi, _CYLINDER_RING, endpoint=False)
        ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles)])
        return np.vstack([np.column_stack([ring, np.full(len(ring), z)]) for z in (-length / 2, length / 2)])
    directions = np.array([v for v in itertools.product((-1, 0, 1), repeat=3) if any(v)], dtype=float)
    return shape.size[0] * directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _shape_points_in_link(shape: shapes.Shape) -> np.ndarray:
    return _primitive_points(shape) @ rpy_to_matrix(shape.origin.rpy).T + np.asarray(shape.origin.xyz)


@dataclass(frozen=True)
class HandGeometry:
    """Sample points of one hand, each attached to a URDF frame."""

    frames: tuple[str, ...]     # the frames the points are given in
    points: np.ndarray          # (n, 4) homogeneous, in their frame
    frame_of_point: np.ndarray  # (n,) index into `frames`


@functools.cache
def hand_geometry(side: str) -> HandGeometry:
    """The hand base's and every hand link's primitives, and the five fingertip points."""
    links = [(d.hand_base_frame(side), shapes.hand_base_shapes(side))]
    links += [(d.hand_link_name(f"{side}_{joint.name}"), shapes.hand_link_shapes(side, joint.name))
              for joint in d.RIGHT_HAND_JOINTS]
    frames, blocks = [], []
    for frame, link_shapes in links:
        frames.append(frame)
        blocks.append(np.vstack([_shape_points_in_link(s) for s in link_shapes]))
    for finger in d.FINGERTIPS:
        frames.append(d.fingertip_frame(side, finger))
        blocks.append(np.zeros((1, 3)))
    points = np.vstack(blocks)
    owner = np.concatenate([np.full(len(b), i) for i, b in enumerate(blocks)])
    points = np.column_stack([points, np.ones(len(points))])
    points.setflags(write=False)
    owner.setflags(write=False)
    return HandGeometry(tuple(frames), points, owner)


def hand_points(q, side: str, kinematics) -> np.ndarray:
    """World positions (n, 3) of the hand's sample points at the canonical configuration q."""
    geometry = hand_geometry(side)
    poses = kinematics.frame_poses(q, geometry.frames)
    stacked = np.stack([poses[f] for f in geometry.frames])[geometry.frame_of_point]
    return np.einsum("nij,nj->ni", stacked[:, :3, :], geometry.points)


# ---------------------------------------------------------------------------------------------
# Hand-focus box and crop
# ---------------------------------------------------------------------------------------------


def square_box(centre_u: float, centre_v: float, side: float) -> tuple[int, int, int, int]:
    """The integer pixel box (x0, y0, x1, y1), x1/y1 exclusive, of a square centred on a point
    given in pixel-centre coordinates (OpenCV: pixel (0, 0) spans -0.5 … 0.5)."""
    size = max(_MIN_BOX_SIDE, int(round(side)))
    x0 = int(round(centre_u + 0.5 - size / 2))
    y0 = int(round(centre_v + 0.5 - size / 2))
    return x0, y0, x0 + size, y0 + size


def hand_focus_box(K, T_world_camera, q, side: str, kinematics, enlarge: float = 2.0,
                   image_size: tuple[int, int] = d.HEAD_CAMERA.default_size) -> tuple[int, int, int, int]:
    """The hand-focus box of one hand in the image: the rectangle enclosing the projected hand,
    enlarged `enlarge` times about its centre and made square (side = enlarge × its longer
    side). Integer (x0, y0, x1, y1), x1/y1 exclusive; it may extend past the image. With no hand
    point in front of the camera: the square of the image's height at the image centre.
    image_size is (width, height)."""
    uv, depth = project(np.asarray(K, dtype=np.float64), np.asarray(T_world_camera, dtype=np.float64),
                        hand_points(q, side, kinematics))
    uv = uv[depth > _MIN_DEPTH]
    if len(uv) == 0:
        width, height = image_size
        return square_box((width - 1) / 2, (height - 1) / 2, height)
    # Extents in pixel-edge terms: the outermost points' pixels are covered whole.
    low, high = uv.min(axis=0) - 0.5, uv.max(axis=0) + 0.5
    centre = (low + high) / 2
    return square_box(centre[0], centre[1], enlarge * float(np.max(high - low)))


def hand_focus_crop(rgb: np.ndarray, box, size: int) -> np.ndarray:
    """The box's pixels resized to (size, size, 3) uint8; zeros where the box leaves the image."""
    x0, y0, x1, y1 = (int(v) for v in box)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty box {box}")
    height, width = rgb.shape[:2]
    if 0 <= x0 and 0 <= y0 and x1 <= width and y1 <= height:
        patch = rgb[y0:y1, x0:x1]
    else:
        patch = np.zeros((y1 - y0, x1 - x0, 3), dtype=np.uint8)
        u0, v0, u1, v1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        if u0 < u1 and v0 < v1:
            patch[v0 - y0:v1 - y0, u0 - x0:u1 - x0] = rgb[v0:v1, u0:u1]
    return _resize(patch, (size, size))


def _resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Area averaging when shrinking (no aliasing), bilinear when enlarging; size is (w, h)."""
    if image.shape[1] == size[0] and image.shape[0] == size[1]:
        return np.ascontiguousarray(image)
    shrinking = image.shape[1] > size[0] or image.shape[0] > size[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


# ---------------------------------------------------------------------------------------------
# Poses: 4x4 matrices, (…, 7) vectors, relative and absolute 6-vectors
# ---------------------------------------------------------------------------------------------


def pose_matrices(poses) -> np.ndarray:
    """(…, 7) xyz + quat xyzw → (…, 4, 4) transforms."""
    poses = np.asarray(poses, dtype=np.float64)
    batch = poses.shape[:-1]
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = Rotation.from_quat(poses[..., 3:].reshape(-1, 4)).as_matrix().reshape(batch + (3, 3))
    T[..., :3, 3] = poses[..., :3]
    T[..., 3, 3] = 1.0
    return T


def _quaternions(R: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotations → (…, 4) quaternions xyzw with w >= 0."""
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))
    return np.where(q[..., 3:] < 0, -q, q)


def pose_vectors(T) -> np.ndarray:
    """(…, 4, 4) transforms → (…, 7) xyz + quat xyzw (w >= 0)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], _quaternions(T[..., :3, :3])], axis=-1)


def _rotvec(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def relative_pose_vector(T_m, T) -> np.ndarray:
    """[Δp (T_m's frame), Δω (axis-angle of R_mᵀ R)] (…, 6) of pose T w.r.t. T_m (4x4, batched)."""
    T_m, T = np.asarray(T_m, dtype=np.float64), np.asarray(T, dtype=np.float64)
    R_mt = np.swapaxes(T_m[..., :3, :3], -1, -2)
    dp = np.einsum("...ij,...j->...i", R_mt, T[..., :3, 3] - T_m[..., :3, 3])
    return np.concatenate([dp, _rotvec(R_mt @ T[..., :3, :3])], axis=-1)


def absolute_pose(T_m, vector) -> np.ndarray:
    """The pose (…, 4, 4) whose relative_pose_vector w.r.t. T_m is `vector` (…, 6)."""
    T_m, vector = np.asarray(T_m, dtype=np.float64), np.asarray(vector, dtype=np.float64)
    shape = np.broadcast_shapes(T_m.shape[:-2], vector.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = T_m[..., :3, :3] @ _rotation_matrix(vector[..., 3:])
    T[..., :3, 3] = np.einsum("...ij,...j->...i", T_m[..., :3, :3], vector[..., :3]) + T_m[..., :3, 3]
    T[..., 3, 3] = 1.0
    return T


def absolute_pose_vector(T) -> np.ndarray:
    """[world xyz, axis-angle of R_REFᵀ R] (…, 6) of pose T (…, 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], _rotvec(R_REF.T @ T[..., :3, :3])], axis=-1)


def pose_from_absolute_vector(vector) -> np.ndarray:
    """The inverse of absolute_pose_vector: (…, 6) → (…, 4, 4)."""
    vector = np.asarray(vector, dtype=np.float64)
    T = np.zeros(vector.shape[:-1] + (4, 4))
    T[..., :3, :3] = R_REF @ _rotation_matrix(vector[..., 3:])
    T[..., :3, 3] = vector[..., :3]
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObservationConfig:
    """What a method observes. focus: one hand-focus crop per used side (crop_size²) instead of
    the full head image resized to full_image_size (width, height); relative: poses w.r.t. the
    pre-manipulation pose instead of absolute. sides are kept in SIDES order."""

    focus: bool = True
    relative: bool = True
    sides: tuple[str, ...] = ("right",)
    crop_size: int = 128
    full_image_size: tuple[int, int] = (256, 144)
    enlarge: float = 2.0

    def __post_init__(self):
        sides = tuple(self.sides)
        unknown = set(sides) - set(d.SIDES)
        if unknown or not sides or len(set(sides)) != len(sides):
            raise ValueError(f"sides must be distinct names among {d.SIDES}, got {self.sides!r}")
        object.__setattr__(self, "sides", tuple(s for s in d.SIDES if s in sides))
        object.__setattr__(self, "full_image_size", tuple(int(v) for v in self.full_image_size))
        if self.crop_size < 8 or min(self.full_image_size) < 8:
            raise ValueError("images must be at least 8 pixels on a side")
        if not self.enlarge >= 1.0:
            raise ValueError(f"enlarge must be at least 1, got {self.enlarge}")

    @property
    def image_shape(self) -> tuple[int, int, int, int]:
        """(n_images, H, W, 3) of build_observation's images."""
        if self.focus:
            return (len(self.sides), self.crop_size, self.crop_size, 3)
        width, height = self.full_image_size
        return (1, height, width, 3)

    @property
    def state_dim(self) -> int:
        return SIDE_DIM * len(self.sides)

    @property
    def action_dim(self) -> int:
        return SIDE_DIM * len(self.sides)

    def _pose_names(self) -> tuple[str, ...]:
        if self.relative:
            return ("dp_x", "dp_y", "dp_z", "dw_x", "dw_y", "dw_z")
        return ("x", "y", "z", "rx", "ry", "rz")

    def state_names(self) -> list[str]:
        return [f"{side}.{name}" for side in self.sides for name in (*self._pose_names(), *d.HAND_ACTUATORS)]

    def action_names(self) -> list[str]:
        return self.state_names()

    def to_json(self) -> dict:
        return {**asdict(self), "sides": list(self.sides), "full_image_size": list(self.full_image_size)}

    @classmethod
    def from_json(cls, data: dict) -> "ObservationConfig":
        return cls(bool(data["focus"]), bool(data["relative"]), tuple(data["sides"]), int(data["crop_size"]),
                   tuple(data["full_image_size"]), float(data["enlarge"]))

    def layout(self) -> dict:
        """Everything a checkpoint must agree on with the code that feeds it."""
        return {"images": list(self.image_shape), "state": self.state_names(), "action": self.action_names()}


# ---------------------------------------------------------------------------------------------
# Observation and action vectors
# ---------------------------------------------------------------------------------------------


def _pose_part(cfg: ObservationConfig, poses, pre_manipulation, side_index: int) -> np.ndarray:
    """(…, 6) pose vectors of one side's (…, 2, 7) poses, as the config wants them."""
    T = pose_matrices(np.asarray(poses)[..., side_index, :7])
    if not cfg.relative:
        return absolute_pose_vector(T)
    if pre_manipulation is None:
        raise ValueError("a relative observation needs the pre-manipulation pose")
    return relative_pose_vector(pose_matrices(np.asarray(pre_manipulation)[..., side_index, :]), T)


def _pose_from_part(cfg: ObservationConfig, part, pre_manipulation, side_index: int) -> np.ndarray:
    if not cfg.relative:
        return pose_vectors(pose_from_absolute_vector(part))
    if pre_manipulation is None:
        raise ValueError("a relative action needs the pre-manipulation pose")
    T_m = pose_matrices(np.asarray(pre_manipulation)[..., side_index, :])
    return pose_vectors(absolute_pose(T_m, part))


def state_vector(cfg: ObservationConfig, q, palm_poses, pre_manipulation) -> np.ndarray:
    """The proprioception (…, state_dim) float32: per used side [pose (6), finger angles (6)]."""
    q = np.asarray(q, dtype=np.float64)
    parts = []
    for side in cfg.sides:
        index = d.SIDES.index(side)
        parts += [_pose_part(cfg, palm_poses, pre_manipulation, index), q[..., d.hand_slice(side)]]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def observation_images(cfg: ObservationConfig, rgb, K, T_world_camera, q, kinematics):
    """(images (n, H, W, 3) uint8, boxes (n, 4) int): one hand-focus crop per used side, or the
    whole image resized (its box is the whole frame)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
    height, width = rgb.shape[:2]
    if not cfg.focus:
        return _resize(rgb, cfg.full_image_size)[None], np.array([[0, 0, width, height]])
    boxes = np.array([hand_focus_box(K, T_world_camera, q, side, kinematics, cfg.enlarge, (width, height))
                      for side in cfg.sides])
    return np.stack([hand_focus_crop(rgb, box, cfg.crop_size) for box in boxes]), boxes


def build_observation(cfg: ObservationConfig, rgb, K, T_world_camera, q, palm_poses, pre_manipulation,
                      kinematics) -> dict[str, np.ndarray]:
    """One frame's observation: {"images": uint8 (n, H, W, 3), "state": float32 (state_dim,),
    "boxes": int (n, 4) the image box each image was cut from}. q: the measured canonical joints;
    palm_poses, pre_manipulation: (2, 7) (pre_manipulation may be None when not relative);
    kinematics: a RobotKinematics (one per thread)."""
    images, boxes = observation_images(cfg, rgb, K, T_world_camera, q, kinematics)
    return {"images": images, "state": state_vector(cfg, q, palm_poses, pre_manipulation), "boxes": boxes}


def action_vector(cfg: ObservationConfig, action, pre_manipulation) -> np.ndarray:
    """Absolute (…, 2, 13) actions (palm pose 7 + finger targets 6 per side) → (…, action_dim)
    float32 model targets: per used side [pose (6), finger targets (6)]."""
    action = np.asarray(action, dtype=np.float64)
    if action.shape[-2:] != (2, ACTION_WIDTH):
        raise ValueError(f"expected actions of shape (…, 2, {ACTION_WIDTH}), got {action.shape}")
    parts = []
    for side in cfg.sides:
        index = d.SIDES.index(side)
        parts += [_pose_part(cfg, action, pre_manipulation, index), action[..., index, 7:]]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def action_from_vector(cfg: ObservationConfig, vector, pre_manipulation, current_action) -> np.ndarray:
    """The inverse of action_vector: (…, action_dim) → absolute (…, 2, 13) float64 actions. The
    sides the config does not use are copied from current_action (2, 13) (e.g. the last command,
    so that the idle hand holds)."""
    vector = np.asarray(vector, dtype=np.float64)
    if vector.shape[-1] != cfg.action_dim:
        raise ValueError(f"expected action vectors of {cfg.action_dim} values, got shape {vector.shape}")
    current = np.asarray(current_action, dtype=np.float64)
    if current.shape != (2, ACTION_WIDTH):
        raise ValueError(f"current_action must be (2, {ACTION_WIDTH}), got {current.shape}")
    out = np.broadcast_to(current, vector.shape[:-1] + current.shape).copy()
    for k, side in enumerate(cfg.sides):
        index = d.SIDES.index(side)
        part = vector[..., k * SIDE_DIM:(k + 1) * SIDE_DIM]
        out[..., index, :7] = _pose_from_part(cfg, part[..., :6], pre_manipulation, index)
        out[..., index, 7:] = part[..., 6:]
    return out


def episode_observations(cfg: ObservationConfig, episode: dict, kinematics,
                         progress=None) -> dict[str, np.ndarray]:
    """Observations and action targets of a whole recorded episode (services.policy.dataset
    `Dataset.episode`) through the functions build_observation uses, the vectors batched:
    {"images" (T, n, H, W, 3), "boxes" (T, n, 4), "state" (T, d), "action" (T, d)}.
    progress: an optional callable, called with each frame's index."""
    length = len(episode["frame_index"])
    images = np.empty((length, *cfg.image_shape), dtype=np.uint8)
    boxes = np.empty((length, cfg.image_shape[0], 4), dtype=np.int64)
    for t in range(length):
        images[t], boxes[t] = observation_images(
            cfg, episode["observation.images.head_left"][t], episode["observation.camera_intrinsics"][t],
            episode["observation.camera_pose"][t], episode["observation.state"][t], kinematics)
        if progress is not None:
            progress(t)
    pre_manipulation = episode["pre_manipulation_pose"]
    return {"images": images, "boxes": boxes,
            "state": state_vector(cfg, episode["observation.state"], episode["observation.palm_pose"],
                                  pre_manipulation),
            "action": action_vector(cfg, episode["action"], pre_manipulation)}
