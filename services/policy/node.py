"""The policy service: a trained checkpoint closing the loop on the robot.

- ``policy/run`` (JSON ``{"task", "object", "pre_manipulation": {"poses": {side: pose}}``,
  optional ``"max_duration_s"``, ``"selector"``) runs the closed loop of
  :mod:`services.policy.runner` and replies with a summary; one run at a time. Where the
  pre-manipulation names a ``"hand_shape"`` (6 finger positions, as the planner's candidates
  do for some categories), a policy that starts from T_m first takes it there.
- ``policy/abort`` stops a run (the robot holds);
- ``policy/chunk`` publishes every predicted chunk (absolute palm + finger targets);
- health reports the method and whether it starts from T_m or from the initial pose.

Lockstep: each step waits until the robot has executed it and the camera frame of the new
instant has arrived, so a run is reproducible. Realtime: one step per period of robot time
(the state's stamps), so that a sim running slower than the wall clock still sees the policy
at its trained rate.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from services.policy.inference import Policy
from services.policy.runner import RunSettings, current_action, hand_shaping, run_closed_loop
from shared import viz
from shared.bus import Bus, Request
from shared.config import load_config
from shared.errors import RequestError
from shared.geometry import transform_from_pose
from shared.messages import ActionChunk, RobotState, ServoTarget
from shared.observer import Observer
from shared.pre_manipulation import PreManipulationError, checked_hand_shape
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics
from shared.service import Service, main_for

SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "grasp_cup_ofa"


MIN_RUN_S = 8.0
ALIGN_TRIES = 2                  # holds after the first, to land on a camera tick


def wait_executed(bus: Bus, observer: Observer, seq: int, what: str) -> RobotState:
    """Lockstep: the robot's state once it has answered servo ``seq``; a refusal (it holds
    instead) is an error that says why."""
    state = observer.wait_servo_done(seq)
    if state.mode in ("holding", "estop"):
        reason = bus.query(bus.keys.health("robot"), timeout=5.0).get("last_error")
        raise RequestError(f"the robot refused {what}: {reason}", code="robot_refused")
    return state


def align_to_camera(bus: Bus, observer: Observer, state: RobotState, next_seq, physics_hz: float,
                    camera_hz: float) -> RobotState:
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
        return wait_executed(bus, observer, seq, "to hold still for the camera")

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
    checkpoint: str = str(SHIPPED_CHECKPOINT)
    device: str = "auto"
    threads: int = 1                 # torch threads: on a shared CPU, two threads fight (9 ms vs 93 ms per chunk)
    selector: str = "chunk"
    n_action_steps: int = 0          # 0: execute whole chunks
    ensemble_m: float = 0.01
    max_duration_s: float = 0.0      # 0: the policy's own (see run_duration_s)
    lockstep: str = "auto"           # auto (ask the sim) | on | off


class PolicyNode(Service):
    name = "policy"

    def setup(self) -> None:
        cfg: PolicyServiceConfig = self.config or load_config("policy", PolicyServiceConfig)
        self.config = cfg
        path = Path(cfg.checkpoint)
        if not path.exists():
            raise FileNotFoundError(f"no policy checkpoint at {path} (set OFA_POLICY_CHECKPOINT)")
        self.policy = Policy.load(path, device=cfg.device, threads=cfg.threads)
        self.kinematics = RobotKinematics()
        self.observer = Observer(self.bus)
        self.lockstep = self._lockstep_mode()
        self.busy = threading.Lock()
        self.stop = threading.Event()
        self.seq = int(time.time() * 1000) % 1_000_000_000  # distinct from other servo senders
        self.chunk_pub = self.bus.publisher(self.keys.policy_chunk)
        self.bus.queryable(self.keys.policy_run, self.on_run, workers=2)
        self.bus.queryable(self.keys.policy_abort, self.on_abort)
        viz.init(self.name)
        self.runs = 0

    def _lockstep_mode(self) -> bool:
        if self.config.lockstep in ("on", "off"):
            return self.config.lockstep == "on"
        try:
            return self.bus.query(self.keys.sim_scene, timeout=5.0).get("mode") == "lockstep"
        except Exception:
            return False  # no sim (real robot): realtime

    def health_details(self) -> dict:
        return {"method": self.policy.method, "start": self.policy.start, "chunk_size": self.policy.chunk_size,
                "fps": self.policy.fps, "checkpoint": str(self.config.checkpoint), "lockstep": self.lockstep,
                "runs": self.runs}

    # ------------------------------------------------------------------ handlers
    def on_abort(self, _req: Request) -> dict:
        self.stop.set()
        return {"ok": True}

    def on_run(self, req: Request) -> dict:
        if not self.busy.acquire(blocking=False):
            raise RequestError("a policy run is already in progress", code="busy")
        try:
            self.stop.clear()
            return self._run(req.value)
        finally:
            self.busy.release()

    def run_duration_s(self) -> float:
        """How long a run may take: the configured limit, else 1.3 x the policy's mean
        demonstration (ACT's include the arrival, so they are twice OFA's), at least 8 s."""
        if self.config.max_duration_s > 0:
            return self.config.max_duration_s
        return max(MIN_RUN_S, 1.3 * (self.policy.demonstration_s or 0.0))

    def _run(self, body: dict) -> dict:
        settings = RunSettings(selector=body.get("selector", self.config.selector),
                               n_action_steps=body.get("n_action_steps", self.config.n_action_steps) or None,
                               ensemble_m=self.config.ensemble_m,
                               max_duration_s=float(body.get("max_duration_s") or self.run_duration_s()))
        _, state = self.observer.latest()
        pre_manipulation = self._pre_manipulation(body, state)
        shape = self._hand_shape(body)
        if shape is not None and self.policy.start != "initial":
            # its demonstrations began the manipulation with the hand in this shape at T_m
            self._take_hand_shape(state, shape)
            _, state = self.observer.latest()
        if self.lockstep:
            self._align_to_camera(state)
        sides = list(self.policy.observation_config.sides)
        dt = 1.0 / self.policy.fps
        t_start = time.monotonic()

        def observe():
            if self.lockstep:
                return self.observer.at(self.observer.latest_state.stamp)
            return self.observer.latest()

        def send(action: np.ndarray, step: int):
            self.seq += 1
            msg = ServoTarget(self.seq, self.observer.latest_state.stamp, dt, "palm", sides,
                              action[None, :, :7].copy(), action[None, :, 7:].copy())
            self.bus.put(self.keys.robot_servo, msg)
            if self.lockstep:
                wait_executed(self.bus, self.observer, self.seq, f"step {step} of the policy")
            else:  # pace on the sim's clock, not the wall's: a sim slower than real time stays in step
                due = msg.stamp + dt
                self.observer.wait_for(lambda: self.observer.latest_state.stamp >= due - 1e-6,
                                       f"robot time {due:.3f} s", timeout_s=10.0)
            self._log_action(action)

        result = run_closed_loop(self.policy, pre_manipulation, observe, send, self.kinematics, settings,
                                 self.stop, on_chunk=self._publish_chunk, on_crop=self._log_crop)
        self.runs += 1
        if result.error:
            self.bus.query(self.keys.robot_hold, {}, timeout=5.0)
            self.record_error(result.error)
            raise RequestError(f"policy run stopped: {result.error}", code="policy_failed", **result.to_json())
        if result.stopped == "aborted":
            self.bus.query(self.keys.robot_hold, {}, timeout=5.0)
        return {**result.to_json(), "method": self.policy.method, "duration_s": round(time.monotonic() - t_start, 3)}

    def _take_hand_shape(self, state, shape: np.ndarray) -> None:
        """Bring the policy's hands to their pre-manipulation shape, the palms held at T_m."""
        dt = 1.0 / self.policy.fps
        poses, hands = hand_shaping(state, self.policy.observation_config.sides, shape, self.policy.fps)
        self.seq += 1
        self.bus.put(self.keys.robot_servo, ServoTarget(self.seq, state.stamp, dt, "palm",
                                                        list(self.policy.observation_config.sides), poses, hands))
        if self.lockstep:
            wait_executed(self.bus, self.observer, self.seq, "the pre-manipulation hand shape")
        else:
            due = state.stamp + len(poses) * dt
            self.observer.wait_for(lambda: self.observer.latest_state.stamp >= due - 1e-6,
                                   f"robot time {due:.3f} s", timeout_s=10.0)

    def _align_to_camera(self, state: RobotState) -> None:
        scene = self.bus.query(self.keys.sim_scene, timeout=5.0)
        align_to_camera(self.bus, self.observer, state, self._next_seq, scene["physics_hz"], scene["camera_hz"])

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
