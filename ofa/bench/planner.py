"""``ofa bench planner``: the planner on random reachable targets in the task scenes, side by
side with plain OMPL RRTConnect on the same problems.

A problem: a task (the seven of the paper, in turn), a split (`in`, `position`, `background`;
the background split has 1-3 distractors), a scene seed, and a start configuration (the
initial pose, or a random collision-free one with the palm(s) over the table: the end of an
earlier motion). The sim renders the head camera with the robot at its initial pose (as the
supervisor observes the scene); the planner builds its world from that frame (the robot's own
points removed with those joints) and is asked, from the problem's start, for the task
object's pre-manipulation pose at its true pose (this measures planning, not perception). A
single frame cannot show what a hand hovering over the table hides under it; observing from
the initial pose keeps the objects in view.

A problem counts when its target is **reachable**: some candidate has a collision-free IK
solution, found by a thorough search (every variant, 40 random IK seeds) that is not timed.

- **planner**: `Planner.plan` (candidates, collision-free IK, straight/approach/RRTConnect
  path, shortcutting, spline + toppra, checks), timed end to end from the object pose.
- **plain RRTConnect**: OMPL RRTConnect from the same start to the same goal configuration
  (the planner's, or the thorough search's when the planner failed), OMPL's discrete motion
  validator at an equally fine resolution calling the same single-state check, no
  shortcutting, no smoothing, no time parameterisation; timed for the RRT alone. Its duration
  is what the robot needs to run its polyline stopping at every waypoint (time-optimal
  trapezoids under the same limits).

Every returned trajectory is then checked **independently in PyBullet**: the robot (with
self-collision, parents excluded) and the scene's real objects and table, at joint steps of at
most 0.01 rad; a penetration deeper than 0.5 mm counts as a collision. Velocities and
accelerations (finite differences of the sampled velocities) are checked against the limits.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass

import numpy as np
import pybullet as p

from services.planner.camera import Frame
from services.planner.collision import Environment
from services.planner.config import PlannerConfig
from services.planner.core import ObjectGoal, Planner, PlanningError
from services.planner.motion import path_length, plain_rrt_connect
from services.planner.timing import stop_at_corners
from services.sim import scene_loader
from services.sim.world import SimWorld
from shared.geometry import transform_from_pose
from shared.objects.catalog import load_catalog
from shared.objects.scenes import Scene, make_scene, task_spec, tasks
from shared.robot import description as d
from shared.robot.kinematics import IKOptions, RobotKinematics
from shared.robot.urdf import URDF_PATH

PENETRATION = 5e-4          # m: deeper contacts are collisions (PyBullet reports touching at ~0)
CHECK_STEP = 0.01           # rad: largest joint change between two checked states


# --- the independent check ---------------------------------------------------------------------


class PyBulletVerifier:
    """An independent collision check in PyBullet: the URDF (self-collision on, parent/child
    pairs excluded) and a scene's table and objects, in a physics client of its own."""

    def __init__(self, scene: Scene | None = None):
        self.client = p.connect(p.DIRECT)
        flags = p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        self.robot = p.loadURDF(str(URDF_PATH), useFixedBase=True, flags=flags, physicsClientId=self.client)
        infos = [p.getJointInfo(self.robot, i, physicsClientId=self.client)
                 for i in range(p.getNumJoints(self.robot, physicsClientId=self.client))]
        self.joint_ids = {info[1].decode(): info[0] for info in infos}
        self.link_names = {info[0]: info[12].decode() for info in infos}
        self.link_names[-1] = "base_link"
        self.parent = {info[0]: info[16] for info in infos}
        self.bodies: dict[str, int] = {}
        self.extra: list[int] = []
        if scene is not None:
            self.bodies = scene_loader.load_scene(self.client, scene)
        self._names = {v: k for k, v in self.bodies.items()}

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def add_box(self, centre, half_extents) -> None:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=self.client)
        body = p.createMultiBody(0, shape, basePosition=list(centre), physicsClientId=self.client)
        self.extra.append(body)
        self._names[body] = "box obstacle"

    def set_configuration(self, q) -> None:
        positions = RobotKinematics.all_joint_positions(q)
        ids = [self.joint_ids[n] for n in positions]
        p.resetJointStatesMultiDof(self.robot, ids, [[v] for v in positions.values()], physicsClientId=self.client)

    def _adjacent(self, a: int, b: int) -> bool:
        return self.parent.get(a) == b or self.parent.get(b) == a

    def contacts(self, q) -> list[str]:
        """Penetrations at one canonical configuration, as "link vs thing (depth mm)"."""
        self.set_configuration(q)
        p.performCollisionDetection(physicsClientId=self.client)
        out = []
        for c in p.getContactPoints(bodyA=self.robot, physicsClientId=self.client):
            if c[8] > -PENETRATION:
                continue
            a_link, other, b_link = c[3], c[2], c[4]
            if other == self.robot:
                if self._adjacent(a_link, b_link):
                    continue
                what = self.link_names[b_link]
            else:
                what = self._names.get(other, f"body {other}")
            out.append(f"{self.link_names[a_link]} vs {what} ({-c[8] * 1000:.1f} mm)")
        return out

    def check_positions(self, joints: list[str], positions: np.ndarray, q_full) -> list[str]:
        """Contacts along a joint-space polyline (rows of `positions` for `joints`), checked at
        steps of at most CHECK_STEP rad; [] when it is clear."""
        index = np.array([d.joint_index(j) for j in joints])
        q = np.array(q_full, dtype=np.float64)
        rows = [positions[0]]
        for a, b in zip(positions, positions[1:]):
            n = max(1, int(math.ceil(np.max(np.abs(b - a)) / CHECK_STEP)))
            rows += [a + (b - a) * t for t in np.arange(1, n + 1) / n]
        for row in rows:
            q[index] = row
            found = self.contacts(q)
            if found:
                return found
        return []


