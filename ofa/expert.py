"""The scripted demonstrator: what a person teleoperating the hand would do, as palm targets.

Like the paper's data collection, every episode starts with the hands at the fixed initial pose
and the object somewhere in the task's collection rectangle. The expert

1. **arrives** at the pre-manipulation pose T_m (``shared.pre_manipulation``, computed from the
   object's pose) along a smooth, slightly different path each time (phase 0) — planned in joint
   space (a person's arm does not move in straight lines, and a joint-space path never asks the
   servo's local IK to jump between arm configurations) and streamed as the palm poses it
   passes through — then
2. **manipulates** from T_m: approaches the grasp along the palm normal, closes the hand,
   lifts (by ``shared.pre_manipulation.manipulation_lift``, the lift the planner guarantees is
   reachable from T_m) and holds (phase 1). This end trajectory is the same program in T_m's frame in every
   episode, up to small human-like variation — the consistency OFA exploits.

The per-category programs (finger closure, lift, timings, variation) are data:
``ofa/data/expert.json``. The output is a list of :class:`ExpertStep` at the data rate; the
collector streams them to the robot service as servo targets and records what happens.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from shared.geometry import make_transform, pose_from_transform
from shared.objects.catalog import load_catalog
from shared.objects.scenes import task_spec
from shared.pre_manipulation import PreManipulation, for_object, manipulation_lift
from shared.robot import description as d
from shared.workcell import TABLE

PROGRAMS_PATH = Path(__file__).parent / "data" / "expert.json"
FPS = 15
ARRIVAL_CLEARANCE = 0.05   # m the palm stays above the table on the way to T_m
ARRIVAL_ATTEMPTS = 6


@dataclass(frozen=True)
class ExpertStep:
    poses: np.ndarray     # (2, 7) palm targets [left, right], xyz + quaternion xyzw
    hands: np.ndarray     # (2, 6) finger actuator targets (rad)
    phase: int            # 0 arrival, 1 manipulation


@dataclass(frozen=True)
class Program:
    closure: np.ndarray         # (6,) finger targets at the grasp (rad, Inspire order)
    squeeze: float              # m the palm presses past the grasp pose along its normal
    arrive_speed: float         # m/s of the palm on the way to T_m
    approach_s: float
    close_s: float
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

    def __init__(self, task: str, rng: np.random.Generator, programs: dict[str, Program] | None = None):
        self.task = task_spec(task)
        self.object = load_catalog().get(self.task.object)
        self.program = (programs or load_programs())[self.object.category]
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

        prog = self.program
        seed = d.initial_configuration()

        def cost(side: str, T_m: np.ndarray) -> float:
            grasp = _translate(T_m, T_m[:3, 2] * (0.05 + prog.squeeze))
            poses = (_translate(T_m, np.array([0, 0, prog.descend])), T_m, grasp, _translate(grasp, manipulation_lift()))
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

    def plan(self, T_object: np.ndarray, q_start: np.ndarray, kinematics,
             pm: PreManipulation | None = None) -> tuple[list[ExpertStep], PreManipulation]:
        """Steps from the joint configuration ``q_start`` to the end of the hold."""
        pm = pm or self.pre_manipulation(T_object, kinematics)
        start_palms = {s: kinematics.frame_pose(q_start, d.palm_frame(s)) for s in d.SIDES}
        start_hands = np.stack([q_start[d.hand_slice(s)] for s in d.SIDES])
        prog, rng = self.program, self.rng
        speed = rng.uniform(0.85, 1.2)  # a person is faster or slower on a given day
        grasps = {s: self._jittered_grasp(pm.grasps[s]) for s in pm.sides}
        closure = np.clip(prog.closure + rng.normal(0, prog.jitter_closure, 6),
                          d.POSITION_LOWER[d.hand_slice("right")], d.POSITION_UPPER[d.hand_slice("right")])
        # squeeze: press a little further along the palm normal when the hand closes
        squeezed = {s: _translate(grasps[s], grasps[s][:3, 2] * prog.squeeze) for s in pm.sides}
        lifted = {s: _translate(squeezed[s], manipulation_lift()) for s in pm.sides}

        distance = max(np.linalg.norm(pm.poses[s][:3, 3] - start_palms[s][:3, 3]) for s in pm.sides)
        n_arrive = max(8, int(round(FPS * (0.8 + distance / (prog.arrive_speed * speed)))))
        arrival, descent = self._arrival(kinematics, q_start, pm, n_arrive, speed)
        segments = [
            (0, arrival, None),
            (0, descent, None),
            (1, {s: _pose_path(pm.poses[s], grasps[s], self._frames(prog.approach_s / speed)) for s in pm.sides}, None),
            (1, {s: _pose_path(grasps[s], squeezed[s], self._frames(prog.close_s / speed)) for s in pm.sides}, closure),
            (1, {s: _pose_path(squeezed[s], lifted[s], self._frames(prog.lift_s / speed)) for s in pm.sides}, closure),
            (1, {s: [lifted[s]] * self._frames(prog.hold_s) for s in pm.sides}, closure),
        ]
        steps, hands = [], np.array(start_hands, dtype=np.float64).reshape(2, 6)
        current = {s: start_palms[s] for s in d.SIDES}
        for phase, paths, hand_goal in segments:
            n = len(next(iter(paths.values())))
            start = hands.copy()
            for k in range(n):
                for s in pm.sides:
                    current[s] = paths[s][k]
                    if hand_goal is not None:  # fingers close over the segment (linear, like a trigger)
                        hands[d.SIDES.index(s)] = start[d.SIDES.index(s)] + (k + 1) / n * (hand_goal - start[d.SIDES.index(s)])
                steps.append(ExpertStep(_pose_rows(current), hands.copy(), phase))
        return steps, pm

    def _arrival(self, kinematics, q_start: np.ndarray, pm: PreManipulation, n: int, speed: float):
        """The way to T_m: a min-jerk joint-space path to a pose above T_m, bent through a random
        via point (the shoulder and elbow swing a little differently each time), then straight
        down onto T_m. Lower starts of the descent are tried when the higher ones are out of
        reach or bring the palm too near the table on the way."""
        prog = self.program
        problems = []
        for height in (prog.descend, prog.descend / 2, 0.0):
            above = {s: _translate(pm.poses[s], np.array([0.0, 0.0, height])) for s in pm.sides}
            try:
                path = self._joint_path(kinematics, q_start, pm.sides, above, n)
            except ValueError as exc:
                problems.append(f"{height * 100:.0f} cm above T_m: {exc}")
                continue
            frames = self._frames(prog.descend_s / speed) if height > 0 else 0
            descent = {s: _pose_path(above[s], pm.poses[s], frames) if frames else [] for s in pm.sides}
            return path, descent
        raise ValueError("the demonstrator cannot reach T_m: " + "; ".join(problems))

    def _joint_path(self, kinematics, q_start: np.ndarray, sides, goals: dict, n: int) -> dict[str, list]:
        q_goal = q_start.copy()
        for side in sides:
            result = kinematics.solve_ik_multi_seed(side, goals[side], q_goal, frame=d.palm_frame(side))
            if not result.success:
                raise ValueError(f"no IK for the {side} hand ({result.reason})")
            q_goal[d.arm_slice(side)] = result.q[d.arm_slice(side)]
        s = _min_jerk(n + 1)[1:]
        for attempt in range(ARRIVAL_ATTEMPTS):
            bend = np.zeros_like(q_start)
            if attempt < ARRIVAL_ATTEMPTS - 1:  # the last try goes straight (in joint space)
                for side in sides:
                    arm = d.arm_slice(side)
                    bend[arm] = self.rng.normal(0.0, self.program.via_bend, d.ARM_DOF) * np.array([1, 1, 1, 0.5, 0.5, 0.5])
            path = q_start + s[:, None] * (q_goal - q_start) + np.sin(np.pi * s)[:, None] * bend
            palms = {side: [kinematics.frame_pose(q, d.palm_frame(side)) for q in path] for side in sides}
            lowest = min(T[2, 3] for poses in palms.values() for T in poses)
            if lowest >= TABLE.top_z + ARRIVAL_CLEARANCE:
                return palms
        raise ValueError(f"every path brings the palm within {ARRIVAL_CLEARANCE * 100:.0f} cm of the table")

    def _frames(self, seconds: float) -> int:
        return max(2, int(round(seconds * FPS)))

    def _jittered_grasp(self, T: np.ndarray) -> np.ndarray:
        prog, rng = self.program, self.rng
        T = _translate(T, np.clip(rng.normal(0, prog.jitter_position, 3), -2 * prog.jitter_position, 2 * prog.jitter_position))
        angle = np.radians(np.clip(rng.normal(0, prog.jitter_angle_deg, 3), -2 * prog.jitter_angle_deg, 2 * prog.jitter_angle_deg))
        return _rotate(T, angle)


def _translate(T: np.ndarray, offset) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += offset
    return out


def _pose_rows(palms: dict[str, np.ndarray]) -> np.ndarray:
    return np.array([np.concatenate(pose_from_transform(palms[s])) for s in d.SIDES])
