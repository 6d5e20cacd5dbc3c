"""Collision-free inverse kinematics, collecting a few distinct goal configurations.

Every branch at once: the RM65-B's closed-form IK (analytic_ik.py) gives up to eight solutions
of the flange pose (and joint 6's extra turns), each polished by the damped-least-squares IK
of shared.robot.kinematics on the requested frame (the palm by default); all are checked for
the joint limits (less `ik_limit_margin`) and for collisions in one batch, so a pose is
unreachable exactly when no branch is free. Should the closed form find
no converging branch (numerical trouble: it has not happened in tests), multi-seed damped
least squares follows as a fallback (seeds: the start configuration, the initial pose, random
configurations). Distinct solutions (apart by more
than 0.2 rad somewhere) are kept up to `wanted`, ranked by how far the arm has to travel (the
levers of robot_model: metres of motion, not radians).
When none is found, the reason says which way every attempt failed: no IK, joint limits, or
collisions (with the worst collision of the best attempt).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.planner.analytic_ik import arm_ik
from services.planner.collision import CollisionChecker
from services.planner.config import PlannerConfig
from shared.robot import description as d
from shared.robot.kinematics import IKOptions, RobotKinematics

DISTINCT = 0.2     # rad: two solutions closer than this everywhere are the same


@dataclass(frozen=True)
class GoalSolution:
    q: np.ndarray          # the moving arms' joints (checker order)
    clearance: float       # m, the worst clearance margin at the goal
    travel: float          # m, lever-weighted joint distance from the start


@dataclass
class IKReport:
    """What the attempts found: counts by outcome and the first message of each kind."""

    converged: int = 0
    outside_limits: int = 0
    in_collision: int = 0
    no_ik: int = 0
    messages: dict[str, str] = field(default_factory=dict)

    @property
    def code(self) -> str:
        """The reason for failing: "in_collision" when IK was found but every solution hit
        something, "limits" when solutions broke the joint limits, else "no_ik"."""
        if self.in_collision:
            return "in_collision"
        if self.outside_limits:
            return "limits"
        return "no_ik"

    def reason(self) -> str:
        parts = []
        if self.no_ik:
            parts.append(f"{self.no_ik} seeds found no IK ({self.messages.get('no_ik', '')})")
        if self.outside_limits:
            parts.append(f"{self.outside_limits} solutions were too close to a joint limit "
                         f"({self.messages.get('limits', '')})")
        if self.in_collision:
            parts.append(f"{self.in_collision} solutions were in collision ({self.messages.get('in_collision', '')})")
        return "; ".join(parts) or "no attempt"

    def to_json(self) -> dict:
        return {"code": self.code, "reason": self.reason(), "converged": self.converged,
                "outside_limits": self.outside_limits, "in_collision": self.in_collision, "no_ik": self.no_ik}


def _travel(q_a, q_b, sides, levers) -> float:
    delta = np.abs(np.asarray(q_a) - np.asarray(q_b))
    return float(sum(delta[6 * i:6 * i + 6] @ levers[s] for i, s in enumerate(sides)))


def _seeds(side: str, q_start_full: np.ndarray, count: int, rng: np.random.Generator, margin: float):
    """The start configuration, the initial pose, then `count` random arm configurations."""
    arm = d.arm_slice(side)
    yield q_start_full
    initial = q_start_full.copy()
    initial[arm] = d.INITIAL_ARM_POSE[side]
    yield initial
    lower = np.maximum(d.POSITION_LOWER[arm] + margin, -np.pi)
    upper = np.minimum(d.POSITION_UPPER[arm] - margin, np.pi)
    for _ in range(count):
        seed = q_start_full.copy()
        seed[arm] = rng.uniform(lower, upper)
        yield seed


def _as_matrix(target) -> np.ndarray:
    T = np.asarray(getattr(target, "matrix", target), dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("an IK target must be a finite 4x4 transform")
    return T


def analytic_seeds(kin: RobotKinematics, side: str, target, q_start_full, frame: str | None,
                   margin: float) -> list[np.ndarray]:
    """Canonical configurations from every closed-form branch for `frame` (default the palm)
    at `target`, joint 6 turned by ±2π too where its range allows, within the joint limits
    less `margin`, nearest the start first."""
    frame = frame or d.palm_frame(side)
    q_start_full = np.asarray(q_start_full, dtype=np.float64)
    poses = kin.frame_poses(q_start_full, (d.arm_link_name(side, 0), d.wrist_frame(side), frame))
    wrist_to_frame = np.linalg.solve(poses[d.wrist_frame(side)], poses[frame])
    T_flange = _as_matrix(target) @ np.linalg.inv(wrist_to_frame)
    T_base_flange = np.linalg.solve(poses[d.arm_link_name(side, 0)], T_flange)
    arm = d.arm_slice(side)
    lower, upper = d.POSITION_LOWER[arm] + margin, d.POSITION_UPPER[arm] - margin
    out = []
    for q in arm_ik(T_base_flange):
        for turn in (0.0, 2 * np.pi, -2 * np.pi):
            candidate = q.copy()
            candidate[5] += turn
            if np.all((candidate >= lower) & (candidate <= upper)):
                seed = q_start_full.copy()
                seed[arm] = candidate
                out.append(seed)
    start = q_start_full[arm]
    return sorted(out, key=lambda s: float(np.sum(np.abs(s[arm] - start))))


def solve_arm(kin: RobotKinematics, checker: CollisionChecker, side: str, target, q_start_full,
              config: PlannerConfig, rng: np.random.Generator, frame: str | None = None,
              wanted: int | None = None, report: IKReport | None = None) -> list[GoalSolution]:
    """Collision-free IK solutions for one arm (`checker` must move exactly that arm)."""
    if checker.sides != (side,):
        raise ValueError(f"the checker moves {checker.sides}, not ({side!r},)")
    wanted = config.ik_solutions if wanted is None else wanted
    report = IKReport() if report is None else report
    options = IKOptions(limit_margin=config.ik_limit_margin)
    arm = d.arm_slice(side)
    q_start_full = np.asarray(q_start_full, dtype=np.float64)
    found: list[GoalSolution] = []

    def consider(q, margin: float | None = None) -> bool:
        """Keep a converged solution if it is new, within the limits and collision-free
        (`margin`: its clearance margin when already checked); True when enough are kept."""
        if any(np.max(np.abs(q - s.q)) < DISTINCT for s in found):
            return False
        if not checker.within_limits(q)[0]:
            report.outside_limits += 1
            if "limits" not in report.messages:
                report.messages["limits"] = checker.explain(q)
            return False
        if margin is None:
            margin = float(checker.check(q[None]).margin[0])
        if margin < 0:
            report.in_collision += 1
            if "in_collision" not in report.messages:
                report.messages["in_collision"] = checker.explain(q)
            return False
        found.append(GoalSolution(q, float(min(margin, 1.0)),
                                  _travel(q, q_start_full[arm], (side,), checker.robot.levers)))
        return len(found) >= wanted

    # Every closed-form branch. The closed form is exact for the flange and the frame rides on
    # it, so a branch is polished (damped least squares) only if FK disagrees with the target
    # by more than the IK tolerance (a model the closed form does not match).
    seeds = analytic_seeds(kin, side, target, q_start_full, frame, config.ik_limit_margin)
    polish = IKOptions(limit_margin=config.ik_limit_margin, max_iterations=10)
    T_target = _as_matrix(target)
    candidates = []
    for seed in seeds:
        T = kin.frame_pose(seed, frame or d.palm_frame(side))
        if (np.linalg.norm(T[:3, 3] - T_target[:3, 3]) <= polish.position_tolerance
                and np.linalg.norm(T[:3, :3] - T_target[:3, :3]) <= polish.rotation_tolerance):
            report.converged += 1
            candidates.append(seed[arm])
            continue
        result = kin.solve_ik(side, target, seed, frame, polish)
        if result.success:
            report.converged += 1
            candidates.append(result.q[arm])
        else:
            report.no_ik += 1
            report.messages.setdefault("no_ik", result.reason)
    if not seeds:
        report.no_ik += 1
        report.messages.setdefault("no_ik", "the wrist centre is out of the arm's reach (closed form)")
    if candidates:
        # One batch for all branches: the valid ones, nearest the start first.
        Q = np.array(candidates)
        margins = checker.check(Q).margin
        ok = checker.within_limits(Q) & (margins >= 0)
        order = sorted(range(len(Q)), key=lambda k: (not ok[k], _travel(Q[k], q_start_full[arm], (side,),
                                                                         checker.robot.levers)))
        for k in order:
            if consider(Q[k], float(margins[k])):
                return sorted(found, key=lambda s: s.travel)
    if candidates:
        return sorted(found, key=lambda s: s.travel)     # every branch was judged
    # Fallback (the closed form found nothing that converges): multi-seed damped least squares.
    for seed in _seeds(side, q_start_full, config.ik_random_seeds, rng, config.ik_limit_margin):
        result = kin.solve_ik(side, target, seed, frame, options)
        if not result.success:
            report.no_ik += 1
            report.messages.setdefault("no_ik", result.reason)
            continue
        report.converged += 1
        if consider(result.q[arm]):
            break
    return sorted(found, key=lambda s: s.travel)
