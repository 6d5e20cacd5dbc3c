"""The sim service: the PyBullet twin on the bus.

- ``realtime``: physics at ``physics_hz`` paced to the wall clock; joint state at ``state_hz``,
  the head cameras at ``camera_hz``, the clock at 10 Hz.
- ``lockstep``: time advances only in ``sim/step`` queries (``{"steps": n}`` in JSON, or a
  binary ``joint_targets`` message from the robot service that also sets the targets). Cameras
  render on the camera ticks the step crosses, so the frames are part of the deterministic run.

PyBullet is not thread-safe and its EGL renderer is bound to the thread that loaded it, so one
thread owns the world: it steps physics (realtime) and runs every request handed to it by
:meth:`SimNode.on_world`; the bus handlers only wait for its answers.
"""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass

import rerun as rr

from services.sim.revision import TWIN_REVISION
from services.sim.world import SimWorld, keep_freed_memory
from shared import viz
from shared.bus import Request, parse_json
from shared.config import CAMERA_HZ, CONTROL_HZ, PHYSICS_HZ, load_config
from shared.errors import RequestError
from shared.messages import CameraFrame, JointState, JointTargets
from shared.objects.scenes import SHOWCASE_SEED, SPLITS, TableLook, make_scene, tasks
from shared.requests import Field, no_fields, parse_body
from shared.service import Service, main_for

MAX_STEPS_PER_REQUEST = PHYSICS_HZ * 120   # the most one sim/step query may ask for: 120 s of physics
REPEAT_IDLE_FRAMES_S = 1.0   # lockstep: re-send the last frames this often while time stands still

SKIP_REPORT_S = 5.0     # realtime: how often falling behind the wall clock is logged


@dataclass
class SimConfig:
    mode: str = "realtime"          # realtime | lockstep
    physics_hz: int = PHYSICS_HZ
    camera_hz: float = float(CAMERA_HZ)
    right_camera_every: int = 3     # the right camera is published (and rendered: the zed2 left
                                    # depth does not need its render) every n-th camera tick, 5 Hz:
                                    # nothing in the pipeline reads it, and a stereo pair at
                                    # CAMERA_HZ is more than a shared 2-core machine renders in real time
    sensor: str = "zed2"            # zed2 (stereo depth, sensor noise) | ideal (perfect render: twin revision <= 2)
    depth_every: int = 1            # realtime, zed2: a camera's stereo depth is computed on every n-th of
                                    # its frames; the frames between carry its last stereo depth with
                                    # their own RGB (docs/sim.md). Lockstep computes it on every frame
    calibration: str = "drawn"      # drawn (camera pose and joint zero offsets the pipeline does not know) | exact
    physics: str = "drawn"          # drawn (object mass, friction, restitution per scene) | nominal (the catalog's)
    state_hz: float = float(CONTROL_HZ)   # the robot service's control rate: a new state every tick
    width: int = 640
    height: int = 360
    cameras: list = None            # default: ["left", "right"]
    task: str = "grasp_cup"         # the scene loaded at start: one no policy was shown or scored on
    split: str = "in"
    seed: int = SHOWCASE_SEED
    renderer: str = "auto"          # auto | egl | tiny
    viz_camera_every: int = 1       # log every n-th camera frame to Rerun (left RGB)
    viz_depth_every: int = 5        # … and every n-th depth image (raw float32: 0.9 MB each)

    def __post_init__(self):
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"sim mode must be realtime or lockstep, got {self.mode!r}")
        self.cameras = list(self.cameras or ["left", "right"])
        for name in self.cameras:
            if name not in ("left", "right"):
                raise ValueError(f"unknown camera {name!r}: the head has left and right")

    def every(self, hz: float) -> int:
        """Physics ticks between two events at ``hz`` (at least 1)."""
        return max(1, round(self.physics_hz / hz))


