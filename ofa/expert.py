"""The scripted demonstrator: what a person teleoperating the hand would do, as palm targets.

Like the paper's data collection, every episode starts with the hands at the fixed initial pose
and the object somewhere in the task's collection rectangle. The expert

1. **arrives** at the pre-manipulation pose T_m (``shared.pre_manipulation``, computed from the
   object's pose) along a smooth, slightly different path each time (phase 0) — planned in joint
   space (a person's arm does not move in straight lines, and a joint-space path never asks the
   servo's local IK to jump between arm configurations), kept off the table and clear of the
   object, and streamed as the palm poses it passes through. Where no such path exists (an arm
   that must swing far round, as for the tray's ends), the hand follows the planner's
   collision-free path to the same arm configuration instead, its poses sent with the arm
   configurations they came from (the servo's IK starts there, so that it keeps to the path's
   branch where it lingers by the wrist singularity) — then
2. **manipulates** from T_m: approaches the grasp along the palm normal, closes the hand,
   lifts (by its category's ``shared.pre_manipulation.manipulation_lift``, which the planner
   guarantees is reachable from T_m) and holds (phase 1). This end trajectory is the same
   program in T_m's frame in every episode, up to small human-like variation — the consistency
   OFA exploits. Each move is slowed where the servo's IK, following it pose by pose, would
   swing an arm joint past JOINT_SPEED of its velocity limit (by the wrist singularity a few
   centimetres of palm motion turn joints 4 and 6 by a radian), as a person slows down in an
   awkward pose.

The per-category programs (finger closure, lift, timings, variation) are data:
``ofa/data/expert.json``. The output is a list of :class:`ExpertStep` at the data rate; the
collector streams them to the robot service as servo targets and records what happens.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from shared.config import CAMERA_HZ
from shared.geometry import make_transform, pose_from_transform
from shared.objects.catalog import load_catalog
from shared.objects.scenes import task_spec
from shared.pre_manipulation import (MANIPULATION_JOINT_STEP, MANIPULATION_STEP, PreManipulation, for_object,
                                     manipulation_lift)
from shared.robot import description as d
from shared.workcell import TABLE

PROGRAMS_PATH = Path(__file__).parent / "data" / "expert.json"
FPS = CAMERA_HZ            # the data rate: one palm target per camera frame, as the policy acts
ARRIVAL_CLEARANCE = 0.05   # m the palm stays above the table on the way to T_m
ARRIVAL_ATTEMPTS = 6
GRASP_ATTEMPTS = 4         # jittered grasps drawn before the unjittered one, when the arm cannot follow one
JOINT_SPEED = 0.4          # of the joint velocity limits, at most, anywhere in a demonstration
ARRIVAL_RAISE = 0.08      # m the palm rises over the higher end of the arrival where a straight joint path dips
ARRIVAL_OBJECT_CLEARANCE = 0.01  # m the arm and hand keep from the object on the way (or what they keep at the end)
OBJECT_POINTS = 4000             # surface points of the object model the arrival is checked against
PLANNED_ARRIVAL_GOALS = 2        # arm configurations at T_m the planner is asked for a path to, at most
PLANNED_ARRIVAL_TRIES = 2        # planner calls per configuration (its paths are random)
MAX_PACED_FRAMES = 4 * FPS       # the slowest a move after the arrival is drawn out to
SERVO_STRAY = 0.2                # rad the servo's IK may leave the demonstrator's arrival path by, unchecked

# (side, q_start (24,), q_goal (6,): that arm's joints) → (K, 6) collision-free joint waypoints
# ending at q_goal, or ValueError. ``ofa.rollout.planner_paths`` (in process) and
# ``ofa.collect`` (the planner service) provide one.
CollisionFreePath = Callable[[str, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ExpertStep:
    poses: np.ndarray     # (2, 7) palm targets [left, right], xyz + quaternion xyzw
    hands: np.ndarray     # (2, 6) finger actuator targets (rad)
    phase: int            # 0 arrival, 1 manipulation
    segment: str = ""     # arrive | descend | approach | close | lift | hold
    arm_seeds: np.ndarray | None = None   # (2, 6) the arrival's arm configuration (ServoTarget.arm_seeds)


@dataclass(frozen=True)
class Program:
    closure: np.ndarray         # (6,) finger targets at the grasp (rad, Inspire order)
    close_timing: np.ndarray    # (6, 2) when each actuator closes: [start, end] fractions of the close
    squeeze: float              # m the palm presses past the grasp pose along its normal
    arrive_speed: float         # m/s of the palm on the way to T_m
    approach_s: float
    close_s: float
    settle_s: float             # s the closed hand waits before the lift (the grip builds up)
    lift_s: float
    hold_s: float
    jitter_position: float      # m, std of the grasp position's variation
    jitter_angle_deg: float     # std of the grasp orientation's variation
    jitter_closure: float       # rad
    via_bend: float             # rad, std of the arrival path's bend in the arm joints
    descend: float              # m: the arrival ends this far above T_m, then comes straight down
    descend_s: float


def load_programs(path: Path = PROGRAMS_PATH) -> dict[str, Program]:
    data = json.loads(path.read_text())
    defaults = data["defaults"]
    out = {}
    for category, values in data["categories"].items():
        merged = {**defaults, **values}
        merged["closure"] = np.array(merged["closure"], dtype=np.float64)
        timing = {**defaults.get("close_timing", {}), **values.get("close_timing", {})}
        unknown = set(timing) - set(d.HAND_ACTUATORS)
        if unknown:
            raise ValueError(f"{path}: {category}: close_timing names unknown actuators {sorted(unknown)}")
        merged["close_timing"] = np.array([timing.get(a, [0.0, 1.0]) for a in d.HAND_ACTUATORS], dtype=np.float64)
        if not np.all((0.0 <= merged["close_timing"]) & (merged["close_timing"] <= 1.0)
                      & (merged["close_timing"][:, :1] < merged["close_timing"][:, 1:])):
            raise ValueError(f"{path}: {category}: close_timing must be [start, end] with 0 <= start < end <= 1")
        out[category] = Program(**{k: merged[k] for k in Program.__dataclass_fields__})
    return out


def _min_jerk(n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _rotate(T: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix() @ T[:3, :3]
    return out


def _pose_path(T_a: np.ndarray, T_b: np.ndarray, n: int, via_offset=None) -> list[np.ndarray]:
    """``n`` poses from T_a (excluded) to T_b (included): min-jerk in time, slerp in rotation,
    and, with ``via_offset``, a bump through the midpoint displaced by that vector."""
    s = _min_jerk(n + 1)[1:]
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T_a[:3, :3], T_b[:3, :3]]))
    rotations = slerp(s).as_matrix()
    bump = np.sin(np.pi * s)[:, None] * (np.zeros(3) if via_offset is None else via_offset)
    positions = T_a[:3, 3] + s[:, None] * (T_b[:3, 3] - T_a[:3, 3]) + bump
    return [make_transform(R, p) for R, p in zip(rotations, positions)]


class Expert:
    """Plans one demonstration for a placed object; all randomness comes from ``rng``."""

    def __init__(self, task: str, rng: np.random.Generator, programs: dict[str, Program] | None = None,
                 obj: str | None = None):
        """``obj``: the instance on the table (``scene.target.name``; None: the kind's default)."""
        self.task = task_spec(task)
        self.object = load_catalog().get(obj or self.task.object)
        self.program = (programs or load_programs())[self.object.category]
        self.lift = manipulation_lift(self.object.category)  # world vector the hand lifts by
        self.rng = rng

    def pre_manipulation(self, T_object: np.ndarray, kinematics=None) -> PreManipulation:
        """The first reachable candidate of the category (one grasp per task, as a person would);
        with ``kinematics``, its symmetric variant is the one whose whole program (above T_m,
        T_m, the grasp, the lift) the arm reaches with the most room to its joint limits."""
        scorer = {} if kinematics is None else {"scorer": self._program_reach_scorer(kinematics)}
        candidates = for_object(self.object.name, T_object, self.task.hands, **scorer)
        reachable = [c for c in candidates if c.reachable]
        return (reachable or candidates)[0]

    def _program_reach_scorer(self, kinematics):
        from shared.pre_manipulation import UNREACHABLE

        prog, lift = self.program, self.lift
        seed = d.initial_configuration()

        def cost(side: str, T_m: np.ndarray) -> float:
            grasp = _translate(T_m, T_m[:3, 2] * (0.05 + prog.squeeze))
            poses = (_translate(T_m, np.array([0, 0, prog.descend])), T_m, grasp, _translate(grasp, lift))
            worst, q = 0.0, seed
            for T in poses:
                result = kinematics.solve_ik_multi_seed(side, T, q, frame=d.palm_frame(side), random_seeds=4)
                if not result.success:
                    return UNREACHABLE
                q = result.q
                arm = d.arm_slice(side)
                room = np.min(np.minimum(q[arm] - d.POSITION_LOWER[arm], d.POSITION_UPPER[arm] - q[arm]))
                worst = max(worst, 1.0 / max(room, 1e-3))
            return worst

        return cost

    def plan(self, T_object: np.ndarray, q_start: np.ndarray, kinematics, pm: PreManipulation | None = None,
             collision_free: CollisionFreePath | None = None) -> tuple[list[ExpertStep], PreManipulation]:
        """Steps from the joint configuration ``q_start`` to the end of the hold; with
        ``collision_free``, the planner's path is the arrival where no joint-space path of the
        demonstrator's own is clear."""
        pm = pm or self.pre_manipulation(T_object, kinematics)
        start_palms = {s: kinematics.frame_pose(q_start, d.palm_frame(s)) for s in d.SIDES}
        start_hands = np.stack([q_start[d.hand_slice(s)] for s in d.SIDES])
        prog, rng = self.program, self.rng
        speed = rng.uniform(0.85, 1.2)  # a person is faster or slower on a given day
        distance = max(np.linalg.norm(pm.poses[s][:3, 3] - start_palms[s][:3, 3]) for s in pm.sides)
        n_arrive = max(8, int(round(FPS * (0.8 + distance / (prog.arrive_speed * speed)))))
        grasps = {s: self._jittered_grasp(pm.grasps[s]) for s in pm.sides}
        closure = np.clip(prog.closure + rng.normal(0, prog.jitter_closure, 6),
                          d.POSITION_LOWER[d.hand_slice("right")], d.POSITION_UPPER[d.hand_slice("right")])
        object_tree = self._object_tree(T_object)
        # The planner vouches for the unjittered grasp; a jittered one near the edge of the arm's
        # reach may not be followed, and a person then grasps a little differently: draw again,
        # and last take the grasp as planned.
        for attempt in range(1, GRASP_ATTEMPTS + 1):
            # squeeze: press a little further along the palm normal when the hand closes
            squeezed = {s: _translate(grasps[s], grasps[s][:3, 2] * prog.squeeze) for s in pm.sides}
            lifted = {s: _translate(squeezed[s], self.lift) for s in pm.sides}
            try:
                arrival, arrival_q, above, descent_frames = self._arrival(kinematics, q_start, pm, n_arrive, speed,
                                                 {s: (pm.poses[s], grasps[s], squeezed[s], lifted[s]) for s in pm.sides},
                                                 object_tree, collision_free)
                break
            except ValueError:
                if attempt == GRASP_ATTEMPTS:
                    raise
                planned = attempt == GRASP_ATTEMPTS - 1
                grasps = {s: pm.grasps[s] if planned else self._jittered_grasp(pm.grasps[s]) for s in pm.sides}
        # the moves after the arrival, as (from, to) palm poses per side and their frames
        moves = [
            # the hand takes its pre-manipulation shape on the way down, and keeps it to the grasp
            ("descend", 0, {s: (above[s], pm.poses[s]) for s in pm.sides}, descent_frames, pm.hand_shape),
            ("approach", 1, {s: (pm.poses[s], grasps[s]) for s in pm.sides}, self._frames(prog.approach_s / speed), pm.hand_shape),
            ("close", 1, {s: (grasps[s], squeezed[s]) for s in pm.sides}, self._frames(prog.close_s / speed), closure),
            ("settle", 1, {s: (squeezed[s], squeezed[s]) for s in pm.sides}, self._frames(prog.settle_s), closure),
            ("lift", 1, {s: (squeezed[s], lifted[s]) for s in pm.sides}, self._frames(prog.lift_s / speed), closure),
            ("hold", 1, {s: (lifted[s], lifted[s]) for s in pm.sides}, self._frames(prog.hold_s), closure),
        ]
        segments = [("arrive", 0, arrival, None)]
        q = _servo_path(kinematics, q_start, pm.sides, arrival)[0][-1] if arrival_q is None else arrival_q[-1]
        for name, phase, ends, n, hand_goal in moves:
            if n == 0:
                continue
            paths, q = _paced(kinematics, q, ends, n)
            segments.append((name, phase, paths, hand_goal))
        steps, hands = [], np.array(start_hands, dtype=np.float64).reshape(2, 6)
        current = {s: start_palms[s] for s in d.SIDES}
        for name, phase, paths, hand_goal in segments:
            n = len(next(iter(paths.values())))
            seeds = [None] * n   # (2, 6) rows per step where the arrival is the planner's
            if name == "arrive" and arrival_q is not None:
                seeds = np.stack([arrival_q[:, d.arm_slice(s)] for s in d.SIDES], axis=1)
            start = hands.copy()
            timing = prog.close_timing if name == "close" else np.array([[0.0, 1.0]] * 6)
            for k in range(n):
                # each actuator moves linearly (like a trigger) over its own part of the segment
                alpha = np.clip(((k + 1) / n - timing[:, 0]) / (timing[:, 1] - timing[:, 0]), 0.0, 1.0)
                for s in pm.sides:
                    current[s] = paths[s][k]
                    if hand_goal is not None:
                        i = d.SIDES.index(s)
                        hands[i] = start[i] + alpha * (hand_goal - start[i])
                steps.append(ExpertStep(_pose_rows(current), hands.copy(), phase, name, seeds[k]))
        return steps, pm

    def _object_tree(self, T_object: np.ndarray) -> cKDTree:
        """The object's surface points in the world, for the arrival's clearance check."""
        local = self.object.sample_points(OBJECT_POINTS, seed=0)
        return cKDTree(local @ T_object[:3, :3].T + T_object[:3, 3])

    def _arrival(self, kinematics, q_start: np.ndarray, pm: PreManipulation, n: int, speed: float, then: dict,
                 object_tree: cKDTree | None = None, collision_free: CollisionFreePath | None = None):
        """The way to T_m: a min-jerk joint-space path to a pose above T_m, bent through a random
        via point (the shoulder and elbow swing a little differently each time), then straight
        down onto T_m. Lower starts of the descent are tried when the higher ones are out of
        reach or bring the palm too near the table on the way; with ``collision_free``, the
        planner's path to the highest start is the last resort. Returns the palm poses of the
        way, its (K, 24) configurations where it is the planner's (else None), where the descent
        starts, and the descent's frames at the program's pace."""
        prog = self.program
        problems = []
        tries = [(h, None) for h in (prog.descend, prog.descend / 2, 0.0)]
        if collision_free is not None:
            tries.append((prog.descend, collision_free))   # the last resort: the planner's way
        for height, planned in tries:
            above = {s: _translate(pm.poses[s], np.array([0.0, 0.0, height])) for s in pm.sides}
            # what follows the arrival, densely: the arm must follow it without a wrist flip
            follow = {s: _dense([above[s], *then[s]]) for s in pm.sides}
            try:
                path, configurations = self._joint_path(kinematics, q_start, pm.sides, above, n, follow,
                                                        object_tree, planned)
            except ValueError as exc:
                problems.append(f"{height * 100:.0f} cm above T_m{' (planned)' if planned else ''}: {exc}")
                continue
            frames = self._frames(prog.descend_s / speed) if height > 0 else 0
            return path, configurations if planned else None, above, frames
        raise ValueError("the demonstrator cannot reach T_m: " + "; ".join(problems))

    def _joint_path(self, kinematics, q_start: np.ndarray, sides, goals: dict, n: int,
                    then: dict | None = None, object_tree: cKDTree | None = None,
                    collision_free: CollisionFreePath | None = None) -> tuple[dict[str, list], np.ndarray]:
        """Per arm: palm poses along a min-jerk joint-space path from ``q_start`` to an IK
        solution for ``goals[side]``, bent through a random via point. Of the arm's IK solutions
        (from the start, the initial pose and a fixed set of other seeds), the nearest one whose
        path keeps the palm off the table and the arm and hand clear of the object
        (``object_tree``: its surface points), which the servo keeps to when sent its palm poses,
        and from which the poses in ``then[side]`` (what the hand does next) stay in reach, is
        taken. With ``collision_free``, the arm follows the
        planner's path to the nearest such solutions instead (the planner checks the table and
        the object; the palm may pass nearer the table than ARRIVAL_CLEARANCE). Also returns the
        (K, 24) configurations along the way (both arms; the servo is seeded with them where the
        planner's path is taken)."""
        palms, paths = {}, {}
        for side in sides:
            arm = d.arm_slice(side)
            solutions = self._goal_configurations(kinematics, side, goals[side], q_start, (then or {}).get(side, ()))
            if not solutions:
                raise ValueError(f"no IK for the {side} hand from which the manipulation stays in reach")
            if collision_free is not None:
                palms[side], paths[side] = self._planned_arm_path(kinematics, side, q_start, solutions, n,
                                                                  collision_free, object_tree)
                continue
            found = None
            for q_goal in solutions:
                # straight in joint space, else through a configuration with the palm raised
                # half way (a person lifts the hand over the table when the arm swings far)
                for via in (None, self._raised_via(kinematics, side, q_start, q_goal)):
                    control = None if via is None else 2.0 * via[arm] - 0.5 * (q_start[arm] + q_goal[arm])
                    for attempt in range(ARRIVAL_ATTEMPTS):
                        bend = np.zeros(d.ARM_DOF)
                        if attempt < ARRIVAL_ATTEMPTS - 1:  # the last try goes without the random bend
                            bend = self.rng.normal(0.0, self.program.via_bend, d.ARM_DOF) * np.array([1, 1, 1, 0.5, 0.5, 0.5])
                        path = self._arm_path(q_start, q_goal, control, bend, arm, n)
                        poses = [kinematics.frame_pose(q, d.palm_frame(side)) for q in path]
                        if (min(T[2, 3] for T in poses) >= TABLE.top_z + ARRIVAL_CLEARANCE
                                and _clear_of_object(side, path, object_tree)
                                and _servo_keeps_to(kinematics, side, q_start, path, poses, object_tree)):
                            found = poses
                            paths[side] = path
                            break
                    if found is not None:
                        break
                if found is not None:
                    break
            if found is None:
                raise ValueError(f"every path of the {side} arm brings the palm within "
                                 f"{ARRIVAL_CLEARANCE * 100:.0f} cm of the table or the arm into the object, "
                                 f"or leads the servo off it")
            palms[side] = found
        # each arm's path was stretched to its own speed limit: the earlier one waits at its goal
        n_max = max(len(poses) for poses in palms.values())
        configurations = np.repeat(np.asarray(q_start, dtype=np.float64)[None], n_max, axis=0)
        for side, path in paths.items():
            arm = d.arm_slice(side)
            configurations[:len(path), arm] = path[:, arm]
            configurations[len(path):, arm] = path[-1, arm]
        return {side: poses + [poses[-1]] * (n_max - len(poses)) for side, poses in palms.items()}, configurations

    @classmethod
    def _planned_arm_path(cls, kinematics, side: str, q_start: np.ndarray, solutions, n: int,
                          collision_free: CollisionFreePath, object_tree: cKDTree | None
                          ) -> tuple[list[np.ndarray], np.ndarray]:
        """Palm poses and (K, 24) configurations along the planner's collision-free path to the
        nearest of ``solutions`` it finds one to, in min-jerk time. The servo, seeded with the
        configurations, follows it also where it lingers by the wrist singularity."""
        arm, problems = d.arm_slice(side), []
        for q_goal in solutions[:PLANNED_ARRIVAL_GOALS]:
            for _ in range(PLANNED_ARRIVAL_TRIES):
                try:
                    waypoints = np.asarray(collision_free(side, q_start, q_goal[arm]), dtype=np.float64)
                except ValueError as exc:
                    problems.append(str(exc))
                    break
                path = cls._waypoint_path(q_start, waypoints, arm, n)
                poses = [kinematics.frame_pose(q, d.palm_frame(side)) for q in path]
                if not _clear_of_object(side, path, object_tree):
                    problems.append("its path passes too near the object")
                else:
                    return poses, path
        raise ValueError(f"the planner finds no way for the {side} arm: " + "; ".join(problems))

    @staticmethod
    def _waypoint_path(q_start, waypoints: np.ndarray, arm: slice, n: int) -> np.ndarray:
        """(n', 24) configurations along the joint-space polyline ``q_start`` → ``waypoints``
        (each segment collision-checked by the planner) in min-jerk time, stretched as
        :meth:`_arm_path`."""
        points = np.vstack([q_start[arm], waypoints])
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        moves = lengths > 1e-9   # repeated waypoints would make the arc length non-increasing
        points = np.vstack([points[:1], points[1:][moves]])
        arc = np.concatenate([[0.0], np.cumsum(lengths[moves])])
        return _stretched(q_start, arm, n, lambda u: np.stack(
            [np.interp(u * arc[-1], arc, points[:, j]) for j in range(points.shape[1])], axis=1))

    @staticmethod
    def _arm_path(q_start, q_goal, control, bend, arm: slice, n: int) -> np.ndarray:
        """(n', 24) configurations from (excluded) ``q_start`` to ``q_goal`` in min-jerk time,
        straight in joint space or along the quadratic Bezier curve with ``control``, plus the
        ``bend``; n' >= n frames, more where the arm's joints would pass JOINT_SPEED of their
        velocity limit."""
        def arm_path(u):
            u = u[:, None]
            if control is None:
                q = q_start[arm] + u * (q_goal[arm] - q_start[arm])
            else:   # the quadratic Bezier curve through `via` at its middle
                q = (1 - u) ** 2 * q_start[arm] + 2 * u * (1 - u) * control + u ** 2 * q_goal[arm]
            return q + np.sin(np.pi * u) * bend

        return _stretched(q_start, arm, n, arm_path)

    @staticmethod
    def _raised_via(kinematics, side: str, q_start: np.ndarray, q_goal: np.ndarray) -> np.ndarray | None:
        """The arm configuration half way, with the palm lifted to ARRIVAL_RAISE above the
        higher of its start and end heights (IK from the joint-space midpoint); None if out of
        reach."""
        arm = d.arm_slice(side)
        mid = q_start.copy()
        mid[arm] = 0.5 * (q_start[arm] + q_goal[arm])
        T_a, T_b = (kinematics.frame_pose(q, d.palm_frame(side)) for q in (q_start, q_goal))
        T = kinematics.frame_pose(mid, d.palm_frame(side))
        T[:3, 3] = 0.5 * (T_a[:3, 3] + T_b[:3, 3])
        T[2, 3] = max(T_a[2, 3], T_b[2, 3]) + ARRIVAL_RAISE
        result = kinematics.solve_ik(side, T, mid, frame=d.palm_frame(side))
        return result.q if result.success else None

    @staticmethod
    def _goal_configurations(kinematics, side: str, goal: np.ndarray, q_start: np.ndarray, then) -> list[np.ndarray]:
        """Distinct arm configurations for one palm pose — every closed-form branch of the
        RM65-B (the planner's), and what damped IK finds from the start — nearest to ``q_start``
        first, keeping those from which the palm path ``then`` (poses a centimetre or so
        apart) is followed by IK seeded along the way, as the servo follows it, without any
        joint jumping more than MANIPULATION_JOINT_STEP between poses (near the wrist singularity a
        small palm motion swings joints 4 and 6 far, faster than the arm can follow)."""
        from services.planner.ik import analytic_seeds

        arm = d.arm_slice(side)
        seeds = [q_start, *analytic_seeds(kinematics, side, goal, q_start, d.palm_frame(side), 0.02)]
        out, jumping = [], []   # jumping: the path is reached, but a joint swings on the way
        for seed in seeds:
            result = kinematics.solve_ik(side, goal, seed, frame=d.palm_frame(side))
            if not result.success or any(np.max(np.abs(result.q[arm] - q[arm])) < 0.1 for q in out + jumping):
                continue
            q, smooth = result.q, True
            for T in then:
                step = kinematics.solve_ik(side, T, q, frame=d.palm_frame(side))
                if not step.success:
                    break
                smooth &= bool(np.max(np.abs(step.q[arm] - q[arm])) <= MANIPULATION_JOINT_STEP)
                q = step.q
            else:
                (out if smooth else jumping).append(result.q)
        weights = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.25])
        # with no smooth branch (a grasp at the wrist singularity, as the tray's) try the others:
        # the attempt may fail in the twin, and failed attempts are detected and discarded
        return sorted(out or jumping, key=lambda q: float(np.sum(weights * np.abs(q[arm] - q_start[arm]))))

    def _frames(self, seconds: float) -> int:
        return max(2, int(round(seconds * FPS)))

    def _jittered_grasp(self, T: np.ndarray) -> np.ndarray:
        prog, rng = self.program, self.rng
        T = _translate(T, np.clip(rng.normal(0, prog.jitter_position, 3), -2 * prog.jitter_position, 2 * prog.jitter_position))
        angle = np.radians(np.clip(rng.normal(0, prog.jitter_angle_deg, 3), -2 * prog.jitter_angle_deg, 2 * prog.jitter_angle_deg))
        return _rotate(T, angle)


