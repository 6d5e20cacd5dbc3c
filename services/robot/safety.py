"""The safety layer: every command is checked here before it reaches a driver.

Rejections raise :class:`SafetyError` with a message saying which joint or value broke which
limit; the robot service turns them into error replies and holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import OfaError
from shared.messages import JointTrajectory, ServoTarget
from shared.robot import description as d
from shared.workcell import TABLE

POSITION_TOLERANCE = 1e-3   # rad a trajectory may touch past a limit (planner round-off)
VELOCITY_TOLERANCE = 1.02   # a trajectory may exceed a velocity limit by 2 % (interpolation)


class SafetyError(OfaError):
    code = "unsafe_command"


@dataclass(frozen=True)
class Workspace:
    """Where the hands (palm or wrist frame) may be commanded to (world, m): in front of the
    robot, above the floor, and above the table top wherever the table is below."""

    x: tuple[float, float] = (-0.20, TABLE.x_max + 0.10)
    y: tuple[float, float] = (-0.90, 0.90)
    z: tuple[float, float] = (0.30, 1.90)
    table_clearance: float = 0.005  # the commanded frame stays this far above the table top

    def violation(self, position: np.ndarray) -> str | None:
        x, y, z = position
        for axis, value, (lo, hi) in (("x", x, self.x), ("y", y, self.y), ("z", z, self.z)):
            if not lo <= value <= hi:
                return f"{axis} = {value:.3f} m outside [{lo:.2f}, {hi:.2f}]"
        over_table = TABLE.x_min <= x <= TABLE.x_max and TABLE.y_min <= y <= TABLE.y_max
        if over_table and z < TABLE.top_z + self.table_clearance:
            return f"z = {z:.3f} m is below the table top + {self.table_clearance} m"
        return None


WORKSPACE = Workspace()


def check_finite(name: str, values) -> None:
    arr = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise SafetyError(f"{name} contains NaN or Inf", code="not_finite")


def check_trajectory(traj: JointTrajectory) -> np.ndarray:
    """Validate a trajectory; returns the canonical indices of its joints."""
    unknown = [j for j in traj.joints if j not in d.CANONICAL_JOINT_NAMES]
    if unknown:
        raise SafetyError(f"unknown joints {unknown}", code="unknown_joint", known=list(d.CANONICAL_JOINT_NAMES))
    if len(set(traj.joints)) != len(traj.joints):
        raise SafetyError("a joint appears twice in the trajectory", code="bad_trajectory")
    check_finite("trajectory", traj.position)
    check_finite("trajectory", traj.velocity)
    index = np.array([d.joint_index(j) for j in traj.joints])
    lower, upper = d.POSITION_LOWER[index], d.POSITION_UPPER[index]
    vmax = d.VELOCITY_LIMIT[index]
    below = traj.position < lower - POSITION_TOLERANCE
    above = traj.position > upper + POSITION_TOLERANCE
    if below.any() or above.any():
        i, j = np.argwhere(below | above)[0]
        raise SafetyError(f"{traj.joints[j]} = {traj.position[i, j]:.4f} rad at t = {traj.time[i]:.3f} s is outside "
                          f"[{lower[j]:.4f}, {upper[j]:.4f}]", code="position_limit", joint=traj.joints[j])
    fast = np.abs(traj.velocity) > vmax * VELOCITY_TOLERANCE
    if fast.any():
        i, j = np.argwhere(fast)[0]
        raise SafetyError(f"{traj.joints[j]} velocity {traj.velocity[i, j]:.3f} rad/s at t = {traj.time[i]:.3f} s "
                          f"exceeds {vmax[j]:.3f}", code="velocity_limit", joint=traj.joints[j])
    return index


def check_servo(msg: ServoTarget) -> None:
    check_finite("servo poses", msg.poses)
    check_finite("servo hand targets", msg.hands)
    check_finite("servo arm seeds", msg.arm_seeds)
    for side in msg.sides:
        row = d.SIDES.index(side)
        for k, pose in enumerate(msg.poses[:, row]):
            if abs(np.linalg.norm(pose[3:]) - 1.0) > 1e-3:
                raise SafetyError(f"{side} {msg.frame} quaternion {k} is not a unit quaternion", code="bad_quaternion")
            problem = WORKSPACE.violation(pose[:3])
            if problem:
                raise SafetyError(f"{side} {msg.frame} target {k} leaves the workspace: {problem}", code="workspace")


def clamp_step(q_target: np.ndarray, q_previous: np.ndarray, dt: float) -> np.ndarray:
    """Limit each joint's change per control period to its velocity limit, and to its range."""
    step = np.clip(q_target - q_previous, -d.VELOCITY_LIMIT * dt, d.VELOCITY_LIMIT * dt)
    return np.clip(q_previous + step, d.POSITION_LOWER, d.POSITION_UPPER)
