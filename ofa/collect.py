"""``ofa collect``: demonstrations recorded through the runtime into a LeRobot v3.0 dataset.

    ofa collect grasp_cup --episodes 30 --out data/grasp_cup [--seed 0] [--split in]

brings up the sim (lockstep, head-left camera), the robot service, perception and the planner on
a private router, then for every attempt: resets the scene (seeded); estimates the object's pose
with perception and lets the planner choose T_m from that estimate, exactly as at run time
(errors included: the sensor's noise, the camera's calibration error); lets the scripted expert
(``ofa.expert``) arrive at that T_m and, like a teleoperator who sees the real object, grasp the
object where it truly is (``ofa.correction``), streaming servo targets to the robot service
exactly as a policy would; and records what the runtime publishes — camera frames, robot states, and the servo commands — with a
:class:`Recorder` that only listens on the bus. Successful episodes are saved; failed attempts
are reported and discarded (``--keep-failures`` keeps them, flagged ``success: false``). The
dataset is written episode by episode, so an interrupted collection keeps every finished
episode and the next run resumes after it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deploy.graph import DEMONSTRATOR_IDENTITY, ServiceSpec
from ofa.correction import corrected
from ofa.expert import FPS, Expert, servo_seeds
from ofa.runtime import lockstep_runtime
from shared.bus import Bus
from shared.errors import OfaError
from shared.geometry import pose_from_transform, transform_from_pose
from shared.messages import ServoTarget
from shared.observer import Observer, ObserverTimeout
from shared.objects.scenes import COLLECT_SPLITS, target_name, task_spec
from shared.pre_manipulation import PreManipulation
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics
from shared.success import SuccessDetector

COLLECT_GRAPH = (   # run as a lockstep runtime (ofa.runtime): the sim in lockstep, the left camera only
    ServiceSpec("router", "router"),
    ServiceSpec("sim", "service", "services.sim.node", depends_on=("router",)),
    ServiceSpec("robot", "service", "services.robot.node", depends_on=("sim",)),
    ServiceSpec("perception", "service", "services.perception.node", depends_on=("sim",)),
    ServiceSpec("planner", "service", "services.planner.node", depends_on=("robot",)),
)
WAIT_S = 30.0


class Recorder(Observer):
    """Listens to the runtime: camera frames and robot states (matched by stamp, see
    ``shared.observer``) and every servo command on ``robot/servo`` — the recorded actions."""

    def __init__(self, bus: Bus):
        super().__init__(bus)
        self.commands: list[ServoTarget] = []
        bus.subscribe(bus.keys.robot_servo, self._on_command, decode=ServoTarget, keep_last=8)

    def _on_command(self, cmd: ServoTarget, _key: str) -> None:
        with self.changed:
            self.commands.append(cmd)
            self.changed.notify_all()

    def clear(self) -> None:
        super().clear()
        with self.changed:
            self.commands.clear()

    def command(self, seq: int) -> ServoTarget:
        self.wait_for(lambda: any(c.seq == seq for c in self.commands), f"servo command {seq} on the bus")
        with self.changed:
            return next(c for c in self.commands if c.seq == seq)


def _rows(poses: dict) -> np.ndarray:
    return np.array([np.concatenate(pose_from_transform(poses[s])) for s in d.SIDES])


def planner_paths(bus: Bus, object_name: str, pose: dict):
    """The demonstrator's fallback arrival (``ofa.expert.CollisionFreePath``) from the planner
    service: a collision-free path for one arm to a joint goal, in the world its camera sees
    with the object's model (at ``pose``) in it."""
    def path(side: str, q_start: np.ndarray, q_goal: np.ndarray) -> np.ndarray:
        request = {"joints": {side: [float(v) for v in q_goal]}, "start": [float(v) for v in q_start],
                   "object": object_name, "position": pose["position"], "quaternion_xyzw": pose["quaternion_xyzw"]}
        try:
            return np.array(bus.query(bus.keys.planner_plan, request, timeout=WAIT_S).position)
        except OfaError as exc:
            raise ValueError(exc.message) from exc

    return path


def _planner_camera(bus: Bus) -> dict:
    health = bus.query(bus.keys.health("planner"), timeout=5.0)
    return {"frames": int(health["frames"]), "frame_stamp": health.get("frame_stamp")}