def _stretched(q_start: np.ndarray, arm: slice, n: int, arm_path: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(n', 24) configurations: ``q_start`` with the arm along ``arm_path(u)`` (u in (0, 1],
    min-jerk spaced, start excluded), n' >= n frames, more where the arm's joints would pass
    JOINT_SPEED of their velocity limit."""
    while True:
        path = np.repeat(q_start[None], n, axis=0)
        path[:, arm] = arm_path(_min_jerk(n + 1)[1:])
        speed = _joint_speeds(q_start, path, arm)
        ratio = float(np.max(speed / (JOINT_SPEED * d.VELOCITY_LIMIT[arm])))
        if ratio <= 1.0:
            return path
        n = int(np.ceil(n * ratio))


def _servo_path(kinematics, q_start: np.ndarray, sides, palms: dict[str, list]) -> tuple[np.ndarray, bool]:
    """(K, 24) configurations the robot's servo reaches for the palm poses ``palms[side]``:
    its IK per pose, seeded from the last solution (the closest pose where one is out of
    reach); and whether every pose was reached."""
    from services.robot.controller import SERVO_IK

    q, out, reached = np.array(q_start, dtype=np.float64), [], True
    for k in range(len(next(iter(palms.values())))):
        for side in sides:
            result = kinematics.solve_ik(side, palms[side][k], q, frame=d.palm_frame(side), options=SERVO_IK)
            q, reached = result.q, reached and result.success
        out.append(q)
    return np.array(out), reached


def _joint_speeds(q_start: np.ndarray, path: np.ndarray, joints) -> np.ndarray:
    """Rad/s: the fastest each of ``joints`` turns between frames of ``path`` (from ``q_start``) at FPS."""
    return np.max(np.abs(np.diff(np.vstack([q_start[None], path])[:, joints], axis=0)), axis=0) * FPS


def _servo_keeps_to(kinematics, side: str, q_start: np.ndarray, path: np.ndarray, poses: list,
                    object_tree: cKDTree | None) -> bool:
    """Whether the arm the servo drives, sent only the palm poses of the joint path ``path``,
    moves as safely as the path: on it (within SERVO_STRAY on every arm joint), or, where its IK
    (seeded from its last solution) slides onto another branch, still reaching every pose, no
    joint faster than its limit and the arm clear of the object. Off the path the arm sweeps
    elsewhere than what was checked: on Loopy seed 12 the servo's elbow went 4.3 rad off it,
    fell 28 cm behind and swept the forearm into the plush."""
    arm = d.arm_slice(side)
    configurations, reached = _servo_path(kinematics, q_start, [side], {side: poses})
    if float(np.max(np.abs(configurations[:, arm] - path[:, arm]))) <= SERVO_STRAY:
        return True
    speed = _joint_speeds(q_start, configurations, arm)
    return reached and bool(np.all(speed <= d.VELOCITY_LIMIT[arm])) and _clear_of_object(side, configurations, object_tree)


def _paced(kinematics, q_start: np.ndarray, ends: dict, n: int) -> tuple[dict[str, list], np.ndarray]:
    """The straight palm moves ``ends[side] = (from, to)`` in n' >= n min-jerk frames, more
    where the servo would swing an arm joint past JOINT_SPEED of its velocity limit (near the
    wrist singularity a few centimetres of palm motion turn joints 4 and 6 by a radian: driven
    faster, the sim's motors lag and the palm leaves its path); and the configuration at the end."""
    sides = list(ends)
    arms = np.concatenate([np.arange(24)[d.arm_slice(s)] for s in sides])
    while True:
        paths = {s: _pose_path(T_a, T_b, n) for s, (T_a, T_b) in ends.items()}
        q, _ = _servo_path(kinematics, q_start, sides, paths)
        speed = _joint_speeds(q_start, q, arms)
        ratio = float(np.max(speed / (JOINT_SPEED * d.VELOCITY_LIMIT[arms])))
        if ratio <= 1.0 or n >= MAX_PACED_FRAMES:
            return paths, q[-1]
        n = min(int(np.ceil(n * ratio)), MAX_PACED_FRAMES)


@cache
def _arm_model():
    from services.planner.robot_model import PlannerRobot

    return PlannerRobot()


def _clear_of_object(side: str, path: np.ndarray, object_tree: cKDTree | None) -> bool:
    """Whether the arm and hand of ``side`` (the planner's sphere model) keep
    ARRIVAL_OBJECT_CLEARANCE from the object along ``path`` (configurations), or, where the end
    of the path is nearer than that, no nearer than the end. A joint-space path is not straight
    in the workspace, and a sweep through a tall object knocks it over before the grasp."""
    if object_tree is None:
        return True
    model = _arm_model()

    def clearance(q) -> float:
        centres, radii, _ = model.world_spheres(side, q)
        return float(np.min(object_tree.query(centres)[0] - radii))

    needed = min(ARRIVAL_OBJECT_CLEARANCE, clearance(path[-1])) - 1e-3
    return all(clearance(q) >= needed for q in path[:-1])


def _dense(poses, step: float = MANIPULATION_STEP, angle: float = 0.05) -> list[np.ndarray]:
    """The piecewise straight palm path through ``poses`` (first excluded) in steps of at most
    ``step`` m and ``angle`` rad."""
    out = []
    for T_a, T_b in zip(poses[:-1], poses[1:]):
        rotation = Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()
        n = max(1, int(np.ceil(max(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]) / step, rotation / angle))))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T_a[:3, :3], T_b[:3, :3]]))
        for u in np.arange(1, n + 1) / n:
            out.append(make_transform(slerp([u]).as_matrix()[0], T_a[:3, 3] + u * (T_b[:3, 3] - T_a[:3, 3])))
    return out


def _translate(T: np.ndarray, offset) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += offset
    return out


def servo_seeds(step: ExpertStep) -> np.ndarray:
    """The step's ``ServoTarget.arm_seeds`` (1, 2, 6), or (0, 2, 6) where it has none."""
    return np.zeros((0, 2, 6)) if step.arm_seeds is None else np.asarray(step.arm_seeds, dtype=np.float64)[None]


def _pose_rows(palms: dict[str, np.ndarray]) -> np.ndarray:
    return np.array([np.concatenate(pose_from_transform(palms[s])) for s in d.SIDES])
