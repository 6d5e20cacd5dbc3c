"""The policy service: trained checkpoints, one per task, closing the loop on the robot.

- ``policy/run`` (JSON ``{"task", "object", "pre_manipulation": {"poses": {side: pose}}``,
  optional ``"max_duration_s"``, ``"selector"``, ``"n_action_steps"``) runs the closed loop of
  :mod:`services.policy.runner` with the checkpoint of the request's task and replies with a
  summary; one run at a time. A task with no checkpoint is refused (``no_policy``), naming the
  commands that train one. Where the pre-manipulation names a ``"hand_shape"`` (6 finger
  positions, as the planner's candidates do for some categories), a policy that starts from
  T_m first takes it there.
- ``policy/abort`` stops a run (the robot holds);
- ``policy/tasks`` lists the tasks with a policy: ``{task: {"checkpoint", "method", "start",
  "trained_on", "twin_revision", "source"}}`` (see :mod:`services.policy.registry` for where
  they come from: the shipped checkpoints, ``OFA_POLICY_CHECKPOINT``, ``OFA_POLICIES``);
- ``policy/chunk`` publishes every predicted chunk (absolute palm + finger targets);
- health reports the same policies, and the method of the one that ran last.

Request bodies are strict (:mod:`shared.requests`): an unknown field or one of the wrong type
is refused with an error naming it.

A sim reset during a run (the robot's clock goes back) ends the run with ``sim_reset``: every
wait on robot time would otherwise wait for an instant that is not coming.

Lockstep: each step waits until the robot has executed it and the camera frame of the new
instant has arrived, so a run is reproducible. Realtime: one step per period of robot time
(the state's stamps), so that a sim running slower than the wall clock still sees the policy
at its trained rate.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import rerun as rr

from services.policy.ablation import ImageAblation
from services.policy.inference import Policy
from services.policy.registry import (CHECKPOINTS_DIR, PolicyEntry, RegistryError, entries_json, no_policy_message,
                                      registry_from_environment, train_command)
from services.policy.runner import RunClock, RunSettings, SimReset, current_action, hand_shaping, run_closed_loop
from services.policy.selectors import SELECTORS
from shared import viz
from shared.bus import Bus, Request
from shared.config import load_config
from shared.errors import OfaError, RequestError
from shared.geometry import transform_from_pose
from shared.messages import ActionChunk, RobotState, ServoTarget
from shared.observer import Observer
from shared.objects.catalog import load_catalog
from shared.objects.scenes import task_spec, tasks
from shared.pre_manipulation import PreManipulationError, checked_hand_shape
from shared.robot import description as d
from shared.requests import Field, no_fields, parse_body
from shared.robot.kinematics import RobotKinematics
from shared.service import Service, main_for

SHIPPED_CHECKPOINT = CHECKPOINTS_DIR / "grasp_cup_ofa"     # the shipped policy of grasp_cup


MIN_RUN_S = 8.0
MAX_RUN_S = 600.0
ALIGN_TRIES = 2                  # holds after the first, to land on a camera tick

RUN_FIELDS = {
    "task": Field(str, required=True, check=lambda t: t in tasks(), expect="a task name (grasp_cup, take_mug, …)"),
    "object": Field(str, nullable=True),
    # the planner's candidate as it is ({"poses", "hand_shape"?, "name", …}); its poses and hand
    # shape are checked below; null for a policy that starts from the initial pose (ACT)
    "pre_manipulation": Field(dict, nullable=True),
    "selector": Field(str, nullable=True, check=lambda s: s in SELECTORS, expect='"chunk" or "ensemble"'),
    "n_action_steps": Field(int, nullable=True, check=lambda n: n >= 1, expect="an integer >= 1"),
    "max_duration_s": Field(float, nullable=True, check=lambda s: 0 < s <= MAX_RUN_S,
                            expect=f"a number of seconds in (0, {MAX_RUN_S:g}]"),
}


def wait_executed(bus: Bus, observer: Observer, seq: int, what: str, clock: RunClock | None = None) -> RobotState:
    """Lockstep: the robot's state once it has answered servo ``seq``; a refusal (it holds
    instead) is an error that says why, a state from before the run's latest (a sim reset)
    :class:`~services.policy.runner.SimReset`."""
    if clock is None:
        state = observer.wait_servo_done(seq)
    else:   # a reset stops the step (the robot holds) before it is done: end the wait there too
        def answered() -> bool:
            state = observer.latest_state
            return state is not None and (state.servo_done >= seq or clock.rewound(state.stamp))

        observer.wait_for(answered, f"the robot to finish servo step {seq}", timeout_s=30.0)
        state = clock.check(observer.latest_state)
    if state.mode in ("holding", "estop"):
        reason = bus.query(bus.keys.health("robot"), timeout=5.0).get("last_error")
        raise RequestError(f"the robot refused {what}: {reason}", code="robot_refused")
    return state


def wait_robot_time(observer: Observer, clock: RunClock, due: float, timeout_s: float = 10.0) -> RobotState:
    """Realtime: the robot's state once its clock has reached ``due``. A clock that goes back
    instead (a sim reset) ends the wait at once with ``SimReset``: ``due`` would never come."""
    def reached() -> bool:
        state = observer.latest_state
        return state is not None and (state.stamp >= due - 1e-6 or clock.rewound(state.stamp))

    observer.wait_for(reached, f"robot time {due:.3f} s", timeout_s=timeout_s)
    return clock.check(observer.latest_state)


def align_to_camera(bus: Bus, observer: Observer, state: RobotState, next_seq, physics_hz: float,
                    camera_hz: float, clock: RunClock | None = None) -> RobotState:
    """Lockstep: hold still until a camera tick, so that every step of the run observes a
    frame rendered at that very instant (as in the recorded demonstrations); returns the
    robot's state there.

    ``state`` (the newest the observer holds) can be a few ticks old: the last states of the
    move before the run may still be on their way to this subscriber when the run's request
    arrives, and a hold computed from it lands off the camera's ticks. Only the state the
    robot reports after a hold of ours is surely now, so hold at least once, then check."""
    period = round(physics_hz / camera_hz)

    def hold(state: RobotState, ticks: int) -> RobotState:
        seq, now = next_seq(), current_action(state)
        bus.put(bus.keys.robot_servo, ServoTarget(seq, state.stamp, ticks / physics_hz, "palm", list(d.SIDES),
                                                  now[None, :, :7].copy(), now[None, :, 7:].copy()))
        return wait_executed(bus, observer, seq, "to hold still for the camera", clock)

    state = hold(state, (-state.tick) % period or period)
    for _ in range(ALIGN_TRIES):
        if state.tick % period == 0:
            return state
        state = hold(state, (-state.tick) % period)
    if state.tick % period:
        raise RequestError(f"the robot's clock (tick {state.tick}) does not land on the camera's "
                           f"(every {period} ticks)", code="camera_misaligned")
    return state


@dataclass
class PolicyServiceConfig:
    # One more checkpoint, for the task(s) its config.json records, over the shipped ones
    # (OFA_POLICY_CHECKPOINT); OFA_POLICIES="task=DIR,…" names a checkpoint per task over both.
    checkpoint: str = ""
    device: str = "auto"
    threads: int = 1                 # torch threads: on a shared CPU, two threads fight (9 ms vs 93 ms per chunk)
    selector: str = "chunk"
    n_action_steps: int = 0          # 0: execute whole chunks
    ensemble_m: float = 0.01
    max_duration_s: float = 0.0      # 0: the policy's own (see run_duration_s)
    lockstep: str = "auto"           # auto (ask the sim) | on | off
    image_ablation: str = "none"     # none | grey | shuffle: replace the images the model sees (ablation.py)


class PolicyNode(Service):
    name = "policy"

    def setup(self) -> None:
        cfg: PolicyServiceConfig = self.config or load_config("policy", PolicyServiceConfig)
        self.config = cfg
        self.registry: dict[str, PolicyEntry] = registry_from_environment(cfg.checkpoint or None)
        self.policies = self._load_policies(self.registry)
        if not self.registry:
            self.log.warning("no policy for any task: every policy/run will be refused")
        distinct = {id(p): p for p in self.policies.values()}
        self.policy: Policy | None = next(iter(distinct.values())) if len(distinct) == 1 else None
        self.task: str | None = None      # of the run in progress (or the last one)
        self.ablation = ImageAblation(cfg.image_ablation)
        self.kinematics = RobotKinematics()
        self.observer = Observer(self.bus)
        self.lockstep = self._lockstep_mode()
        self.busy = threading.Lock()
        self.stop = threading.Event()
        self.seq = int(time.time() * 1000) % 1_000_000_000  # distinct from other servo senders
        self.chunk_pub = self.bus.publisher(self.keys.policy_chunk)
        self.bus.queryable(self.keys.policy_run, self.on_run, workers=2)
        self.bus.queryable(self.keys.policy_abort, self.on_abort)
        self.bus.queryable(self.keys.policy_tasks, self.on_tasks)
        viz.init(self.name)
        self.runs = 0

    def _load_policies(self, registry: dict[str, PolicyEntry]) -> dict[str, Policy]:
        """task -> its loaded policy (a checkpoint serving several tasks is loaded once); a
        checkpoint that does not load stops the start-up, naming its task and folder."""
        cfg, by_folder, out = self.config, {}, {}
        for task, entry in registry.items():
            if entry.checkpoint not in by_folder:
                try:
                    by_folder[entry.checkpoint] = Policy.load(entry.checkpoint, device=cfg.device, threads=cfg.threads)
                except OfaError as exc:
                    raise RegistryError(f"policy {task}={entry.checkpoint}: {exc.message}", task=task,
                                        path=str(entry.checkpoint)) from exc
            out[task] = by_folder[entry.checkpoint]
            if task not in entry.trained_on:
                self.log.warning("policy %s=%s was trained on %s, not %s", task, entry.checkpoint,
                                 ", ".join(entry.trained_on) or "no recorded task", task)
        return out

    def _lockstep_mode(self) -> bool:
        if self.config.lockstep in ("on", "off"):
            return self.config.lockstep == "on"
        try:
            return self.bus.query(self.keys.sim_scene, timeout=5.0).get("mode") == "lockstep"
        except Exception:
            return False  # no sim (real robot): realtime

    def health_details(self) -> dict:
        """The tasks with a policy; ``method`` … ``checkpoint``: the policy of the last run's
        task (before any run: the only checkpoint, when there is one)."""
        policy, task = self.policy, self.task
        checkpoint = self.registry[task].checkpoint if task else (policy.checkpoint.path if policy else None)
        return {"policies": entries_json(self.registry), "task": task,
                "method": policy.method if policy else None, "start": policy.start if policy else None,
                "chunk_size": policy.chunk_size if policy else None, "fps": policy.fps if policy else None,
                "checkpoint": str(checkpoint) if checkpoint else None, "lockstep": self.lockstep, "runs": self.runs,
                "image_ablation": self.ablation.kind}

    # ------------------------------------------------------------------ handlers
    def on_tasks(self, req: Request) -> dict:
        no_fields(req.value, "policy/tasks")
        return entries_json(self.registry)

    def on_abort(self, req: Request) -> dict:
        no_fields(req.value, "policy/abort")
        self.stop.set()
        return {"ok": True}

    def on_run(self, req: Request) -> dict:
        body = parse_body(req.value, RUN_FIELDS, "policy/run")
        task = body["task"]
        if task not in self.policies:
            raise RequestError(no_policy_message(task, self.registry), code="no_policy", task=task,
                               train=train_command(task), policies=list(self.registry))
        kind = task_spec(task).kind   # a task's policy handles any instance of its kind
        if body["object"] is not None and (body["object"] not in load_catalog()
                                           or load_catalog().get(body["object"]).kind != kind):
            raise RequestError(f"policy/run: object {body['object']!r} is not a {kind}, the kind of task {task} "
                               f"({', '.join(task_spec(task).instances())})", field="object")
        if not self.busy.acquire(blocking=False):
            raise RequestError("a policy run is already in progress", code="busy")
        try:
            self.stop.clear()
            self.task, self.policy = task, self.policies[task]
            return self._run(body)
        finally:
            self.busy.release()

    def run_duration_s(self) -> float:
        """How long a run may take: the configured limit, else 1.3 x the policy's mean
        demonstration (ACT's include the arrival, so they are twice OFA's), at least 8 s."""
        if self.config.max_duration_s > 0:
            return self.config.max_duration_s
        return max(MIN_RUN_S, 1.3 * (self.policy.demonstration_s or 0.0))

    def _run(self, body: dict) -> dict:
        settings = RunSettings(selector=body["selector"] or self.config.selector,
                               n_action_steps=body["n_action_steps"] or self.config.n_action_steps or None,
                               ensemble_m=self.config.ensemble_m,
                               max_duration_s=float(body["max_duration_s"] or self.run_duration_s()))
        _, state = self.observer.latest()
        clock = RunClock()
        clock.check(state)
        pre_manipulation = self._pre_manipulation(body, state)
        shape = self._hand_shape(body)
        try:
            if shape is not None and self.policy.start != "initial":
                # its demonstrations began the manipulation with the hand in this shape at T_m
                self._take_hand_shape(state, shape, clock)
                _, state = self.observer.latest()
            if self.lockstep:
                self._align_to_camera(clock.check(state), clock)
        except (SimReset, TimeoutError) as exc:
            message = exc.message if isinstance(exc, SimReset) else str(exc)
            self.bus.query(self.keys.robot_hold, {}, timeout=5.0)
            self.record_error(message)
            raise RequestError(f"policy run stopped before its first step: {message}", task=self.task,
                               code="sim_reset" if isinstance(exc, SimReset) else "timeout") from exc
        sides = list(self.policy.observation_config.sides)
        dt = 1.0 / self.policy.fps
        t_start = time.monotonic()

        def observe():
            if self.lockstep:
                return self.observer.at(clock.check(self.observer.latest_state).stamp)
            frame, state = self.observer.latest()
            return frame, clock.check(state)

        def send(action: np.ndarray, step: int):
            self.seq += 1
            msg = ServoTarget(self.seq, self.observer.latest_state.stamp, dt, "palm", sides,
                              action[None, :, :7].copy(), action[None, :, 7:].copy())
            self.bus.put(self.keys.robot_servo, msg)
            if self.lockstep:
                wait_executed(self.bus, self.observer, self.seq, f"step {step} of the policy", clock)
            else:  # pace on the sim's clock, not the wall's: a sim slower than real time stays in step
                wait_robot_time(self.observer, clock, msg.stamp + dt)
            self._log_action(action)

        self.ablation.begin_run()
        result = run_closed_loop(self.policy, pre_manipulation, observe, send, self.kinematics, settings,
                                 self.stop, on_chunk=self._publish_chunk, on_crop=self._log_crop,
                                 ablate=self.ablation.apply if self.ablation.kind != "none" else None)
        self.runs += 1
        if result.error:
            self.bus.query(self.keys.robot_hold, {}, timeout=5.0)
            self.record_error(result.error)
            code = "sim_reset" if result.stopped == "sim_reset" else "policy_failed"
            raise RequestError(f"policy run stopped: {result.error}", code=code, task=self.task, **result.to_json())
        if result.stopped == "aborted":
            self.bus.query(self.keys.robot_hold, {}, timeout=5.0)
        return {**result.to_json(), "task": self.task, "method": self.policy.method, "images": self.ablation.images_seen,
                "checkpoint": str(self.registry[self.task].checkpoint),
                "duration_s": round(time.monotonic() - t_start, 3)}

    def _take_hand_shape(self, state, shape: np.ndarray, clock: RunClock) -> None:
        """Bring the policy's hands to their pre-manipulation shape, the palms held at T_m."""
        dt = 1.0 / self.policy.fps
        poses, hands = hand_shaping(state, self.policy.observation_config.sides, shape, self.policy.fps)
        self.seq += 1
        self.bus.put(self.keys.robot_servo, ServoTarget(self.seq, state.stamp, dt, "palm",
                                                        list(self.policy.observation_config.sides), poses, hands))
        if self.lockstep:
            wait_executed(self.bus, self.observer, self.seq, "the pre-manipulation hand shape", clock)
        else:
            wait_robot_time(self.observer, clock, state.stamp + len(poses) * dt)

    def _align_to_camera(self, state: RobotState, clock: RunClock) -> None:
        scene = self.bus.query(self.keys.sim_scene, timeout=5.0)
        align_to_camera(self.bus, self.observer, state, self._next_seq, scene["physics_hz"], scene["camera_hz"],
                        clock)

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    @staticmethod
    def _hand_shape(body: dict) -> np.ndarray | None:
        """(6,) the request's pre-manipulation hand shape (finger positions at T_m), or None."""
        shape = (body.get("pre_manipulation") or {}).get("hand_shape")
        if shape is None:
            return None
        try:
            return checked_hand_shape(shape, "pre_manipulation hand_shape")
        except PreManipulationError as exc:
            raise RequestError(str(exc)) from exc

    def _pre_manipulation(self, body: dict, state) -> np.ndarray:
        """(2, 7) T_m per side from the request; sides it does not name keep their palm pose."""
        rows = np.array(state.palm_poses, dtype=np.float64)
        if self.policy.start == "initial":
            return rows  # ACT: no pre-manipulation pose; its frame is the start of the run
        poses = (body.get("pre_manipulation") or {}).get("poses")
        if not isinstance(poses, dict):
            raise RequestError('policy/run needs "pre_manipulation": {"poses": {side: {"position", "quaternion_xyzw"}}}')
        for side, pose in poses.items():
            if side not in d.SIDES:
                raise RequestError(f"unknown side {side!r} in pre_manipulation")
            try:
                position = np.asarray(pose["position"], dtype=np.float64).reshape(3)
                quat = np.asarray(pose["quaternion_xyzw"], dtype=np.float64).reshape(4)
            except (KeyError, TypeError, ValueError) as exc:
                raise RequestError(f"bad pre_manipulation pose for {side}: {exc}") from exc
            if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quat))) or abs(np.linalg.norm(quat) - 1) > 1e-3:
                raise RequestError(f"pre_manipulation pose for {side} must be finite with a unit quaternion")
            rows[d.SIDES.index(side)] = np.concatenate([position, quat])
        missing = [s for s in self.policy.observation_config.sides if s not in poses]
        if missing:
            raise RequestError(f"the policy moves {missing} but pre_manipulation has no pose for them")
        return rows

    # ------------------------------------------------------------------ outputs
    def _publish_chunk(self, chunk: np.ndarray) -> None:
        self.chunk_pub.put(ActionChunk(self.seq, self.observer.latest_state.stamp, self.policy.method,
                                       np.asarray(chunk, dtype=np.float64)))
        if viz.enabled():
            t = self.observer.latest_state.stamp
            paths = [chunk[:, d.SIDES.index(s), :3] for s in self.policy.observation_config.sides]
            viz.log_data("world/policy/chunk", rr.LineStrips3D(paths, colors=[255, 160, 0]), sim_time=t)

    def _log_crop(self, obs: dict) -> None:
        if viz.enabled():
            t = self.observer.latest_state.stamp
            for i, image in enumerate(obs["images"]):
                viz.log_data(f"policy/input/{i}", rr.Image(image), sim_time=t)

    def _log_action(self, action: np.ndarray) -> None:
        if viz.enabled():
            t = self.observer.latest_state.stamp
            sides = self.policy.observation_config.sides
            viz.log_data("world/policy/executed", rr.Points3D([action[d.SIDES.index(s), :3] for s in sides],
                                                             colors=[0, 200, 255], radii=0.006), sim_time=t)


if __name__ == "__main__":
    main_for(PolicyNode)
