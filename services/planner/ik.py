"""Collision-free inverse kinematics: multi-seed damped least squares (shared.robot.kinematics)
filtered by the collision checker, collecting a few distinct goal configurations.

Seeds, in order: the start configuration (the nearest solution is usually the best goal), the
initial pose, then random configurations inside the joint limits. A solution counts when it
converges, keeps `ik_limit_margin` from every joint limit and is collision-free; distinct
solutions (apart by more than 0.2 rad somewhere) are kept up to `ik_solutions`, ranked by how
far the arm has to travel (the levers of robot_model: metres of motion, not radians).
When none is found, the reason says which way every attempt failed: no IK, joint limits, or
collisions (with the worst collision of the best attempt).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
    for seed in _seeds(side, q_start_full, config.ik_random_seeds, rng, config.ik_limit_margin):
        result = kin.solve_ik(side, target, seed, frame, options)
        if not result.success:
            report.no_ik += 1
            report.messages.setdefault("no_ik", result.reason)
            continue
        report.converged += 1
        q = result.q[arm]
        if any(np.max(np.abs(q - s.q)) < DISTINCT for s in found):
            continue
        if not checker.within_limits(q)[0]:
            report.outside_limits += 1
            report.messages.setdefault("limits", checker.explain(q))
            continue
        check = checker.check(q[None])
        if not check.valid[0]:
            report.in_collision += 1
            report.messages.setdefault("in_collision", checker.explain(q))
            continue
        found.append(GoalSolution(q, float(min(check.margin[0], 1.0)),
                                  _travel(q, q_start_full[arm], (side,), checker.robot.levers)))
        if len(found) >= wanted:
            break
    return sorted(found, key=lambda s: s.travel)