def limit_violations(joints: list[str], time_s: np.ndarray, velocity: np.ndarray, tolerance: float = 1e-3) -> list[str]:
    """Velocities above the joint limits and accelerations (finite differences of the sampled
    velocities) above the acceleration limits, by more than `tolerance` (relative)."""
    index = np.array([d.joint_index(j) for j in joints])
    vmax, amax = d.VELOCITY_LIMIT[index], d.ACCELERATION_LIMIT[index]
    out = []
    v_ratio = np.abs(velocity) / vmax
    if np.max(v_ratio) > 1 + tolerance:
        i, j = np.unravel_index(np.argmax(v_ratio), v_ratio.shape)
        out.append(f"{joints[j]} velocity {velocity[i, j]:.3f} rad/s > {vmax[j]:.3f} at t = {time_s[i]:.3f} s")
    if len(time_s) > 1:
        acceleration = np.diff(velocity, axis=0) / np.diff(time_s)[:, None]
        a_ratio = np.abs(acceleration) / amax
        if np.max(a_ratio) > 1 + tolerance:
            i, j = np.unravel_index(np.argmax(a_ratio), a_ratio.shape)
            out.append(f"{joints[j]} acceleration {acceleration[i, j]:.3f} rad/s² > {amax[j]:.3f} at t = {time_s[i]:.3f} s")
    return out


# --- problems ----------------------------------------------------------------------------------


@dataclass
class Problem:
    index: int
    task: str
    split: str
    seed: int
    start_kind: str              # "initial" | "random"
    scene: Scene
    start: np.ndarray
    goal: ObjectGoal


def random_start(kin: RobotKinematics, planner: Planner, sides, rng: np.random.Generator,
                 scene: Scene) -> np.ndarray | None:
    """A configuration with each moving palm somewhere over the table, from IK of a random
    palm pose (the end of some earlier motion), clear of the table, the robot and the scene's
    objects (their models at their poses) by the planner's clearances."""
    q = d.initial_configuration()
    points = [planner.object_points(o.name, transform_from_pose(o.position, o.quat_xyzw)) for o in scene.objects]
    env = Environment(object_points=np.concatenate(points), object_name="scene object")
    for _ in range(30):
        ok = True
        for side in sides:
            sign = 1.0 if side == "left" else -1.0
            position = [rng.uniform(0.33, 0.6), sign * rng.uniform(0.05, 0.35), rng.uniform(0.86, 1.05)]
            yaw = rng.uniform(-math.pi, math.pi)
            tilt = rng.uniform(0.0, 0.6)
            R = _rotation(yaw, tilt)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, position
            result = kin.solve_ik_multi_seed(side, T, q, options=IKOptions(limit_margin=0.1), random_seeds=6,
                                             rng=int(rng.integers(1 << 31)))
            if not result.success:
                ok = False
                break
            q = result.q
        if not ok:
            continue
        checker = planner.checker(env, sides, q)
        if not checker.explain(q[checker.arm_index]):
            return q
    return None


