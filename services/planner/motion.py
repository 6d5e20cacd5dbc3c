"""Joint-space paths: OMPL's RRTConnect with the batched checker, and shortcutting.

OMPL (PyPI `ompl`) plans in a RealVectorStateSpace over the moving arms' joints, bounded by
their limits less `joint_limit_margin`. Its state validity checker and its motion validator are
the collision checker of this package: a motion (an edge of the trees) is checked in one
batched call at `resolution` (no point of the robot moves more than that between two checked
states), instead of OMPL checking states one by one at a fixed fraction of the space.

`plain_rrt_connect` is the baseline the benchmark compares against: OMPL's own discrete motion
validator calling the single-state checker, and no simplification.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from services.planner.collision import CollisionChecker

ou.setLogLevel(ou.LOG_WARN)
_OMPL_SEED_LOCK = threading.Lock()
_ompl_seeded = False


def seed_ompl(seed: int) -> None:
    """OMPL's random stream is process-wide and can be seeded once, before first use."""
    global _ompl_seeded
    with _OMPL_SEED_LOCK:
        if not _ompl_seeded:
            ou.RNG.setSeed(int(seed) + 1)
            _ompl_seeded = True


class _Validator(ob.MotionValidator):
    def __init__(self, si, checker: CollisionChecker, dof: int):
        super().__init__(si)
        self.checker, self.dof, self.calls = checker, dof, 0

    def checkMotion(self, a, b):       # noqa: N802 (OMPL's name)
        self.calls += 1
        return self.checker.motion_valid(_to_array(a, self.dof), _to_array(b, self.dof))


def _to_array(state, dof: int) -> np.ndarray:
    return np.fromiter((state[i] for i in range(dof)), dtype=np.float64, count=dof)


def _setup(checker: CollisionChecker, q_start, q_goals, batched: bool, resolution: float | None):
    dof = checker.dof
    space = ob.RealVectorStateSpace(dof)
    bounds = ob.RealVectorBounds(dof)
    for i in range(dof):
        bounds.setLow(i, float(checker.lower[i]))
        bounds.setHigh(i, float(checker.upper[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    si = ss.getSpaceInformation()

    def valid(state):
        q = _to_array(state, dof)
        return bool(checker.within_limits(q)[0] and checker.check(q[None]).valid[0])

    ss.setStateValidityChecker(valid)
    validator = None
    if batched:
        validator = _Validator(si, checker, dof)
        si.setMotionValidator(validator)
    elif resolution is not None:
        si.setStateValidityCheckingResolution(resolution)
    start = space.allocState()
    for i in range(dof):
        start[i] = float(q_start[i])
    goal = ob.GoalStates(si)
    for q_goal in q_goals:
        state = space.allocState()
        for i in range(dof):
            state[i] = float(q_goal[i])
        goal.addState(state)
    ss.setStartState(start)
    ss.setGoal(goal)
    return ss, si, space, validator, valid


def rrt_connect(checker: CollisionChecker, q_start, q_goals, time_limit: float, step: float,
                batched: bool = True, resolution: float | None = None) -> tuple[list[np.ndarray] | None, dict]:
    """A path (list of configurations, start first) from q_start to one of q_goals, or None.

    batched: the checker's motion validator (every edge at the checker's resolution); else
    OMPL's discrete validator at `resolution` (a fraction of the space's extent)."""
    started = time.perf_counter()
    ss, si, space, validator, _ = _setup(checker, q_start, q_goals, batched, resolution)
    planner = og.RRTConnect(si)
    planner.setRange(step)
    ss.setPlanner(planner)
    ss.setup()
    status = ss.solve(time_limit)
    info = {"planner": "RRTConnect", "status": str(status), "time_s": time.perf_counter() - started,
            "edges_checked": validator.calls if validator else None}
    if not ss.haveExactSolutionPath():
        return None, info
    path = ss.getSolutionPath()
    out = [_to_array(path.getState(i), checker.dof) for i in range(path.getStateCount())]
    info["states"] = len(out)
    return out, info


def plain_rrt_connect(checker: CollisionChecker, q_start, q_goal, time_limit: float, step: float) -> tuple[list | None, dict]:
    """The baseline: OMPL RRTConnect as it comes (single-state validity checks at OMPL's
    discrete motion validator, its resolution set to match the checker's worst-case joint
    step), no shortcutting, no smoothing."""
    extent = math.sqrt(float(np.sum((checker.upper - checker.lower) ** 2)))
    lever = max(float(np.max(checker.robot.levers[s])) for s in checker.sides)
    resolution = checker.config.resolution / lever / extent
    return rrt_connect(checker, q_start, [q_goal], time_limit, step, batched=False, resolution=resolution)


# --- shortcutting -----------------------------------------------------------------------

GREEDY_TRIES = 6     # straight-line tries per waypoint in the greedy pass


def path_length(path) -> float:
    """Joint-space length (rad, Euclidean per segment)."""
    return float(sum(np.linalg.norm(b - a) for a, b in zip(path, path[1:])))


def _point_at(path, cumulative, s):
    i = int(np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(path) - 2))
    seg = cumulative[i + 1] - cumulative[i]
    t = 0.0 if seg <= 0 else (s - cumulative[i]) / seg
    return i, path[i] + t * (path[i + 1] - path[i])


def shortcut(path: list[np.ndarray], checker: CollisionChecker, rounds: int,
             rng: np.random.Generator) -> list[np.ndarray]:
    """Shorten a collision-free path: first greedily (from each kept point, jump to the
    farthest later waypoint it sees), then `rounds` random shortcuts between points anywhere
    on the path (not only waypoints). Every new edge is checked; the result is collision-free
    if the input was."""
    path = [np.asarray(p, dtype=np.float64) for p in path]
    # Greedy: from each kept waypoint, the farthest later waypoint in a straight line (a few
    # tries per waypoint, farthest first, then the next one is kept as it is).
    out, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        tries = 0
        while j > i + 1 and tries < GREEDY_TRIES and not checker.motion_valid(path[i], path[j]):
            j -= 1
            tries += 1
        if tries == GREEDY_TRIES:
            j = i + 1
        out.append(path[j])
        i = j
    path = out
    for _ in range(rounds):
        if len(path) < 3:
            break
        cumulative = np.concatenate([[0.0], np.cumsum([np.linalg.norm(b - a) for a, b in zip(path, path[1:])])])
        total = cumulative[-1]
        if total <= 1e-9:
            break
        s1, s2 = np.sort(rng.uniform(0.0, total, 2))
        i1, p1 = _point_at(path, cumulative, s1)
        i2, p2 = _point_at(path, cumulative, s2)
        if i1 == i2:
            continue      # the same segment: already straight
        if checker.motion_valid(p1, p2):
            new = path[:i1 + 1] + [p1, p2] + path[i2 + 1:]
            # Drop points that became collinear duplicates.
            path = [q for k, q in enumerate(new) if k == 0 or np.linalg.norm(q - new[k - 1]) > 1e-9]
    # A last greedy pass over what the random shortcuts made.
    out, i = [path[0]], 0
    while i < len(path) - 1:
        j, tries = len(path) - 1, 0
        while j > i + 1 and tries < GREEDY_TRIES and not checker.motion_valid(path[i], path[j]):
            j, tries = j - 1, tries + 1
        j = i + 1 if tries == GREEDY_TRIES else j
        out.append(path[j])
        i = j
    return out