class SimNode(Service):
    name = "sim"

    def setup(self) -> None:
        cfg: SimConfig = self.config or load_config("sim", SimConfig)
        self.config = cfg
        self.requests: queue.Queue = queue.Queue()
        self.pending_targets = None
        self.resets = 0
        self.frames_published = 0
        self.ticks_skipped = 0          # realtime: physics time dropped to keep up with the wall clock
        self.last_frames: dict[str, CameraFrame] = {}
        self.frames_since_depth: dict[str, int] = {}   # per camera, frames since its stereo depth (realtime)
        self.wired = threading.Event()   # publishers declared: the world may start publishing
        self.world_thread = threading.Thread(target=self.run_world, name="world", daemon=True)
        self.world_ready = Future()
        self.world_thread.start()
        self.world = self.world_ready.result(timeout=120)
        self.camera_every = cfg.every(cfg.camera_hz)
        self.state_every = cfg.every(cfg.state_hz)
        self.clock_every = cfg.every(10.0)
        k = self.keys
        self.camera_pubs = {c: self.bus.publisher(k.camera(c)) for c in cfg.cameras}
        self.state_pub = self.bus.publisher(k.sim_joint_state)
        self.bus.subscribe(k.sim_joint_command, self.on_joint_command, decode=JointTargets, keep_last=1)
        self.bus.queryable(k.sim_reset, self.on_reset)
        self.bus.queryable(k.sim_step, self.on_step, decode="auto")
        self.bus.queryable(k.sim_scene, self.on_scene)
        self.bus.queryable(k.sim_ground_truth, self.on_ground_truth)
        viz.init(self.name)
        self.wired.set()
        self.on_world(lambda: self.publish_observations(force_cameras=True))

    def teardown(self) -> None:
        self.stop_event.set()
        self.world_thread.join(10)

    def health_details(self) -> dict:
        return {"mode": self.config.mode, "tick": self.world.tick, "sim_time": round(self.world.time, 4),
                "renderer": self.world.renderer, "frames_published": self.frames_published,
                "ticks_skipped": self.ticks_skipped}

    # ------------------------------------------------------------------ the world thread
    def on_world(self, fn, timeout_s: float = 300.0):
        """Run ``fn()`` on the world thread and return its result (or raise its exception)."""
        if threading.current_thread() is self.world_thread:
            return fn()
        done: Future = Future()
        self.requests.put((fn, done))
        return done.result(timeout=timeout_s)

    def run_world(self) -> None:
        cfg = self.config
        keep_freed_memory()   # the sim's own process: frames reuse the memory of the last ones
        try:
            world = SimWorld(cfg.physics_hz, (cfg.width, cfg.height), cfg.renderer, sensor=cfg.sensor,
                             calibration=cfg.calibration, physics=cfg.physics)
            world.reset(make_scene(cfg.task, cfg.split, cfg.seed))
        except Exception as exc:
            self.world_ready.set_exception(exc)
            return
        self.world = world
        self.world_ready.set_result(world)
        try:
            while not self.wired.is_set() and not self.stop_event.is_set():
                self._serve_requests(timeout_s=0.05)
            if cfg.mode == "lockstep":
                last_repeat = time.monotonic()
                while not self.stop_event.is_set():
                    self._serve_requests(timeout_s=0.1)
                    if time.monotonic() - last_repeat > REPEAT_IDLE_FRAMES_S:
                        self.repeat_frames()  # late joiners (a restarted perception) get a frame
                        last_repeat = time.monotonic()
            else:
                self._run_realtime()
        finally:
            world.close()

    def _serve_requests(self, timeout_s: float) -> None:
        try:
            fn, done = self.requests.get(timeout=timeout_s)
        except queue.Empty:
            return
        while True:
            try:
                done.set_result(fn())
            except Exception as exc:
                done.set_exception(exc)
            try:
                fn, done = self.requests.get_nowait()
            except queue.Empty:
                return

    def _run_realtime(self) -> None:
        """Physics paced to the wall clock; requests are served between physics steps."""
        hz = self.config.physics_hz
        start_wall, start_tick, resets = time.monotonic(), self.world.tick, self.resets
        skips, worst, reported = 0, 0, time.monotonic()
        while not self.stop_event.is_set():
            self._serve_requests(timeout_s=0.0005)
            if self.resets != resets:  # a reset rewound time: re-anchor the clock
                start_wall, start_tick, resets = time.monotonic(), self.world.tick, self.resets
            due = start_tick + int((time.monotonic() - start_wall) * hz)
            if due - self.world.tick > hz // 4:
                skips, worst = skips + 1, max(worst, due - self.world.tick)
                self.ticks_skipped += due - self.world.tick
                if time.monotonic() - reported > SKIP_REPORT_S:   # one line per interval, not per skip
                    self.log.warning("physics fell behind the wall clock %d times in %.0f s (worst %d ticks): "
                                     "skipping ahead", skips, time.monotonic() - reported, worst)
                    skips, worst, reported = 0, 0, time.monotonic()
                start_wall, start_tick = time.monotonic(), self.world.tick
                continue
            while self.world.tick < due:
                self.advance(1)

    def advance(self, steps: int) -> None:
        """Step physics ``steps`` ticks, publishing whatever falls due on the way (world thread)."""
        for _ in range(steps):
            if self.pending_targets is not None:
                self.world.set_targets(self.pending_targets)
                self.pending_targets = None
            self.world.step(1)
            self.publish_observations()

    def publish_observations(self, force_cameras: bool = False) -> None:
        tick = self.world.tick
        if tick % self.state_every == 0 or force_cameras:
            q, dq = self.world.joint_state()
            self.state_pub.put(JointState(self.world.time, tick, q, dq))
        if tick % self.camera_every == 0 or force_cameras:
            self.publish_cameras()
        if tick % self.clock_every == 0:
            self.bus.put(self.keys.sim_clock, {"t": self.world.time, "tick": tick})

    def publish_cameras(self) -> None:
        seq = self.world.tick // self.camera_every
        due = [name for name in self.camera_pubs
               if not (name == "right" and seq % max(1, self.config.right_camera_every))]
        every = max(1, self.config.depth_every) if self.config.mode == "realtime" else 1
        reuse = [name for name in due if 0 < self.frames_since_depth.get(name, every) < every]
        images = self.world.render_cameras(reuse, seq, reuse_depth=True) if reuse else {}
        images.update(self.world.render_cameras([name for name in due if name not in reuse], seq))
        for name in due:
            self.frames_since_depth[name] = self.frames_since_depth[name] + 1 if name in reuse else 1
            pub, img = self.camera_pubs[name], images[name]
            frame = CameraFrame(name, seq, self.world.time, img.rgb, img.depth, img.K, img.T_world_camera)
            self.last_frames[name] = frame
            pub.put(frame)
            self.frames_published += 1
            if seq % self.config.viz_camera_every == 0 and (name == "left" or seq % 3 == 0):
                self.log_camera(img, with_depth=seq % self.config.viz_depth_every == 0)

    def repeat_frames(self) -> None:
        """Publish the last frames again, unchanged (same stamp: nothing new happened)."""
        for name, frame in self.last_frames.items():
            self.camera_pubs[name].put(frame)

    def log_camera(self, img, with_depth: bool) -> None:
        if not viz.enabled():
            return
        t, base = self.world.time, f"world/head/{img.camera}"
        viz.log_data(base, rr.Transform3D(translation=img.T_world_camera[:3, 3], mat3x3=img.T_world_camera[:3, :3]),
                     sim_time=t)
        viz.log_data(base, rr.Pinhole(image_from_camera=img.K, width=img.rgb.shape[1], height=img.rgb.shape[0]),
                     sim_time=t)
        viz.log_data(f"{base}/rgb", rr.Image(img.rgb).compress(jpeg_quality=80), sim_time=t)
        if img.camera == "left" and with_depth:
            viz.log_data(f"{base}/depth", rr.DepthImage(img.depth, meter=1.0), sim_time=t)

    # ------------------------------------------------------------------ bus handlers
    def on_joint_command(self, msg: JointTargets, _key: str) -> None:
        self.pending_targets = msg.position  # applied by the world thread before its next step

    def on_reset(self, req: Request) -> dict:
        body = parse_body(req.value, {
            "task": Field(str, default=self.config.task, expect=f"a task name ({', '.join(sorted(tasks()))})"),
            "split": Field(str, default="in", expect=f"a split ({', '.join(SPLITS)})"),
            "seed": Field(int, default=self.config.seed, check=lambda s: s >= 0, expect="an integer >= 0"),
            "table": Field(dict, nullable=True), "placement": Field(dict, nullable=True),
        }, "sim/reset")
        task, split, seed = body["task"], body["split"], body["seed"]
        if task not in tasks():
            raise RequestError(f"unknown task {task!r}", code="unknown_task", known=sorted(tasks()))
        if split not in SPLITS:
            raise RequestError(f"unknown split {split!r}", code="unknown_split", known=list(SPLITS))
        try:
            table = None if body["table"] is None else TableLook.from_json(body["table"])
        except (ValueError, TypeError, KeyError) as exc:
            raise RequestError(f"bad table: {exc}", code="bad_table") from exc
        try:
            scene = make_scene(task, split, seed, body["placement"], table)
        except (ValueError, TypeError, KeyError) as exc:
            raise RequestError(f"bad placement: {exc}", code="bad_placement") from exc
        def reset():
            self.pending_targets = None
            self.world.reset(scene)
            self.frames_since_depth.clear()   # the new scene's first frames compute their depth
            self.resets += 1
            self.publish_observations(force_cameras=True)
            return self.scene_info()

        return self.on_world(reset)

    def on_step(self, req: Request):
        value = req.value
        if isinstance(value, (bytes, bytearray)):
            value = parse_json(bytes(value), "sim/step")   # JSON sent without its encoding (a plain client)
        if isinstance(value, JointTargets):
            steps, targets = value.steps, value.position
        elif isinstance(value, dict):
            steps, targets = parse_body(value, {"steps": Field(int, default=1)}, "sim/step")["steps"], None
        else:
            raise RequestError("sim/step takes JSON {\"steps\": n} or a joint_targets message")
        if not isinstance(steps, int) or not 0 <= steps <= MAX_STEPS_PER_REQUEST:
            raise RequestError(f"sim/step: steps must be an integer in [0, {MAX_STEPS_PER_REQUEST}], got {steps!r}",
                               field="steps")
        if self.config.mode != "lockstep":
            raise RequestError("sim/step needs lockstep mode (the sim runs in realtime)", code="wrong_mode")
        def step():
            if targets is not None:
                try:
                    self.world.set_targets(targets)
                except ValueError as exc:
                    raise RequestError(str(exc), code="bad_targets") from exc
            self.advance(steps)
            q, dq = self.world.joint_state()
            return JointState(self.world.time, self.world.tick, q, dq)

        return self.on_world(step)

    def on_scene(self, req: Request) -> dict:
        no_fields(req.value, "sim/scene")
        return self.on_world(self.scene_info)

    def scene_info(self) -> dict:
        """What any service may know of the sim: its mode, rates and which scene is loaded, not
        where the objects are (that is ground truth, behind ``sim/ground_truth``)."""
        cfg, w = self.config, self.world
        return {"mode": cfg.mode, "twin_revision": TWIN_REVISION, "physics_hz": cfg.physics_hz, "camera_hz": cfg.camera_hz,
                "cameras": cfg.cameras, "size": [cfg.width, cfg.height], "tick": w.tick, "time": w.time,
                "sensor": w.sensor, "calibration": w.calibration_mode, "physics": w.physics_mode,
                "task": w.scene.task, "split": w.scene.split, "seed": w.scene.seed, "resets": self.resets}

    def on_ground_truth(self, req: Request) -> dict:
        """Where every object is now, the scene as drawn (for scoring and the demonstrator) and the
        twin's variation of it (physics, calibration offsets, exposure: for analysis only)."""
        no_fields(req.value, "sim/ground_truth")
        return self.on_world(lambda: {"tick": self.world.tick, "time": self.world.time, "frame": "world",
                                      "objects": self.world.object_poses(), "scene": self.world.scene.to_json(),
                                      "variation": self.world.variation()})


if __name__ == "__main__":
    main_for(SimNode)
