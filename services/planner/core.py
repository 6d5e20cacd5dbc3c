"""The planner core (no Zenoh): pre-manipulation candidates, goals, collision-free time-optimal
motion. `node.py` wires it to the bus; tests and the benchmark use it directly.

    planner = Planner()
    planner.update_obstacles(Frame.from_message(camera_frame), q_at_frame)
    result = planner.plan(ObjectGoal(T_object, "cylinder", name="cup"), q_start)
    result.trajectory_message()          # shared.messages.JointTrajectory, summary in .info

A plan, step by step (docs/planner.md has the figures):

1. **Goal.** An object goal becomes pre-manipulation poses (shared/pre_manipulation.py, Eq. 1)
   for the task's hand(s); candidates in the data's order of preference, and for each the
   symmetric variants the geometric reach score puts first. Each pose gets collision-free IK
   (ik.py); the first variant with a solution that has `good_clearance` is taken, else the
   variant with the most clearance. Palm or wrist pose goals skip the candidates; joint goals skip IK.
2. **Path.** The cheapest that works, checked edge by edge: the straight joint-space motion to
   a goal solution; via an approach waypoint (back and above the goal) and/or a lift waypoint
   (above the start); a Cartesian arc of the palm to the approach waypoint (IK waypoints);
   and for each of a few valid variants of the candidate in turn. Only then OMPL's
   RRTConnect (motion.py) to the approach waypoints, then shortcutting.
3. **Trajectory.** Spline smoothing and toppra time parameterisation, then every sample and the
   motion between samples checked against the limits and the collision world (timing.py).
   Two-arm goals (the tray) plan in the 12-D space of both arms: one path, one timing, so both
   hands arrive at the same instant.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from services.planner.camera import CameraObstacles, Frame, environment_for, obstacles_from_frame
from services.planner.collision import CollisionChecker, Environment, limit_blas_threads
from services.planner.config import PlannerConfig
from services.planner.ik import GoalSolution, IKReport, solve_arm
from services.planner.motion import path_length, rrt_connect, seed_ompl, shortcut
from services.planner.robot_model import PlannerRobot
from services.planner.timing import Trajectory, parameterize
from shared import pre_manipulation as pm
from shared.errors import OfaError
from shared.geometry import pose_from_transform
from shared.messages import JointTrajectory
from shared.objects.catalog import load_catalog
from shared.robot import description as d
from shared.robot.kinematics import IKOptions, RobotKinematics

MAX_VARIANTS_TRIED = 18        # a candidate's variants tried with IK at most (until variants_per_candidate are valid)
OBJECT_POINT_SPACING = 0.005   # m between the target model's surface points
CARTESIAN_STEP = 0.06          # m of palm motion between the waypoints of a Cartesian path
CARTESIAN_BUMPS = (0.06, 0.15)  # m the Cartesian path rises at its middle (tried in turn)


def _slerp(R0: np.ndarray, R1: np.ndarray, t: float) -> np.ndarray:
    """Rotation a fraction t of the way from R0 to R1 (geodesic)."""
    from shared.geometry import axis_angle_to_matrix, matrix_to_axis_angle

    return R0 @ axis_angle_to_matrix(t * matrix_to_axis_angle(R0.T @ R1))


class PlanningError(OfaError):
    """A goal the planner cannot serve. Codes: unreachable (details: reason = no_ik |
    in_collision | limits | out_of_reach, per candidate), start_invalid, no_path, no_camera,
    bad_request."""

    code = "planning_failed"


# --- goals ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectGoal:
    """Reach the pre-manipulation pose of an object (Eq. 1)."""

    T_object: np.ndarray
    category: str
    name: str | None = None            # catalog object: its symmetry and model (for the world)
    hands: tuple[str, ...] | None = None
    candidate: str | None = None       # restrict to one named candidate


@dataclass(frozen=True)
class PoseGoal:
    """Reach explicit palm (or wrist) poses, one per moving arm; with the target object (its
    catalog name and pose), its model replaces its voxels in the world, as for an ObjectGoal."""

    poses: dict                        # side → 4x4
    frame: str = "palm"                # "palm" | "wrist"
    name: str | None = None
    T_object: np.ndarray | None = None


@dataclass(frozen=True)
class JointGoal:
    """Reach explicit joint positions of the moving arms; with the target object (as for a
    PoseGoal), its model replaces its voxels in the world."""

    joints: dict                       # side → (6,)
    name: str | None = None
    T_object: np.ndarray | None = None


def _limit_room(q: np.ndarray, sides) -> float:
    """The least distance (rad) of the sides' arm joints to their limits, or of joint 5 to 0,
    the RM65-B's wrist singularity (joints 4 and 6 aligned): near it a small palm motion (the
    approach, the lift) needs joints 4 and 6 to swing far and fast, and the arm lags behind
    its targets."""
    room = min(np.min(np.minimum(q[d.arm_slice(s)] - d.POSITION_LOWER[d.arm_slice(s)],
                                 d.POSITION_UPPER[d.arm_slice(s)] - q[d.arm_slice(s)])) for s in sides)
    wrist = min(abs(q[d.arm_slice(s)][4]) for s in sides)
    return float(min(room, wrist))


@dataclass
class RankedCandidate:
    """One pre-manipulation candidate as the planner judged it."""

    pose: pm.PreManipulation
    reachable: bool
    reason: str = ""                   # why not, when not
    code: str = ""                     # no_ik | in_collision | limits | out_of_reach
    clearance: float = float("nan")    # m at the best goal solution
    solutions: list[GoalSolution] = field(default_factory=list)
    variants_tried: int = 0
    alternatives: list["RankedCandidate"] = field(default_factory=list)   # further valid variants
    margin: float = float("nan")       # rad: the least joint-limit / wrist-singularity room over T_m, grasp, lift

    def to_json(self) -> dict:
        out = self.pose.to_json()
        out.update(reachable=self.reachable, variants_tried=self.variants_tried)
        if self.reachable:
            out.update(clearance=round(self.clearance, 4),
                       travel=round(self.solutions[0].travel, 4) if self.solutions else None)
        else:
            out.update(reason=self.reason, code=self.code)
        return out


@dataclass
class _Alternative:
    """One way to reach the goal: its goal solutions, the poses they reach (None for joint
    goals) in which frame, the candidate they come from, and approach (waypoint, goal) pairs."""

    sides: tuple[str, ...]
    solutions: list[GoalSolution]
    poses: dict | None
    frame: str
    candidate: "RankedCandidate | None"
    pairs: list = field(default_factory=list)


class _Alternatives:
    """The known alternatives, and a way to find more (once) when the known ones fail."""

    def __init__(self, known: list[_Alternative], more=None):
        self.known, self._more = known, more

    def each(self):
        yield from list(self.known)
        if self._more is not None:
            extra, self._more = self._more(), None
            self.known += extra
            yield from extra


@dataclass
class PlanResult:
    trajectory: Trajectory
    sides: tuple[str, ...]
    path: list[np.ndarray]
    summary: dict
    start: np.ndarray                               # the canonical start configuration
    env: Environment                                # the collision world it was planned in
    candidate: RankedCandidate | None = None
    palm_path: dict = field(default_factory=dict)   # side → (N, 3) palm positions along the trajectory

    @property
    def joints(self) -> list[str]:
        return [n for s in self.sides for n in d.arm_joint_names(s)]

    def trajectory_message(self) -> JointTrajectory:
        t = self.trajectory
        return JointTrajectory(trajectory_id=self.summary["trajectory_id"], joints=self.joints, info=self.summary,
                               time=t.time, position=t.position, velocity=t.velocity)


def _pose_json(T) -> dict:
    p, q = pose_from_transform(T)
    return {"position": [round(float(v), 6) for v in p], "quaternion_xyzw": [round(float(v), 6) for v in q]}


# --- the planner --------------------------------------------------------------------------------


class Planner:
    """Holds the robot model, the latest camera obstacles and the caches. Planning calls are
    serialised by a lock (one pinocchio Data); updating the obstacles is safe from another
    thread."""

    def __init__(self, config: PlannerConfig | None = None, robot: PlannerRobot | None = None):
        self.config = config or PlannerConfig()
        limit_blas_threads(1)
        self.robot = robot or PlannerRobot(self.config.cover_tolerance)
        self.kin = RobotKinematics()
        self.catalog = load_catalog()
        self.obstacles: CameraObstacles | None = None
        self._lock = threading.RLock()
        self._obstacles_lock = threading.Lock()
        self._rng = np.random.default_rng(self.config.seed)
        self._object_points: dict[str, np.ndarray] = {}
        self._checkers: dict[tuple, CollisionChecker] = {}
        self._env_key = None
        self._env: Environment | None = None
        seed_ompl(self.config.seed)

    def warm_up(self) -> None:
        """Build what the first plan would otherwise build (the fixed boxes' field, the sphere
        models, every catalog object's model points, toppra's constraints), ~1-2 s."""
        with self._lock:
            self._warm_up()

    def _warm_up(self) -> None:
        q = d.initial_configuration()
        env = Environment()
        for sides in (("right",), ("left",), ("left", "right")):
            CollisionChecker(self.robot, env, sides, q, self.config).check(q[np.concatenate(
                [np.r_[d.arm_slice(s)] for s in sides])][None])
        for obj in self.catalog:
            if obj.role != "fixture":
                self.object_points(obj.name, np.eye(4))
        checker = CollisionChecker(self.robot, env, ("right",), q, self.config)
        a = q[d.arm_slice("right")]
        parameterize([a, a + 0.05], checker, d.VELOCITY_LIMIT[6:12], d.ACCELERATION_LIMIT[6:12],
                     self.config.sample_dt, self.config.toppra_gridpoints)

    # --- world --------------------------------------------------------------------------------

    def update_obstacles(self, frame: Frame, q_robot) -> CameraObstacles:
        """Take the obstacles of a new camera frame (q_robot: the joints when it was taken)."""
        obstacles = obstacles_from_frame(frame, q_robot, self.robot, self.config)
        with self._obstacles_lock:
            self.obstacles = obstacles
        return obstacles

    def set_obstacles(self, obstacles: CameraObstacles | None) -> None:
        with self._obstacles_lock:
            self.obstacles = obstacles

    def object_points(self, name: str, T_object) -> np.ndarray:
        """World points on a catalog object's surface, `OBJECT_POINT_SPACING` apart."""
        obj = self.catalog.get(name)
        if obj.name not in self._object_points:
            mesh = obj.mesh
            tri = mesh.vertices[mesh.faces]
            area = float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
            count = int(np.clip(area / OBJECT_POINT_SPACING**2, 500, 20000))
            self._object_points[obj.name] = obj.sample_points(count, seed=0)
        local = self._object_points[obj.name]
        T = np.asarray(T_object, dtype=np.float64)
        return local @ T[:3, :3].T + T[:3, 3]

    def environment(self, target_name: str | None = None, T_object=None) -> Environment:
        """The collision environment for a target (cached per obstacles frame and target pose)."""
        with self._lock:
            return self._environment(target_name, T_object)

    def _environment(self, target_name, T_object) -> Environment:
        with self._obstacles_lock:
            obstacles = self.obstacles
        if self.config.require_camera and obstacles is None:
            raise PlanningError("no camera frame has arrived yet: the planner does not know the obstacles",
                                code="no_camera")
        pose_key = None if T_object is None else tuple(np.round(np.asarray(T_object), 5).ravel())
        key = (id(obstacles), target_name, pose_key)
        if key != self._env_key:
            points = None if target_name is None or T_object is None else self.object_points(target_name, T_object)
            self._env = environment_for(obstacles, self.config, target_name, points)
            self._env_key = key
            self._checkers.clear()
        return self._env

    def checker(self, env: Environment, sides, q_full, other_arm: bool = True) -> CollisionChecker:
        """A collision checker (cached per environment, moving arms and the rest of the robot)."""
        sides = tuple(s for s in d.SIDES if s in set(sides))
        rest = np.asarray(q_full, dtype=np.float64).copy()
        for s in sides:
            rest[d.arm_slice(s)] = 0.0
        key = (id(env), sides, other_arm, tuple(np.round(rest, 4)))
        if key not in self._checkers:
            if len(self._checkers) > 32:
                self._checkers.clear()
            self._checkers[key] = CollisionChecker(self.robot, env, sides, q_full, self.config, other_arm)
        return self._checkers[key]

    # --- candidates -------------------------------------------------------------------------------

    def _object_hands(self, goal: ObjectGoal) -> tuple[str, ...]:
        if goal.hands:
            return tuple(goal.hands)
        return pm.candidate_specs(goal.category, None)[0].sides

    def rank_candidates(self, goal: ObjectGoal, q_start, env: Environment | None = None,
                        first_only: bool = False) -> list[RankedCandidate]:
        """Every candidate of the object's category for its hands, judged by collision-free IK:
        reachable ones first, in the data's order of preference, except that in a category
        with a comfortable margin (`shared.pre_manipulation.comfortable_margin`) one whose grasp
        and lift pass nearer a joint limit or the wrist singularity comes after those that do
        not (there the arm lags its targets and the palm leaves its path: the sanitizer's side
        grasp at margins 0.0 and 0.015 knocked the bottle over). first_only: stop at the first
        comfortable reachable one."""
        with self._lock:
            return self._rank_candidates(goal, q_start, env, first_only)

    def _rank_candidates(self, goal: ObjectGoal, q_start, env, first_only, keep: int = 1) -> list[RankedCandidate]:
        q_start = self._checked_start(q_start)
        env = self.environment(goal.name, goal.T_object) if env is None else env
        symmetry = self.catalog.get(goal.name).symmetry if goal.name else None
        hands = self._object_hands(goal)
        specs = pm.candidate_specs(goal.category, hands)
        if goal.candidate is not None:
            specs = [s for s in specs if s.name == goal.candidate]
            if not specs:
                raise PlanningError(f"category {goal.category!r} has no candidate {goal.candidate!r} for "
                                    f"{'+'.join(hands)}", code="bad_request")
        comfortable = pm.comfortable_margin(goal.category)
        ranked = []
        for spec in specs:
            ranked.append(self._judge(spec, goal.T_object, symmetry, q_start, env, keep))
            if first_only and ranked[-1].reachable and ranked[-1].margin >= comfortable:
                break
        return sorted(ranked, key=lambda c: (not c.reachable, not c.margin >= comfortable))

    def _judge(self, spec: pm.CandidateSpec, T_object, symmetry, q_start, env, keep: int = 1) -> RankedCandidate:
        """The candidate's best variants by reach score through collision-free IK at T_m and IK
        of the manipulation that follows (grasp, lift): of the valid ones, the one that leaves the
        arm the most room to its joint limits and to the wrist singularity over T_m, the grasp and
        the lift (then the most
        clearance), plus up to keep - 1 further valid variants as alternatives (for the path
        search). The demonstrator takes the same choice, so demonstrations and runs agree."""
        variants = pm.pre_manipulation_variants(T_object, spec, symmetry)
        within = [v for v in variants if v.reachable]
        if not within:
            return RankedCandidate(variants[0], False, "out of the arm's reach: the wrist centre would be outside "
                                   "the RM65-B's shell around the shoulder for every variant", "out_of_reach")
        valid, failures, tried = [], [], 0
        for variant in within:
            if len(valid) >= self.config.variants_per_candidate or tried >= MAX_VARIANTS_TRIED:
                break
            if spec.turns.fallback and variant.turn != 0.0 and valid:
                break  # a straight variant is valid (they come first): the turned ones are not needed
            tried += 1
            solutions, report = self._solve_poses(variant.poses, q_start, env, "palm", wanted=1)
            if not solutions:
                failures.append(report)
                continue
            margin = self._manipulation_margin(variant, self._full(q_start, variant.sides, solutions[0].q))
            if margin is None:
                # the nearest solution may sit at the wrist singularity; another IK branch may not
                more, _ = self._solve_poses(variant.poses, q_start, env, "palm")
                for solution in more:
                    margin = self._manipulation_margin(variant, self._full(q_start, variant.sides, solution.q))
                    if margin is not None:
                        solutions = [solution] + [s for s in more if s is not solution]
                        break
            if margin is None and self._manipulation_endpoints_reached(variant, self._full(q_start, variant.sides,
                                                                                          solutions[0].q)):
                margin = 0.0  # reachable only through the wrist singularity: valid, ranked last
            if margin is None:
                failures.append(IKReport(no_ik=1, messages={"no_ik": "the grasp or the lift after it is out of reach"}))
                continue
            valid.append(RankedCandidate(variant, True, clearance=solutions[0].clearance, solutions=solutions,
                                         margin=margin))
        if valid:
            good = [c for c in valid if c.clearance >= self.config.good_clearance] or valid
            best = max(good, key=lambda c: (round(c.margin, 3), c.clearance))
            best.variants_tried = tried
            best.alternatives = [c for c in valid if c is not best][:keep - 1]
            return best
        code = _dominant(failures)
        return RankedCandidate(within[0], False, f"none of {tried} variants is reachable: "
                               + failures[0].reason(), code, variants_tried=tried)

    def _manipulation_margin(self, variant: pm.PreManipulation, q_at_goal: np.ndarray) -> float | None:
        """From T_m, the policy grasps and lifts: the palm's straight path T_m → grasp → lifted
        grasp must be followed by IK from the T_m solution in centimetre steps, within the
        limits and without a joint jumping (contact with the object is the point, so no
        collision check). Returns the least joint-limit (and wrist-singularity) room (rad) over
        T_m, the grasp and the lift, or None when the manipulation is out of reach."""
        q = np.array(q_at_goal, dtype=np.float64)
        margin = _limit_room(q, variant.sides)
        for side in variant.sides:
            arm = d.arm_slice(side)
            waypoints = [variant.poses[side], *pm.manipulation_poses(variant.grasps[side], variant.category)]
            for a, b in zip(waypoints[:-1], waypoints[1:]):
                steps = max(1, int(np.ceil(np.linalg.norm(b[:3, 3] - a[:3, 3]) / pm.MANIPULATION_STEP)))
                for u in np.arange(1, steps + 1) / steps:
                    target = b.copy()
                    target[:3, 3] = a[:3, 3] + u * (b[:3, 3] - a[:3, 3])
                    result = self.kin.solve_ik(side, target, q, d.palm_frame(side))
                    if not result.success or np.max(np.abs(result.q[arm] - q[arm])) > pm.MANIPULATION_JOINT_STEP:
                        return None
                    q = result.q
                    margin = min(margin, _limit_room(q, (side,)))
        return margin

    def _manipulation_endpoints_reached(self, variant: pm.PreManipulation, q_at_goal: np.ndarray) -> bool:
        """Whether IK reaches the grasp and the lifted grasp from the T_m solution at all (the
        path between may swing the wrist through its singularity, as for the tray's end grasp)."""
        q = np.array(q_at_goal, dtype=np.float64)
        for side in variant.sides:
            for target in pm.manipulation_poses(variant.grasps[side], variant.category):
                result = self.kin.solve_ik(side, target, q, d.palm_frame(side))
                if not result.success:
                    return False
                q = result.q
        return True

    def _solve_poses(self, poses: dict, q_start, env, frame: str, wanted: int | None = None
                     ) -> tuple[list[GoalSolution], IKReport]:
        """Collision-free goal configurations (moving arms, d.SIDES order) for palm/wrist poses:
        `wanted` per arm (default ik_solutions); two arms are then checked together, and when
        no pair of single-arm solutions fits, more are sought."""
        sides = tuple(s for s in d.SIDES if s in poses)
        wanted = self.config.ik_solutions if wanted is None else wanted
        report = IKReport()
        ik_frame = {"palm": d.palm_frame, "wrist": d.wrist_frame}[frame]
        per_side = {}
        for side in sides:
            checker = self.checker(env, (side,), q_start, other_arm=len(sides) == 1)
            per_side[side] = solve_arm(self.kin, checker, side, poses[side], q_start, self.config, self._rng,
                                       ik_frame(side), wanted=wanted, report=report)
            if not per_side[side]:
                return [], report
        if len(sides) == 1:
            return per_side[sides[0]], report
        both = self.checker(env, sides, q_start)
        combined = []
        for a in per_side[sides[0]]:
            for b in per_side[sides[1]]:
                q = np.concatenate([a.q, b.q])
                result = both.check(q[None])
                if result.valid[0]:
                    combined.append(GoalSolution(q, float(min(result.margin[0], a.clearance, b.clearance)),
                                                 a.travel + b.travel))
                else:
                    report.in_collision += 1
                    report.messages.setdefault("in_collision", both.explain(q))
        if not combined and wanted < self.config.ik_solutions:
            more, report_more = self._solve_poses(poses, q_start, env, frame, self.config.ik_solutions)
            return more, report_more
        return sorted(combined, key=lambda s: s.travel), report

    # --- planning ---------------------------------------------------------------------------------

    def _goal_alternatives(self, goal, q_start, env) -> list["_Alternative"]:
        """The goal as a list of alternatives, best first: for an object, the first reachable
        candidate's valid variants (up to `path_variants`); for poses or joints, one."""
        if isinstance(goal, ObjectGoal):
            ranked = self._rank_candidates(goal, q_start, env, True)
            reachable = [c for c in ranked if c.reachable]
            if not reachable:
                raise _unreachable(ranked)
            best = reachable[0]
            spec = next(sp for sp in pm.candidate_specs(goal.category, best.pose.sides) if sp.name == best.pose.name)
            symmetry = self.catalog.get(goal.name).symmetry if goal.name else None

            def more():
                """Further valid variants of the same candidate, when the first has no cheap path."""
                again = self._judge(spec, goal.T_object, symmetry, q_start, env, keep=self.config.path_variants)
                others = [c for c in [again, *again.alternatives]
                          if c.reachable and not (c.pose.variant == best.pose.variant and c.pose.turn == best.pose.turn)]
                return [_Alternative(best.pose.sides, list(c.solutions), c.pose.poses, "palm", c) for c in others]

            return _Alternatives([_Alternative(best.pose.sides, list(best.solutions), best.pose.poses, "palm", best)],
                                 more)
        if isinstance(goal, PoseGoal):
            sides = tuple(s for s in d.SIDES if s in goal.poses)
            solutions, report = self._solve_poses(goal.poses, q_start, env, goal.frame, wanted=1)
            if not solutions:
                raise PlanningError(f"the {goal.frame} pose is unreachable: {report.reason()}", code="unreachable",
                                    reason=report.code, ik=report.to_json())
            return _Alternatives([_Alternative(sides, solutions, goal.poses, goal.frame, None)])
        if isinstance(goal, JointGoal):
            sides = tuple(s for s in d.SIDES if s in goal.joints)
            q = np.concatenate([np.asarray(goal.joints[s], dtype=np.float64) for s in sides])
            checker = self.checker(env, sides, q_start)
            problem = checker.explain(q)
            if problem:
                raise PlanningError(f"the joint goal is invalid: {problem}", code="unreachable",
                                    reason="limits" if problem.startswith("joint limits") else "in_collision")
            return _Alternatives([_Alternative(sides, [GoalSolution(q, float(min(checker.check(q[None]).margin[0], 1.0)),
                                                                   0.0)], None, "joints", None)])
        raise PlanningError(f"unknown goal type {type(goal).__name__}", code="bad_request")

    def _find_path(self, checker, start, alternatives, q_start, env):
        """The cheapest path that works: a straight motion to a goal solution, more solutions
        (every IK branch), the approach/lift waypoints, for each alternative in turn; then
        RRTConnect to the approach waypoints of all alternatives (their last edge is known
        free) or, without any, to the goal solutions themselves."""
        for alt in alternatives.each():
            for solution in alt.solutions:
                if checker.motion_valid(start, solution.q):
                    return [start, solution.q], {"planner": "direct"}, alt
            if alt.poses is not None and len(alt.solutions) < self.config.ik_solutions:
                more, _ = self._solve_poses(alt.poses, q_start, env, alt.frame)
                for solution in more:
                    if all(np.max(np.abs(solution.q - k.q)) > 0.2 for k in alt.solutions):
                        alt.solutions.append(solution)
                        if checker.motion_valid(start, solution.q):
                            return [start, solution.q], {"planner": "direct"}, alt
            if alt.poses is not None and alt.frame == "palm":
                path, alt.pairs = self._approach_path(checker, start, alt.solutions, alt.poses, q_start)
                if path is not None:
                    return path, {"planner": "approach"}, alt
                path = self._cartesian_path(checker, start, alt.poses, q_start)
                if path is not None:
                    return path, {"planner": "cartesian"}, alt
        goals, owners = [], []
        for alt in alternatives.known:
            for pre, q_goal in alt.pairs:
                goals.append(pre)
                owners.append((alt, q_goal))
        via = bool(goals)
        if not via:
            for alt in alternatives.known:
                for solution in alt.solutions:
                    goals.append(solution.q)
                    owners.append((alt, None))
        info = {}
        for attempt in range(self.config.rrt_attempts):
            path, info = rrt_connect(checker, start, goals, self.config.rrt_time_limit_s, self.config.rrt_range)
            info["attempts"] = attempt + 1
            if path is not None:
                break
        else:
            if len(checker.sides) == 2:
                found = self._one_arm_after_the_other(checker, start, goals, owners, via, q_start, env)
                if found is not None:
                    return found
            raise PlanningError(f"no collision-free path found in {self.config.rrt_attempts} RRTConnect "
                                f"attempts of {self.config.rrt_time_limit_s} s (last: {info.get('status')}, "
                                f"{info.get('edges_checked')} edges checked)", code="no_path", planner=info)
        reached = int(np.argmin([np.linalg.norm(path[-1] - g) for g in goals]))
        alt, q_goal = owners[reached]
        if via:
            path = path[:-1] + [goals[reached], q_goal]
            info["via_approach"] = True
        return path, info, alt

    def _one_arm_after_the_other(self, checker, start, goals, owners, via, q_start, env):
        """Two arms that RRTConnect could not move together in 12-D: each arm in its own 6-D
        space to its approach waypoint (the first with the other standing at its start, the
        second with the first at its waypoint), then both together along the final, straight
        approach: the transit is one after the other, the arrival at T_m is synchronised."""
        for reached, goal in enumerate(goals):
            path = [start]
            q = np.array(q_start, dtype=np.float64)
            for i, side in enumerate(checker.sides):
                one = self.checker(env, (side,), q)
                part, _ = rrt_connect(one, q[d.arm_slice(side)], [goal[6 * i:6 * i + 6]],
                                      self.config.rrt_time_limit_s, self.config.rrt_range)
                if part is None:
                    break
                for row in part[1:]:
                    both = path[-1].copy()
                    both[6 * i:6 * i + 6] = row
                    path.append(both)
                q[d.arm_slice(side)] = part[-1]
            else:
                alt, q_goal = owners[reached]
                if via and not checker.motion_valid(path[-1], q_goal):
                    continue
                info = {"planner": "RRTConnect", "one_arm_after_the_other": True}
                if via:
                    path.append(q_goal)
                    info["via_approach"] = True
                return path, info, alt
        return None

    def _checked_start(self, q_start) -> np.ndarray:
        q = np.asarray(q_start, dtype=np.float64)
        if q.shape != (d.CANONICAL_DOF,) or not np.all(np.isfinite(q)):
            raise PlanningError(f"the start must be {d.CANONICAL_DOF} finite joint values (canonical order)",
                                code="bad_request")
        return q

    def plan(self, goal, q_start) -> PlanResult:
        """A checked, time-parameterised trajectory from q_start (canonical 24-vector) to the
        goal. Raises PlanningError with the reason when there is none."""
        with self._lock:
            return self._plan(goal, q_start)

    def _plan(self, goal, q_start) -> PlanResult:
        started = time.perf_counter()
        timings: dict[str, float] = {}
        q_start = self._checked_start(q_start)
        target_name, T_object = ((goal.name, goal.T_object) if isinstance(goal, (ObjectGoal, PoseGoal, JointGoal))
                                 and goal.name is not None and goal.T_object is not None else (None, None))
        env = self.environment(target_name, T_object)
        t0 = time.perf_counter()
        alternatives = self._goal_alternatives(goal, q_start, env)
        sides = alternatives.known[0].sides
        timings["goal_ms"] = (time.perf_counter() - t0) * 1e3
        checker = self.checker(env, sides, q_start)
        start = q_start[checker.arm_index]
        problem = checker.explain(start)
        if problem:
            raise PlanningError(f"the start configuration is invalid: {problem}", code="start_invalid")
        t0 = time.perf_counter()
        path, planner_info, chosen = self._find_path(checker, start, alternatives, q_start, env)
        candidate = chosen.candidate
        timings["path_ms"] = (time.perf_counter() - t0) * 1e3
        raw_length = path_length(path)
        t0 = time.perf_counter()
        if planner_info["planner"] == "RRTConnect":
            rounds = self.config.shortcut_rounds + 2 * len(path)       # longer paths get more
            if planner_info.get("via_approach"):
                path = shortcut(path[:-1], checker, rounds, self._rng) + [path[-1]]
            else:
                path = shortcut(path, checker, rounds, self._rng)
        timings["shortcut_ms"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        vlim = d.VELOCITY_LIMIT[checker.arm_index] * self.config.velocity_scale
        alim = d.ACCELERATION_LIMIT[checker.arm_index] * self.config.acceleration_scale
        trajectory = parameterize(path, checker, vlim, alim, self.config.sample_dt, self.config.toppra_gridpoints)
        timings["timing_ms"] = (time.perf_counter() - t0) * 1e3
        timings["total_ms"] = (time.perf_counter() - started) * 1e3
        goal_q = path[-1]
        palm_path = self._palm_path(sides, trajectory.position, q_start)
        summary = {
            "trajectory_id": uuid.uuid4().hex[:12],
            "sides": list(sides),
            "goal": type(goal).__name__,
            "planner": planner_info.get("planner"),
            "waypoints": len(path),
            "path_length_rad": round(path_length(path), 4),
            "raw_path_length_rad": round(raw_length, 4),
            "palm_path_length_m": {s: round(float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))), 4)
                                   for s, p in palm_path.items()},
            "duration_s": round(trajectory.duration, 4),
            "samples": len(trajectory.time),
            "timing": trajectory.method,
            "planning_ms": {k: round(v, 2) for k, v in timings.items()},
            "checks": {"collision_free": True, "resolution_m": self.config.resolution,
                       "checked": "segment" if len(path) == 2 else "samples",
                       "goal_clearance_m": round(float(min(checker.check(goal_q[None]).margin[0], 1.0)), 4),
                       "within_limits": True, "max_velocity_ratio": round(trajectory.max_velocity_ratio, 4),
                       "max_acceleration_ratio": round(trajectory.max_acceleration_ratio, 4)},
            "world": {"voxels": int(len(env.voxels)), "target": env.object_name, **{
                k: env.info[k] for k in ("frame_seq", "frame_stamp") if k in env.info}},
            "goal_joints": [round(float(v), 6) for v in goal_q],
        }
        if candidate is not None:
            summary["pre_manipulation"] = candidate.to_json()
        palm_goal = self.kin.frame_poses(self._full(q_start, sides, goal_q), [d.palm_frame(s) for s in sides])
        summary["palm_goal"] = {s: _pose_json(palm_goal[d.palm_frame(s)]) for s in sides}
        return PlanResult(trajectory, sides, path, summary, q_start, env, candidate, palm_path)

    def _shifted_ik(self, checker, q_seed_full, poses: dict, shift: dict):
        """IK of palm poses shifted by `shift` (world vectors), seeded from q_seed_full; the
        moving arms' joints, or None."""
        out = []
        for side in checker.sides:
            target = poses[side].copy()
            target[:3, 3] += shift[side]
            result = self.kin.solve_ik(side, target, q_seed_full, d.palm_frame(side),
                                       IKOptions(limit_margin=self.config.ik_limit_margin))
            if not result.success:
                return None
            out.append(result.q[d.arm_slice(side)])
        q = np.concatenate(out)
        return q if checker.states_valid(q[None]) else None

    def _approach_path(self, checker, start, solutions, goal_poses, q_start):
        """Paths through waypoints, the way a hand comes to a grasp, before any sampling: via
        an approach waypoint (the palm `approach_back` behind and `approach_up` above the goal
        pose), via a lift waypoint (the start palm `approach_up` higher), or both. Tried for
        the two best goal solutions; every edge checked. Returns (path or None, the
        (waypoint, goal) pairs whose last edge is free: better goals for a sampling planner
        than the goal itself, which sits in the narrow space by the object and the table)."""
        up = np.array([0.0, 0.0, self.config.approach_up])
        sides = checker.sides
        lifted = []

        def lift():
            if not lifted:
                poses = self.kin.frame_poses(q_start, [d.palm_frame(s) for s in sides])
                q_lift = self._shifted_ik(checker, q_start, {s: poses[d.palm_frame(s)] for s in sides},
                                          {s: up for s in sides})
                lifted.append(q_lift if q_lift is not None and checker.motion_valid(start, q_lift) else None)
            return lifted[0]

        pairs = []
        for solution in solutions[:2]:
            q_goal_full = self._full(q_start, sides, solution.q)
            shift = {s: -self.config.approach_back * goal_poses[s][:3, 2] + up for s in sides}
            pre = self._shifted_ik(checker, q_goal_full, goal_poses, shift)
            if pre is None or not checker.motion_valid(pre, solution.q):
                continue
            pairs.append((pre, solution.q))
            if checker.motion_valid(start, pre):
                return [start, pre, solution.q], pairs
            if lift() is not None and checker.motion_valid(lift(), pre):
                return [start, lift(), pre, solution.q], pairs
        if lift() is not None:
            for solution in solutions[:2]:
                if checker.motion_valid(lift(), solution.q):
                    return [start, lift(), solution.q], pairs
        return None, pairs

    def _cartesian_path(self, checker, start, goal_poses, q_start):
        """The palm along a straight line (an arc over the table: raised in the middle by
        `CARTESIAN_BUMPS`) from where it is to the approach waypoint, then in to the goal;
        joint waypoints by IK seeded from the previous one (the arm keeps its branch). Joint-space
        straight lines between far configurations sag: this keeps the hand up."""
        sides = checker.sides
        starts = self.kin.frame_poses(q_start, [d.palm_frame(s) for s in sides])
        up = np.array([0.0, 0.0, self.config.approach_up])
        pre = {s: goal_poses[s].copy() for s in sides}
        for side in sides:
            pre[side][:3, 3] += -self.config.approach_back * goal_poses[side][:3, 2] + up
        distance = max(float(np.linalg.norm(pre[s][:3, 3] - starts[d.palm_frame(s)][:3, 3])) for s in sides)
        steps = max(3, int(np.ceil(distance / CARTESIAN_STEP)))
        options = IKOptions(limit_margin=self.config.joint_limit_margin, max_iterations=30)
        for bump in CARTESIAN_BUMPS:
            q, path = np.array(q_start, dtype=np.float64), [start]
            ok = True
            for k in range(1, steps + 2):
                for side in sides:
                    if k <= steps:
                        T0, T1 = starts[d.palm_frame(side)], pre[side]
                        t = k / steps
                        target = np.eye(4)
                        target[:3, :3] = _slerp(T0[:3, :3], T1[:3, :3], t)
                        target[:3, 3] = (1 - t) * T0[:3, 3] + t * T1[:3, 3] + np.array([0.0, 0.0, bump * np.sin(np.pi * t)])
                    else:
                        target = goal_poses[side]
                    result = self.kin.solve_ik(side, target, q, d.palm_frame(side), options)
                    if not result.success:
                        ok = False
                        break
                    q = result.q
                if not ok:
                    break
                path.append(q[checker.arm_index].copy())
            if not ok:
                continue
            if all(checker.motion_valid(a, b) for a, b in zip(path, path[1:])):
                return shortcut(path, checker, 0, self._rng)
        return None

    def _full(self, q_start, sides, q_arms) -> np.ndarray:
        q = np.array(q_start, dtype=np.float64)
        for i, s in enumerate(sides):
            q[d.arm_slice(s)] = q_arms[6 * i:6 * i + 6]
        return q

    def _palm_path(self, sides, positions, q_start, every: int = 5) -> dict:
        out = {s: [] for s in sides}
        for row in list(positions[::every]) + [positions[-1]]:
            poses = self.kin.frame_poses(self._full(q_start, sides, row), [d.palm_frame(s) for s in sides])
            for s in sides:
                out[s].append(poses[d.palm_frame(s)][:3, 3])
        return {s: np.array(v) for s, v in out.items()}


def _dominant(reports: list[IKReport]) -> str:
    codes = [r.code for r in reports]
    for code in ("in_collision", "limits", "no_ik"):
        if code in codes:
            return code
    return "no_ik"


def _unreachable(ranked: list[RankedCandidate]) -> PlanningError:
    codes = [c.code for c in ranked]
    reason = next((c for c in ("in_collision", "limits", "no_ik", "out_of_reach") if c in codes), "no_ik")
    lines = "; ".join(f"{c.pose.name} ({'+'.join(c.pose.sides)}): {c.reason}" for c in ranked)
    return PlanningError(f"no pre-manipulation candidate is reachable: {lines}", code="unreachable", reason=reason,
                         candidates=[c.to_json() for c in ranked])