def _wait_for_planner_frame(bus: Bus, frames_before: int, timeout_s: float = WAIT_S) -> None:
    """Wait until the planner holds the camera frame of the reset (stamp 0): without it the
    planner would refuse (no frame yet) or build its obstacles from the previous scene."""
    deadline = time.monotonic() + timeout_s
    while True:
        camera = _planner_camera(bus)
        if camera["frames"] > frames_before and camera["frame_stamp"] == 0.0:
            return
        if time.monotonic() > deadline:
            raise ObserverTimeout(f"the planner has not received the camera frame of the reset in {timeout_s:.0f} s "
                                  f"(frames {camera['frames']}, newest stamp {camera['frame_stamp']})")
        time.sleep(0.02)


def _estimate_at_reset(bus: Bus, name: str, timeout_s: float = WAIT_S) -> dict:
    """Perception's pose of ``name`` in the camera frame of the reset (stamp 0): a frame of the
    scene before may still be the newest it holds for a moment."""
    deadline = time.monotonic() + timeout_s
    while True:
        seen = bus.query(bus.keys.perception_pose, {"object": name, "instance": True}, timeout=WAIT_S)
        if seen["stamp"] == 0.0:
            return seen
        if time.monotonic() > deadline:
            raise ObserverTimeout(f"perception has not seen the camera frame of the reset in {timeout_s:.0f} s "
                                  f"(its newest is of {seen['stamp']} s)")
        time.sleep(0.02)


def record_episode(bus: Bus, recorder: Recorder, writer, task: str, seed: int, split: str, kin: RobotKinematics,
                   seq_base: int, keep_failures: bool) -> dict:
    """One attempt: reset, plan, stream, record; saves the episode when it succeeded."""
    spec = task_spec(task)
    recorder.clear()
    planner_frames = _planner_camera(bus)["frames"]
    if split not in COLLECT_SPLITS:  # the instance split's object is held out of every demonstration
        raise ValueError(f"demonstrations are collected in {', '.join(COLLECT_SPLITS)}, never in {split!r}")
    scene = bus.query(bus.keys.sim_reset, {"task": task, "split": split, "seed": seed}, timeout=WAIT_S)
    bus.query(bus.keys.robot_hold, {}, timeout=WAIT_S)
    ground_truth = bus.query(bus.keys.sim_ground_truth, timeout=WAIT_S)
    name = target_name(ground_truth, spec.object)                    # the instance on the table
    truth = ground_truth["objects"][name]
    detector = SuccessDetector.for_task(task, truth["position"], truth["quaternion_xyzw"], name)
    T_object = transform_from_pose(truth["position"], truth["quaternion_xyzw"])
    recorder.wait_for(lambda: recorder.latest_state is not None and recorder.latest_state.stamp == 0.0,
                      "the robot state after the reset")
    _wait_for_planner_frame(bus, planner_frames)
    expert = Expert(task, np.random.default_rng([seed, 0xE4]), obj=name)
    # T_m as the pipeline chooses it at run time: the planner's, from perception's estimate
    seen = _estimate_at_reset(bus, name)
    estimate = {"position": seen["position"], "quaternion_xyzw": seen["quaternion_xyzw"]}
    T_estimate = transform_from_pose(estimate["position"], estimate["quaternion_xyzw"])
    reply = bus.query(bus.keys.planner_pre_manipulation, {"object": name, "task": task, **estimate}, timeout=WAIT_S)
    reachable = [c for c in reply["candidates"] if c.get("reachable")]
    if not reachable:
        raise ValueError(f"the planner finds no reachable pre-manipulation pose: {reply['candidates'][0].get('reason')}")
    # the demonstrator grasps the object where it is: from T_m on, it corrects the estimate's error
    pm_planned = corrected(PreManipulation.from_json(reachable[0]), T_estimate, T_object, expert.object.symmetry)
    steps, pm = expert.plan(T_object, np.array(recorder.latest_state.position), kin, pm_planned,
                            planner_paths(bus, name, estimate))
    start_palms = {s: transform_from_pose(recorder.latest_state.palm_poses[i, :3], recorder.latest_state.palm_poses[i, 3:])
                   for i, s in enumerate(d.SIDES)}
    pre_manipulation = _rows({s: pm.poses.get(s, start_palms[s]) for s in d.SIDES})
    t, status = 0.0, None
    for k, step in enumerate(steps):
        frame, state = recorder.at(t)
        seq = seq_base + k
        bus.put(bus.keys.robot_servo, ServoTarget(seq, t, 1.0 / FPS, "palm", list(pm.sides), step.poses[None],
                                                  step.hands[None], servo_seeds(step)))
        command = recorder.command(seq)  # the action is what went out on the bus
        action = np.concatenate([command.poses[0], command.hands[0]], axis=1).astype(np.float32)
        writer.add_frame({
            "observation.images.head_left": np.asarray(frame.rgb),
            "observation.state": np.asarray(state.position, dtype=np.float32),
            "observation.palm_pose": np.asarray(state.palm_poses, dtype=np.float32),
            "observation.camera_intrinsics": np.asarray(frame.K, dtype=np.float32),
            "observation.camera_pose": np.asarray(frame.T_world_camera, dtype=np.float32),
            "action": action,
            "pre_manipulation_pose": pre_manipulation.astype(np.float32),
            "phase": np.int64(step.phase),
            "object_pose": np.array(truth["position"] + truth["quaternion_xyzw"], dtype=np.float32),
        })
        after = recorder.wait_servo_done(seq)
        if after.mode in ("holding", "estop"):
            reason = bus.query(bus.keys.health("robot"), timeout=5.0).get("last_error")
            raise ValueError(f"the robot refused servo step {seq}: {reason}")
        t = after.stamp
        truth = bus.query(bus.keys.sim_ground_truth, timeout=WAIT_S)["objects"][name]
        status = detector.update(t, truth["position"], truth["quaternion_xyzw"])
    meta = {"seed": seed, "split": split, "twin_revision": scene["twin_revision"],
            "success": bool(status.success), "object": name,
            "sides": list(pm.sides), "pre_manipulation": pm.name, "lift_height": round(status.height, 4),
            "held_for_s": round(status.held_for, 3),
            # how far perception's estimate (and so T_m) was off: what the demonstrator corrected
            "estimate_error_mm": round(1000 * float(np.linalg.norm(T_estimate[:3, 3] - T_object[:3, 3])), 2)}
    if status.success or keep_failures:
        writer.save_episode(spec.instruction, meta)
    else:
        writer.discard_episode()
    return meta


