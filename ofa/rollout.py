"""Run servo sequences against a SimWorld in this process, with the robot service's own code.

The robot service executes a lockstep servo sequence with ``RobotController.run_servo``; here
the same controller drives a local ``SimWorld`` instead of the sim service. Nothing is
simplified: same IK, same rate limits, same control period — only the bus is gone. Used to
tune and test the demonstrator quickly; ``ofa collect`` drives the real runtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ofa.correction import corrected
from ofa.expert import FPS, Expert, ExpertStep, servo_seeds
from services.robot.controller import RobotController
from services.sim.world import SimWorld
from shared.config import CONTROL_HZ
from shared.errors import OfaError
from shared.geometry import transform_from_pose
from shared.messages import CameraFrame, ServoTarget
from shared.objects.catalog import load_catalog
from shared.pre_manipulation import PreManipulation
from shared.objects.scenes import make_scene, task_spec
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics
from shared.success import SuccessDetector


@dataclass
class LocalRobot:
    world: SimWorld
    kinematics: RobotKinematics = field(default_factory=RobotKinematics)

    def __post_init__(self):
        self.ticks = round(self.world.physics_hz / CONTROL_HZ)
        self.controller = RobotController(self.kinematics, self.ticks / self.world.physics_hz)
        self.controller.hold_q = self.world.joint_state()[0]
        self.seq = 0

    def step(self, q_target: np.ndarray) -> None:
        self.world.set_targets(q_target)
        self.world.step(self.ticks)

    def servo(self, step: ExpertStep, sides) -> None:
        self.seq += 1
        msg = ServoTarget(self.seq, self.world.time, 1.0 / FPS, "palm", list(sides), step.poses[None], step.hands[None],
                          servo_seeds(step))
        self.controller.start_servo(msg, self.world.time)
        last = self.controller.last_target if self.controller.last_target is not None else self.world.joint_state()[0]
        self.controller.run_servo(msg, last, self.step)


def planner_pre_manipulation(planner, world: SimWorld, task: str, T_object: np.ndarray,
                             name: str | None = None) -> PreManipulation:
    """T_m as the planner service would choose it: from this camera view, by collision-free IK.
    ``name``: the instance on the table (None: the task kind's default)."""
    from services.planner.core import ObjectGoal

    spec = task_spec(task)
    obj = load_catalog().get(name or spec.object)
    image = world.render_camera("left")
    q = world.joint_state()[0]
    planner.update_obstacles(CameraFrame("left", 0, world.time, image.rgb, image.depth, image.K, image.T_world_camera), q)
    ranked = planner.rank_candidates(ObjectGoal(T_object, obj.category, obj.name, tuple(spec.hands)), q)
    reachable = [c for c in ranked if c.reachable]
    if not reachable:
        raise ValueError(f"the planner finds no reachable pre-manipulation pose: {ranked[0].reason}")
    return reachable[0].pose


def planner_paths(planner, object_name: str, T_object: np.ndarray):
    """The demonstrator's fallback arrival (``ofa.expert.CollisionFreePath``) from a local
    Planner: its collision-free path for one arm to a joint goal, in the world it last saw with
    the object's model in it."""
    from services.planner.core import JointGoal, PlanningError

    def path(side: str, q_start: np.ndarray, q_goal: np.ndarray) -> np.ndarray:
        try:
            return np.array(planner.plan(JointGoal({side: q_goal}, object_name, T_object), q_start).path)
        except PlanningError as exc:
            raise ValueError(exc.message) from exc

    return path


def perceived_pose(perception, world: SimWorld, name: str) -> np.ndarray:
    """Perception's estimate (4x4, world) of the instance ``name`` in the head camera's view now."""
    image = world.render_camera("left")
    frame = CameraFrame("left", 0, world.time, image.rgb, image.depth, image.K, image.T_world_camera)
    try:
        return perception.pose(frame, name, joints=world.joint_state()[0], instance=True).T_world_object
    except OfaError as exc:
        raise ValueError(f"perception: {exc.message}") from exc


def run_expert_episode(world: SimWorld, task: str, seed: int, split: str = "in", placement=None,
                       on_step=None, planner=None, programs=None, perception=None) -> dict:
    """Reset, plan and execute one demonstration; returns success and what happened. With a
    ``planner`` (services.planner.core.Planner), T_m is the planner's choice, as in ``ofa
    collect`` and at run time; with ``perception`` too (services.perception.core.Perception),
    the planner chooses it from perception's estimate, and the demonstrator corrects towards the
    true object from T_m on (``ofa.correction``), as ``ofa collect`` does. ``programs``
    overrides the demonstrator's (ofa/data/expert.json)."""
    scene = make_scene(task, split, seed, placement)
    world.reset(scene)
    robot = LocalRobot(world)
    rng = np.random.default_rng([seed, 0xE4])
    expert = Expert(task, rng, programs, obj=scene.target.name)
    gt = world.object_poses()[expert.object.name]
    T_object = transform_from_pose(gt["position"], gt["quaternion_xyzw"])
    T_seen = T_object if perception is None else perceived_pose(perception, world, expert.object.name)
    pm = planner_pre_manipulation(planner, world, task, T_seen, expert.object.name) if planner is not None else None
    if pm is not None and perception is not None:
        pm = corrected(pm, T_seen, T_object, expert.object.symmetry)
    paths = planner_paths(planner, expert.object.name, T_seen) if planner is not None else None
    steps, pm = expert.plan(T_object, world.joint_state()[0], robot.kinematics, pm, paths)
    detector = SuccessDetector.for_task(task, gt["position"], gt["quaternion_xyzw"], expert.object.name)
    status = None
    for k, step in enumerate(steps):
        if on_step:
            on_step(k, step, robot)
        robot.servo(step, pm.sides)
        obj = world.object_poses()[expert.object.name]
        status = detector.update(world.time, obj["position"], obj["quaternion_xyzw"])
    return {"task": task, "seed": seed, "object": expert.object.name, "success": status.success, "status": status.to_json(),
            "estimate_error_mm": round(1000 * float(np.linalg.norm(T_seen[:3, 3] - T_object[:3, 3])), 2),
            "steps": len(steps), "pre_manipulation": pm.name, "turn_deg": round(float(np.degrees(pm.turn)), 3), "ik_error": robot.controller.last_error,
            "sides": list(pm.sides), "hands": task_spec(task).hands}


def expert_trials(task: str, episodes: int, seed: int = 0, split: str = "in", programs=None, on_episode=None) -> list[dict]:
    """The demonstrator's success on ``episodes`` seeded placements, in this process, as ``ofa
    collect`` records them: T_m the planner's, from perception's estimate; the demonstrator
    correcting towards the true object (``ofa expert``): the quick check while tuning
    ``ofa/data/expert.json`` and ``shared/objects/pre_manipulation.json``. An episode the
    perception, the planner or the demonstrator cannot start counts as a failure with its
    reason, never as skipped."""
    from services.perception.core import Perception
    from services.planner.core import Planner

    world, planner, perception, out = SimWorld(), Planner(), Perception(), []
    try:
        for s in range(seed, seed + episodes):
            try:
                result = run_expert_episode(world, task, s, split, planner=planner, programs=programs,
                                            perception=perception)
            except ValueError as exc:  # no reachable T_m, no IK for the demonstrator's path
                result = {"task": task, "seed": s, "success": False, "error": str(exc)}
            out.append(result)
            if on_episode:
                on_episode(result)
    finally:
        world.close()
    return out