def _rotation(yaw: float, tilt: float) -> np.ndarray:
    """Palm down (normal -z) turned by yaw about z, then tilted about its fingers."""
    c, s = math.cos(yaw), math.sin(yaw)
    fingers = np.array([c, s, 0.0])
    normal = np.array([0.0, 0.0, -1.0])
    side = np.cross(normal, fingers)
    normal = math.cos(tilt) * normal + math.sin(tilt) * side
    return np.column_stack([fingers, np.cross(normal, fingers), normal])


def make_problems(count: int, seed: int, planner: Planner) -> list[Problem]:
    rng = np.random.default_rng(seed)
    catalog = load_catalog()
    names = list(tasks())
    kin = planner.kin
    problems = []
    for i in range(count):
        task = names[i % len(names)]
        split = ("in", "position", "background")[int(rng.integers(3))]
        scene_seed = int(rng.integers(1_000_000))
        scene = make_scene(task, split, scene_seed)
        hands = task_spec(task).hands
        start, kind = d.initial_configuration(), "initial"
        if rng.random() < 0.5:
            random = random_start(kin, planner, hands, rng, scene)
            if random is not None:
                start, kind = random, "random"
        target = scene.target
        obj = catalog.get(target.name)
        goal = ObjectGoal(transform_from_pose(target.position, target.quat_xyzw), obj.category, obj.name, hands)
        problems.append(Problem(i, task, split, scene_seed, kind, scene, start, goal))
    return problems


# --- the run -----------------------------------------------------------------------------------


def _ms(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None}
    s = sorted(values)
    return {"median": round(statistics.median(s), 2), "p95": round(s[min(len(s) - 1, int(math.ceil(0.95 * len(s))) - 1)], 2)}


def _stats(values: list[float], digits: int = 3) -> dict:
    if not values:
        return {"median": None, "mean": None}
    return {"median": round(statistics.median(values), digits), "mean": round(statistics.fmean(values), digits)}


