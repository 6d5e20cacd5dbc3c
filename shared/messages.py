"""Data-plane message types (binary codec). Control-plane requests and replies are plain JSON.

Each message validates its own shapes in ``__post_init__`` so that a malformed message is
rejected where it is built or decoded, never deep inside a consumer.
"""

from __future__ import annotations

from dataclasses import field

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


@message("joint_state", version=1)
class JointState:
    """The sim's (or hardware's) measured joints in the canonical order (24 actuated joints).

    ``tick`` counts physics steps since the last reset; ``stamp`` is sim time in seconds.
    """

    stamp: float
    tick: int
    position: np.ndarray
    velocity: np.ndarray

    def __post_init__(self):
        _check_shape("position", self.position, (None,))
        _check_shape("velocity", self.velocity, self.position.shape)


@message("joint_targets", version=1)
class JointTargets:
    """Position targets for the canonical joints (robot service → driver), with ``steps`` to
    advance in lockstep (0 in realtime, where the sim runs by itself)."""

    stamp: float
    steps: int
    position: np.ndarray

    def __post_init__(self):
        _check_shape("position", self.position, (None,))
        _require(bool(np.all(np.isfinite(self.position))), "joint targets must be finite")
        _require(self.steps >= 0, f"steps must be >= 0, got {self.steps}")


@message("robot_state", version=1)
class RobotState:
    """What the robot service publishes: joints plus wrist and palm poses in ``world``.

    Poses are (2, 7) arrays, rows left and right, each position xyz + quaternion xyzw.
    ``mode`` is idle | executing | servo | holding | estop; ``servo_done`` is the id of the
    last servo sequence executed to its end (lockstep clients wait for it).
    """

    stamp: float
    tick: int
    mode: str
    servo_done: int
    position: np.ndarray
    velocity: np.ndarray
    wrist_poses: np.ndarray
    palm_poses: np.ndarray

    def __post_init__(self):
        _check_shape("position", self.position, (None,))
        _check_shape("velocity", self.velocity, self.position.shape)
        _check_shape("wrist_poses", self.wrist_poses, (2, 7))
        _check_shape("palm_poses", self.palm_poses, (2, 7))


@message("joint_trajectory", version=1)
class JointTrajectory:
    """A time-parameterised trajectory over the named joints (a subset of the canonical ones).

    ``time`` (N,) from 0, strictly increasing; ``position``/``velocity`` (N, len(joints)).
    ``info`` carries the planner's JSON summary (planning time, path length, checks).
    """

    trajectory_id: str
    joints: list
    info: dict
    time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray

    def __post_init__(self):
        n, k = len(self.time), len(self.joints)
        _check_shape("time", self.time, (None,))
        _check_shape("position", self.position, (n, k))
        _check_shape("velocity", self.velocity, (n, k))
        _require(n >= 1, "a trajectory needs at least one point")
        _require(bool(np.all(np.isfinite(self.position)) and np.all(np.isfinite(self.velocity))),
                 "trajectory values must be finite")
        _require(bool(np.all(np.diff(self.time) > 0)), "trajectory time must be strictly increasing")

    @property
    def duration(self) -> float:
        return float(self.time[-1] - self.time[0])


@message("servo_target", version=2)
class ServoTarget:
    """Cartesian targets streamed to the robot (policy or expert → robot): a sequence at ``dt``.

    ``poses`` (K, 2, 7): rows left/right, position xyz + quaternion xyzw in ``world``, of each
    hand's ``frame`` ("palm", the policy's frame, or "wrist", the flange); ``hands`` (K, 2, 6)
    finger actuator targets in radians (Inspire order). ``sides`` says which arms move (the
    other holds). In realtime the robot follows the sequence in time; in lockstep it executes
    all K steps and then reports ``servo_done = seq`` in its state. ``arm_seeds`` (K, 2, 6), or
    (0, 2, 6) for none: the arm configuration each pose came from, where the sender planned in
    joint space; the servo's IK starts there instead of at its last target, and so stays on
    that path's branch through the wrist singularity, where a small palm motion turns joints 4
    and 6 far and IK from the last target may drift to another split of them.
    """

    seq: int
    stamp: float
    dt: float
    frame: str
    sides: list
    poses: np.ndarray
    hands: np.ndarray
    arm_seeds: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 6)))

    def __post_init__(self):
        _check_shape("poses", self.poses, (None, 2, 7))
        _check_shape("hands", self.hands, (self.poses.shape[0], 2, 6))
        if len(self.arm_seeds):
            _check_shape("arm_seeds", self.arm_seeds, (self.poses.shape[0], 2, 6))
        else:
            _check_shape("arm_seeds", self.arm_seeds, (0, 2, 6))
        _require(self.poses.shape[0] >= 1, "a servo target needs at least one step")
        _require(self.dt > 0, f"dt must be > 0, got {self.dt}")
        _require(self.frame in ("palm", "wrist"), f"frame must be palm or wrist, got {self.frame!r}")
        _require(set(self.sides) <= {"left", "right"} and len(self.sides) > 0, f"bad sides {self.sides}")


@message("action_chunk", version=1)
class ActionChunk:
    """A chunk the policy predicted, as absolute targets: ``actions`` (k, 2, 13) per step and
    side, palm pose (xyz + quaternion xyzw, world) + six finger targets (rad)."""

    seq: int
    stamp: float
    method: str
    actions: np.ndarray

    def __post_init__(self):
        _check_shape("actions", self.actions, (None, 2, 13))
