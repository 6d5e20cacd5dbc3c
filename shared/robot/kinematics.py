"""Kinematics of the platform on pinocchio: FK, Jacobians and damped-least-squares IK.

Every joint vector here is the canonical 24-vector of `description.CANONICAL_JOINT_NAMES`
(left arm, right arm, left hand, right hand actuators); the coupled hand joints follow their
actuators through the URDF's `<mimic>` tags. Poses are 4x4 transforms in `world` (= base_link).
Joints and frames are looked up by name, never by position in pinocchio's model.

A `RobotKinematics` owns one pinocchio Data: use one instance per thread (`robot_kinematics()`
returns the process-wide one for single-threaded callers).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from shared.robot import description as d
from shared.robot.urdf import URDF_PATH

_REFERENCE_FRAMES = {"world": pin.WORLD, "local": pin.LOCAL, "world_aligned": pin.LOCAL_WORLD_ALIGNED}


@dataclass(frozen=True)
class IKResult:
    success: bool
    q: np.ndarray             # canonical vector: the seed with the arm's six joints solved
    position_error: float     # m, frame origin to target
    rotation_error: float     # rad, geodesic
    iterations: int
    reason: str = ""          # why it failed; empty on success


@dataclass(frozen=True)
class IKOptions:
    position_tolerance: float = 1e-4      # m
    rotation_tolerance: float = 1e-3      # rad
    max_iterations: int = 60
    damping: float = 1e-6                 # λ², the least damping (it grows when a step fails)
    limit_margin: float = 0.0             # rad kept clear of every joint limit
    max_step: float = 0.5                 # rad per iteration, for a wide basin from far seeds


def _as_se3(target) -> pin.SE3:
    """A 4x4 transform, a pin.SE3 or anything with `.matrix` (shared.geometry.Pose)."""
    if isinstance(target, pin.SE3):
        return target
    matrix = np.asarray(getattr(target, "matrix", target), dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ValueError("an IK target must be a finite 4x4 transform")
    return pin.SE3(matrix[:3, :3], matrix[:3, 3])


class RobotKinematics:
    """The platform's kinematic model (loaded once from the generated URDF)."""

    def __init__(self, urdf_path: Path | str = URDF_PATH):
        self.urdf_path = Path(urdf_path)
        self.model = pin.buildModelFromUrdf(str(self.urdf_path), mimic=True)
        self.data = self.model.createData()
        if self.model.nq != d.CANONICAL_DOF:
            raise RuntimeError(f"{self.urdf_path} has nq={self.model.nq}, expected {d.CANONICAL_DOF}")
        self._q_index = np.array([self._joint(name).idx_q for name in d.CANONICAL_JOINT_NAMES])
        self._v_index = np.array([self._joint(name).idx_v for name in d.CANONICAL_JOINT_NAMES])
        if sorted(self._q_index) != list(range(d.CANONICAL_DOF)):
            raise RuntimeError("the canonical joints do not cover pinocchio's configuration")
        self._frame_ids: dict[str, int] = {}
        self._chains: dict[tuple[str, float], _ArmChain] = {}

    # --- lookups ---------------------------------------------------------------------------

    def _joint(self, name: str):
        joint_id = self.model.getJointId(name)
        if joint_id >= self.model.njoints:
            raise KeyError(f"no joint {name!r} in {self.urdf_path.name}")
        return self.model.joints[joint_id]

    def frame_id(self, frame: str) -> int:
        """Pinocchio's id of a link or frame of the URDF (cached)."""
        if frame not in self._frame_ids:
            if not self.model.existFrame(frame, pin.BODY):
                raise KeyError(f"no frame {frame!r} in {self.urdf_path.name}")
            self._frame_ids[frame] = self.model.getFrameId(frame, pin.BODY)
        return self._frame_ids[frame]

    # --- vectors ---------------------------------------------------------------------------

    def to_pinocchio(self, q) -> np.ndarray:
        """Canonical 24-vector → pinocchio's configuration q."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (d.CANONICAL_DOF,) or not np.all(np.isfinite(q)):
            raise ValueError(f"expected a finite canonical vector of {d.CANONICAL_DOF}, got shape {q.shape}")
        q_pin = np.empty(self.model.nq)
        q_pin[self._q_index] = q
        return q_pin

    def from_pinocchio(self, q_pin) -> np.ndarray:
        """Pinocchio's configuration q → canonical 24-vector."""
        return np.asarray(q_pin, dtype=np.float64)[self._q_index]

    @staticmethod
    def all_joint_positions(q) -> dict[str, float]:
        """Every URDF joint's value (arms, hand actuators and coupled hand joints) by name, for
        simulators and viewers that ignore `<mimic>`."""
        q = np.asarray(q, dtype=np.float64)
        positions = {name: float(v) for name, v in zip(d.CANONICAL_JOINT_NAMES, q)}
        for side in d.SIDES:
            hand = d.expand_hand(q[d.hand_slice(side)])
            positions.update(zip(d.all_hand_joint_names(side), hand.tolist()))
        return positions

    # --- forward kinematics ----------------------------------------------------------------

    def _update(self, q_pin: np.ndarray) -> None:
        pin.forwardKinematics(self.model, self.data, q_pin)
        pin.updateFramePlacements(self.model, self.data)

    def frame_poses(self, q, frames) -> dict[str, np.ndarray]:
        """World poses (4x4) of several frames at one configuration."""
        self._update(self.to_pinocchio(q))
        return {f: self.data.oMf[self.frame_id(f)].homogeneous.copy() for f in frames}

    def frame_pose(self, q, frame: str) -> np.ndarray:
        """World pose (4x4) of one frame, e.g. `right_palm`, `head_camera_left`."""
        return self.frame_poses(q, (frame,))[frame]

    def frame_jacobian(self, q, frame: str, reference: str = "world_aligned") -> np.ndarray:
        """6x24 Jacobian (linear; angular) of a frame, columns in canonical order. reference:
        "world_aligned" (frame origin, world axes), "local" (frame axes) or "world"."""
        q_pin = self.to_pinocchio(q)
        pin.computeJointJacobians(self.model, self.data, q_pin)
        pin.updateFramePlacements(self.model, self.data)
        axes = _REFERENCE_FRAMES[reference]
        return pin.getFrameJacobian(self.model, self.data, self.frame_id(frame), axes)[:, self._v_index]

    # --- inverse kinematics ----------------------------------------------------------------

    def solve_ik(self, side: str, target, q_seed, frame: str | None = None,
                 options: IKOptions = IKOptions()) -> IKResult:
        """Damped least squares (Levenberg–Marquardt) on one arm's six joints so that `frame`
        (default: that side's palm) reaches the 6-DoF `target`; the other joints stay as in
        `q_seed`. A step that does not reduce the error is retried with more damping, so the
        error never grows, and an unreachable target ends at the nearest pose found."""
        frame_id = self.frame_id(frame or d.palm_frame(side))
        target = _as_se3(target)
        chain = self._arm_chain(side, options.limit_margin)
        q_pin = self.to_pinocchio(q_seed)
        q_pin[chain.q_index] = np.clip(q_pin[chain.q_index], chain.lower, chain.upper)
        error, current_to_target = self._pose_error(q_pin, frame_id, target)
        damping = options.damping
        iteration = 0
        while (not _converged(error, options) and iteration < options.max_iterations
               and damping < _MAX_DAMPING):
            iteration += 1
            frame_jacobian = pin.computeFrameJacobian(self.model, self.data, q_pin, frame_id, pin.LOCAL)
            error_jacobian = pin.Jlog6(current_to_target.inverse()) @ frame_jacobian[:, chain.v_index]
            step = _dls_step(error_jacobian, error, damping, options.max_step)
            trial = q_pin.copy()
            trial[chain.q_index] = np.clip(trial[chain.q_index] + step, chain.lower, chain.upper)
            trial_error, trial_to_target = self._pose_error(trial, frame_id, target)
            if trial_error @ trial_error < error @ error:
                q_pin, error, current_to_target = trial, trial_error, trial_to_target
                damping = max(damping * 0.1, options.damping)
            else:
                damping *= 10.0
        return self._ik_result(q_pin, error, iteration, options, chain)

    def solve_ik_multi_seed(self, side: str, target, q_seed, frame: str | None = None,
                            options: IKOptions = IKOptions(), random_seeds: int = 16,
                            rng: np.random.Generator | int = 0) -> IKResult:
        """`solve_ik` from the given seed, then the initial pose, then random arm
        configurations; the first success wins (seeds are in order of preference). On failure,
        the attempt closest to the target, with the reason."""
        best = None
        for seed in self._seeds(side, q_seed, random_seeds, rng, options.limit_margin):
            result = self.solve_ik(side, target, seed, frame, options)
            if result.success:
                return result
            if best is None or _cost(result) < _cost(best):
                best = result
        return replace(best, reason=f"no seed of {random_seeds + 2} reached the target; "
                                    f"best attempt: {best.reason}")

    def _pose_error(self, q_pin, frame_id: int, target: pin.SE3):
        """The twist (frame axes) from the frame's pose to the target, and that relative pose."""
        pin.forwardKinematics(self.model, self.data, q_pin)
        current_to_target = pin.updateFramePlacement(self.model, self.data, frame_id).actInv(target)
        return pin.log6(current_to_target).vector, current_to_target

    def _arm_chain(self, side: str, margin: float) -> _ArmChain:
        if (side, margin) not in self._chains:
            joints = [self._joint(name) for name in d.arm_joint_names(side)]
            arm = d.arm_slice(side)
            self._chains[side, margin] = _ArmChain(
                np.array([j.idx_q for j in joints]), np.array([j.idx_v for j in joints]),
                d.POSITION_LOWER[arm] + margin, d.POSITION_UPPER[arm] - margin)
        return self._chains[side, margin]

    @staticmethod
    def _seeds(side, q_seed, random_seeds, rng, margin):
        rng = np.random.default_rng(rng)
        q_seed = np.asarray(q_seed, dtype=np.float64)
        arm = d.arm_slice(side)
        yield q_seed
        initial = q_seed.copy()
        initial[arm] = d.INITIAL_ARM_POSE[side]
        yield initial
        lower, upper = d.POSITION_LOWER[arm] + margin, d.POSITION_UPPER[arm] - margin
        for _ in range(random_seeds):
            seed = q_seed.copy()
            seed[arm] = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi))
            yield seed

    def _ik_result(self, q_pin, error, iterations, options, chain: _ArmChain) -> IKResult:
        position_error = float(np.linalg.norm(error[:3]))
        rotation_error = float(np.linalg.norm(error[3:]))
        q = self.from_pinocchio(q_pin)
        if _converged(error, options):
            return IKResult(True, q, position_error, rotation_error, iterations)
        arm = q_pin[chain.q_index]
        gaps = np.minimum(arm - chain.lower, chain.upper - arm)
        pinned = [str(i + 1) for i, gap in enumerate(gaps) if gap < 1e-6]
        reason = (f"position error {position_error * 1000:.1f} mm, rotation error "
                  f"{np.degrees(rotation_error):.1f} deg after {iterations} iterations")
        if pinned:
            reason += f", joints {', '.join(pinned)} at their limits"
        return IKResult(False, q, position_error, rotation_error, iterations, reason)


@dataclass(frozen=True)
class _ArmChain:
    q_index: np.ndarray   # the arm's entries of pinocchio's q and v
    v_index: np.ndarray
    lower: np.ndarray     # limits less the margin
    upper: np.ndarray


_MAX_DAMPING = 1e3        # past this, steps are too short to matter: a local minimum


def _converged(error: np.ndarray, options: IKOptions) -> bool:
    return (np.linalg.norm(error[:3]) <= options.position_tolerance
            and np.linalg.norm(error[3:]) <= options.rotation_tolerance)


def _dls_step(jacobian: np.ndarray, error: np.ndarray, damping: float, max_step: float) -> np.ndarray:
    """dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e, scaled down to at most max_step per joint."""
    step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping * np.eye(6), error)
    largest = np.abs(step).max()
    return step if largest <= max_step else step * (max_step / largest)


def _cost(result: IKResult) -> float:
    return result.position_error + 0.1 * result.rotation_error


@functools.cache
def robot_kinematics() -> RobotKinematics:
    """The process-wide kinematics of the committed URDF (loaded on first use)."""
    return RobotKinematics()