def bench_planner(problems: int = 100, seed: int = 0, verify: bool = True) -> dict:
    """Run the benchmark; returns the figures and a printable "report"."""
    config = PlannerConfig()
    planner = Planner(config)
    planner.warm_up()
    thorough = Planner(PlannerConfig(ik_random_seeds=40, variants_per_candidate=72, ik_solutions=1),
                       robot=planner.robot)
    world = SimWorld()
    rows = []
    started = time.perf_counter()
    for problem in make_problems(problems, seed, planner):
        world.reset(problem.scene)              # observed with the robot at its initial pose
        image = world.render_camera("left")
        t0 = time.perf_counter()
        planner.update_obstacles(Frame(image.depth, image.K, image.T_world_camera), d.initial_configuration())
        world_ms = (time.perf_counter() - t0) * 1e3
        thorough.set_obstacles(planner.obstacles)
        row = {"index": problem.index, "task": problem.task, "split": problem.split, "seed": problem.seed,
               "start": problem.start_kind, "world_ms": world_ms}
        ranked = thorough.rank_candidates(problem.goal, problem.start)
        reachable = [c for c in ranked if c.reachable]
        row["reachable"] = bool(reachable)
        if not reachable:
            row["why_unreachable"] = ranked[0].reason[:160] if ranked else "no candidate"
            rows.append(row)
            continue
        start_arm = problem.start[np.concatenate([np.r_[d.arm_slice(s)] for s in reachable[0].pose.sides])]
        if not planner.checker(planner.environment(problem.goal.name, problem.goal.T_object),
                               reachable[0].pose.sides, problem.start).states_valid(start_arm[None]):
            row["reachable"] = False      # a camera voxel the models did not have (rare)
            row["why_unreachable"] = "the start is within a clearance of a camera obstacle"
            rows.append(row)
            continue
        # --- the planner
        t0 = time.perf_counter()
        try:
            result = planner.plan(problem.goal, problem.start)
            row["ok"] = True
        except PlanningError as error:
            result = None
            row.update(ok=False, error=error.code, message=error.message[:200])
        row["plan_ms"] = (time.perf_counter() - t0) * 1e3
        goal_q = reachable[0].solutions[0].q
        sides = reachable[0].pose.sides
        if result is not None:
            s = result.summary
            goal_q, sides = result.path[-1], result.sides
            row.update(planner=s["planner"], duration_s=s["duration_s"], path_rad=s["path_length_rad"],
                       palm_m=sum(s["palm_path_length_m"].values()), candidate=s.get("pre_manipulation", {}).get("name"),
                       stages=s["planning_ms"], timing=s["timing"])
            if verify:
                verifier = PyBulletVerifier(problem.scene)
                row["contacts"] = verifier.check_positions(result.joints, result.trajectory.position, problem.start)
                verifier.close()
                row["limits"] = limit_violations(result.joints, result.trajectory.time, result.trajectory.velocity)
        # --- plain OMPL RRTConnect to the same goal configuration
        env = planner.environment(problem.goal.name, problem.goal.T_object)
        checker = planner.checker(env, sides, problem.start)
        start = problem.start[checker.arm_index]
        t0 = time.perf_counter()
        path, info = plain_rrt_connect(checker, start, goal_q, config.rrt_time_limit_s * config.rrt_attempts,
                                       config.rrt_range)
        row["rrt_ms"] = (time.perf_counter() - t0) * 1e3
        row["rrt_ok"] = path is not None
        if path is not None:
            index = checker.arm_index
            vlim, alim = d.VELOCITY_LIMIT[index], d.ACCELERATION_LIMIT[index]
            row["rrt_path_rad"] = path_length(path)
            row["rrt_waypoints"] = len(path)
            row["rrt_duration_s"] = stop_at_corners(path, vlim, alim, config.sample_dt).duration
            joints = [n for s_ in sides for n in d.arm_joint_names(s_)]
            row["rrt_palm_m"] = _palm_length(planner.kin, problem.start, sides, path)
            if verify:
                verifier = PyBulletVerifier(problem.scene)
                row["rrt_contacts"] = verifier.check_positions(joints, np.array(path), problem.start)
                verifier.close()
        rows.append(row)
    world.close()
    return _summarise(rows, problems, seed, time.perf_counter() - started)


def _palm_length(kin, q_start, sides, path) -> float:
    total, last = 0.0, None
    for row in path:
        q = np.array(q_start)
        for i, s in enumerate(sides):
            q[d.arm_slice(s)] = row[6 * i:6 * i + 6]
        points = np.concatenate([kin.frame_pose(q, d.palm_frame(s))[:3, 3] for s in sides])
        if last is not None:
            total += float(np.sum(np.linalg.norm((points - last).reshape(-1, 3), axis=1)))
        last = points
    return total


def _summarise(rows: list[dict], problems: int, seed: int, elapsed: float) -> dict:
    reach = [r for r in rows if r["reachable"]]
    ours = [r for r in reach if r.get("ok")]
    rrt = [r for r in reach if r.get("rrt_ok")]
    both = [r for r in reach if r.get("ok") and r.get("rrt_ok")]
    colliding = [r for r in ours if r.get("contacts")]
    rrt_colliding = [r for r in rrt if r.get("rrt_contacts")]
    over_limits = [r for r in ours if r.get("limits")]
    by_planner = {}
    for r in ours:
        by_planner[r["planner"]] = by_planner.get(r["planner"], 0) + 1
    result = {
        "problems": problems, "seed": seed, "reachable": len(reach), "unreachable": problems - len(reach),
        "planner": {
            "success_rate": len(ours) / len(reach) if reach else None, "successes": len(ours),
            "plan_ms": _ms([r["plan_ms"] for r in ours]),
            "path_rad": _stats([r["path_rad"] for r in ours]), "palm_path_m": _stats([r["palm_m"] for r in ours]),
            "duration_s": _stats([r["duration_s"] for r in ours]),
            "in_collision": len(colliding), "over_limits": len(over_limits), "by_path": by_planner,
            "stages_ms": {k: _ms([r["stages"][k] for r in ours]) for k in ("goal_ms", "path_ms", "shortcut_ms", "timing_ms")},
        },
        "plain_rrt_connect": {
            "success_rate": len(rrt) / len(reach) if reach else None, "successes": len(rrt),
            "plan_ms": _ms([r["rrt_ms"] for r in rrt]),
            "path_rad": _stats([r["rrt_path_rad"] for r in rrt]), "palm_path_m": _stats([r["rrt_palm_m"] for r in rrt]),
            "duration_s": _stats([r["rrt_duration_s"] for r in rrt]), "in_collision": len(rrt_colliding),
            "waypoints": _stats([r["rrt_waypoints"] for r in rrt], 1),
        },
        "same_problems": {
            "count": len(both),
            "planner_duration_s": _stats([r["duration_s"] for r in both]),
            "rrt_duration_s": _stats([r["rrt_duration_s"] for r in both]),
            "planner_path_rad": _stats([r["path_rad"] for r in both]),
            "rrt_path_rad": _stats([r["rrt_path_rad"] for r in both]),
        },
        "world_update_ms": _ms([r["world_ms"] for r in rows]),
        "failures": [{k: r.get(k) for k in ("index", "task", "split", "seed", "start", "error", "message")}
                     for r in reach if not r.get("ok")],
        "collisions": [{k: r.get(k) for k in ("index", "task", "split", "seed", "contacts")} for r in colliding],
        "elapsed_s": round(elapsed, 1),
    }
    result["report"] = _report(result)
    return result