def collect(task: str, episodes: int, out: Path, seed: int = 0, split: str = "in", keep_failures: bool = False,
            max_attempts: int | None = None, runs_root: Path = Path("runs"), progress: bool = True) -> dict:
    from services.policy.dataset import INFO_PATH, Dataset, DatasetWriter

    task_spec(task)  # unknown task -> a clear error before anything starts
    previous = Dataset(out).episodes if (Path(out) / INFO_PATH).is_file() else []
    done = sum(1 for e in previous if e.get("success"))
    next_seed = max([seed - 1, *(e["seed"] for e in previous)]) + 1  # resume after the last saved attempt
    writer = DatasetWriter(Path(out), fps=FPS, resume=True)
    max_attempts = max_attempts or 2 * episodes + 5
    results, attempts, t0 = [], 0, time.monotonic()
    kin = RobotKinematics()
    try:
        with lockstep_runtime("collect", runs_root, COLLECT_GRAPH, identity=DEMONSTRATOR_IDENTITY) as launcher:
            recorder = Recorder(launcher.bus)
            bar = tqdm(total=episodes, initial=min(done, episodes), desc=f"collect {task}", unit="ep",
                       disable=not progress)
            while done < episodes and attempts < max_attempts:
                attempts += 1
                try:
                    meta = record_episode(launcher.bus, recorder, writer, task, next_seed, split, kin,
                                          seq_base=attempts * 100_000, keep_failures=keep_failures)
                except (OfaError, ObserverTimeout, ValueError) as exc:
                    writer.discard_episode()
                    meta = {"seed": next_seed, "success": False, "error": str(exc)}
                results.append(meta)
                done += bool(meta.get("success"))
                bar.update(bool(meta.get("success")))
                tqdm.write(f"  seed {next_seed}: {'success' if meta.get('success') else 'FAILED'} "
                           f"{meta.get('error') or 'lifted %.3f m, held %.1f s' % (meta['lift_height'], meta['held_for_s'])}",
                           file=sys.stderr)   # stdout is the result's (ofa collect --json)
                next_seed += 1
            bar.close()
    finally:
        writer.close()
    elapsed = time.monotonic() - t0
    successes = sum(bool(r.get("success")) for r in results)
    return {"task": task, "episodes": done, "attempts": len(results), "successes": successes,
            "success_rate": successes / max(1, len(results)), "seconds": elapsed,
            "episodes_per_minute": successes / elapsed * 60 if elapsed else 0.0, "attempt_log": results}