def _report(r: dict) -> str:
    ours, rrt, same = r["planner"], r["plain_rrt_connect"], r["same_problems"]

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f} %"

    def fmt(d_, key="median"):
        v = d_[key]
        return "n/a" if v is None else f"{v:g}"

    lines = [
        f"ofa bench planner: {r['problems']} problems (seed {r['seed']}), {r['reachable']} reachable, "
        f"{r['unreachable']} not (no collision-free IK for any candidate); {r['elapsed_s']} s",
        f"world from the camera frame: median {fmt(r['world_update_ms'])} ms, p95 {fmt(r['world_update_ms'], 'p95')} ms",
        "",
        f"{'':28}{'planner':>20}{'plain RRTConnect':>20}",
        f"{'success (reachable)':28}{pct(ours['success_rate']):>20}{pct(rrt['success_rate']):>20}",
        f"{'plan time median (ms)':28}{fmt(ours['plan_ms']):>20}{fmt(rrt['plan_ms']):>20}",
        f"{'plan time p95 (ms)':28}{fmt(ours['plan_ms'], 'p95'):>20}{fmt(rrt['plan_ms'], 'p95'):>20}",
        f"{'path length median (rad)':28}{fmt(ours['path_rad']):>20}{fmt(rrt['path_rad']):>20}",
        f"{'palm path median (m)':28}{fmt(ours['palm_path_m']):>20}{fmt(rrt['palm_path_m']):>20}",
        f"{'duration median (s)':28}{fmt(ours['duration_s']):>20}{fmt(rrt['duration_s']):>20}",
        f"{'in collision (PyBullet)':28}{ours['in_collision']:>20}{rrt['in_collision']:>20}",
        f"{'over the limits':28}{ours['over_limits']:>20}{'(no timing)':>20}",
        "",
        f"planner time covers candidates + IK + path + smoothing + toppra + checks; RRTConnect time "
        f"is its solve alone, to the planner's goal configuration.",
        f"planner paths: {ours['by_path']}; stages (median ms): "
        + ", ".join(f"{k[:-3]} {v['median']}" for k, v in ours["stages_ms"].items()),
        f"on the {same['count']} problems both solved: duration {fmt(same['planner_duration_s'])} s vs "
        f"{fmt(same['rrt_duration_s'])} s, path {fmt(same['planner_path_rad'])} rad vs {fmt(same['rrt_path_rad'])} rad",
    ]
    for failure in r["failures"][:10]:
        lines.append(f"  failed: #{failure['index']} {failure['task']}/{failure['split']}/{failure['seed']} "
                     f"({failure['start']} start): {failure['error']}: {failure['message']}")
    for hit in r["collisions"][:10]:
        lines.append(f"  COLLISION: #{hit['index']} {hit['task']}/{hit['split']}/{hit['seed']}: {hit['contacts'][:2]}")
    return "\n".join(lines)
