"""The PyBullet twin: the dual-arm robot, a task scene, joint control and the head cameras.

Pure core (no Zenoh): the sim node wires it to the bus. One :class:`SimWorld` owns one PyBullet
client in DIRECT mode. Time advances only in :meth:`SimWorld.step`, with a fixed time step and
deterministic contact ordering, so the same scene and the same command sequence give the same
trajectory bit for bit.

Joint control: every canonical joint (12 arm joints, 12 hand actuators) runs PyBullet's
position controller with its published effort and velocity limits. The 12 coupled hand joints
follow their actuator through gear constraints solved with the contacts (the hand closes as
one linkage, and a blocked finger stays coupled), their own motors switched off.

Twin revision 3 (docs/sim.md): by default the head camera is a ZED2-like stereo sensor
(``sensor="zed2"``: services/sim/sensor.py; ``"ideal"`` renders perfect images and depth), the
robot carries a calibration error its published model does not know (``calibration="drawn"``:
the camera renders from a true pose off the nominal one, the arm joints have zero offsets;
``"exact"`` has none) and each object's mass, friction and restitution are drawn about the
catalog's (``physics="drawn"``; ``"nominal"`` keeps the catalog's). All of it comes from the
scene's seed (services/sim/variation.py).
"""


from __future__ import annotations

import ctypes
import logging
import pkgutil
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p
import pybullet_data

from services.sim import scene_loader, sensor as zed
from services.sim.camera import render
from services.sim.revision import CALIBRATIONS, SENSORS
from services.sim.variation import EXACT, PHYSICS_MODES, draw_calibration, draw_physics, frame_rng, variation_rng
from shared.config import PHYSICS_HZ
from shared.objects.scenes import Scene
from shared.robot import description as d
from shared.robot.urdf import URDF_PATH

# Hand links get rubber-like fingertip friction; objects carry their own (catalog).
HAND_FRICTION = 1.5
ARM_POSITION_GAIN = 0.3
HAND_POSITION_GAIN = 0.5
GEAR_MAX_FORCE = 50.0
log = logging.getLogger("ofa.sim")


def keep_freed_memory() -> None:
    """Keep freed heap memory in this process (glibc malloc) instead of returning it to the
    system: a zed2 frame allocates and frees ~40 MB of 1-3 MB arrays, and with glibc's default
    trimming each one is faulted in afresh, page by page (a frame's depth model took 10 ms
    instead of 7 here). For the sim service's process and the measurements; it costs up to
    256 MB of resident memory the process keeps for reuse."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:   # not glibc: nothing to tune
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 64 << 20)    # arrays up to 64 MB come from the heap …
    libc.mallopt(m_trim_threshold, 256 << 20)   # … which keeps up to 256 MB free for the next frame


@dataclass(frozen=True)
class CameraImage:
    camera: str
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray


class SimWorld:
    def __init__(self, physics_hz: int = PHYSICS_HZ, camera_size: tuple[int, int] = d.HEAD_CAMERA.default_size,
                 renderer: str = "auto", sensor: str = "zed2", calibration: str = "drawn",
                 physics: str = "drawn"):
        for value, allowed, what in ((sensor, SENSORS, "sensor"), (calibration, CALIBRATIONS, "calibration"),
                                     (physics, PHYSICS_MODES, "physics")):
            if value not in allowed:
                raise ValueError(f"{what} must be one of {', '.join(allowed)}, got {value!r}")
        self.sensor, self.calibration_mode, self.physics_mode = sensor, calibration, physics
        self.calibration = EXACT
        self.dynamics: dict = {}
        self.exposure = None
        self._noise: zed.NoiseField | None = None
        self._stereo_depth: dict[str, np.ndarray] = {}   # each camera's last zed2 depth (reuse_depth)
        self.physics_hz = physics_hz
        self.dt = 1.0 / physics_hz
        self.camera_size = camera_size
        self.K = d.camera_intrinsics(*camera_size)
        self.client = p.connect(p.DIRECT)
        self.renderer = self._load_renderer(renderer)
        self.scene: Scene | None = None
        self.bodies: dict[str, int] = {}
        self.tick = 0
        self._textures: dict = {}
        self._targets = d.initial_configuration()

    def _load_renderer(self, choice: str) -> str:
        """EGL (OpenGL, Mesa's software rasterizer without a GPU) renders the head camera ~4x
        faster than TinyRenderer here; it must be loaded before any body exists."""
        if choice not in ("auto", "egl", "tiny"):
            raise ValueError(f"renderer must be auto, egl or tiny, got {choice!r}")
        if choice in ("auto", "egl"):
            plugin = pkgutil.get_loader("eglRenderer")
            if plugin is not None and p.loadPlugin(plugin.get_filename(), "_eglRendererPlugin",
                                                   physicsClientId=self.client) >= 0:
                return "egl"
            if choice == "egl":
                raise RuntimeError("the EGL renderer plugin did not load (libEGL missing?)")
            log.warning("EGL renderer unavailable: using TinyRenderer (slower)")
        return "tiny"

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def reset(self, scene: Scene, q0: np.ndarray | None = None) -> None:
        """Load ``scene`` from scratch with the robot at ``q0`` (default: the initial pose)."""
        c = self.client
        p.resetSimulation(physicsClientId=c)
        self._textures = {}  # texture ids die with resetSimulation
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSolverIterations=100,
                                    deterministicOverlappingPairs=1, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.loadURDF(str(pybullet_data.getDataPath() + "/plane.urdf"), physicsClientId=c)
        self.robot = p.loadURDF(str(URDF_PATH), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                physicsClientId=c)
        self._index_robot()
        self._couple_hands()
        self.calibration = draw_calibration(scene, self.calibration_mode)
        self.dynamics = draw_physics(scene, self.physics_mode)
        self.bodies = scene_loader.load_scene(c, scene, self._textures,
                                              None if self.physics_mode == "nominal" else self.dynamics)
        self.exposure = zed.draw_exposure(scene)
        self._noise = None   # the scene's sensor noise field, drawn at its first zed2 frame
        self._stereo_depth = {}
        self.scene = scene
        self.lighting = scene_loader.camera_lighting(scene.lighting)
        self.tick = 0
        q0 = d.initial_configuration() if q0 is None else np.asarray(q0, dtype=np.float64)
        self.teleport(q0)

    def _index_robot(self) -> None:
        c, r = self.client, self.robot
        infos = [p.getJointInfo(r, i, physicsClientId=c) for i in range(p.getNumJoints(r, physicsClientId=c))]
        self.joint_ids = {info[1].decode(): info[0] for info in infos}
        self.link_ids = {info[12].decode(): info[0] for info in infos}
        self.canonical_ids = [self.joint_ids[n] for n in d.CANONICAL_JOINT_NAMES]
        self._forces = [d.joint_limits(n).effort for n in d.CANONICAL_JOINT_NAMES]
        self._gains = [ARM_POSITION_GAIN if n.split("_")[1] == "joint" else HAND_POSITION_GAIN
                       for n in d.CANONICAL_JOINT_NAMES]
        # PyBullet's maxJointVelocity is one clamp for the whole body, whichever link it is
        # given with: set per joint, the last (the thumb's 1.64 rad/s) held the arms to 42 % of
        # their speed, so fast planned moves lagged up to 0.8 rad and struck the table. The
        # fastest joint's limit here; each joint's own is the robot service's (clamp_step, the
        # trajectory checks), as on the real arms' controllers.
        p.changeDynamics(r, -1, maxJointVelocity=float(d.VELOCITY_LIMIT.max()), physicsClientId=c)
        for side in d.SIDES:
            for name in d.all_hand_joint_names(side):
                p.changeDynamics(r, self.link_ids[d.hand_link_name(name)], lateralFriction=HAND_FRICTION,
                                 physicsClientId=c)

    def _couple_hands(self) -> None:
        """Gear constraints: the solver holds q_act + ratio·q_child = target, so for
        q_child = m·q_act + off the ratio is -1/m and the target -off/m."""
        c, r = self.client, self.robot
        self._coupled: list[tuple[int, int, float, float]] = []
        for side in d.SIDES:
            for joint in d.hand_joints(side):
                if joint.coupling is None:
                    continue
                child = self.joint_ids[f"{side}_{joint.name}"]
                actuator = self.joint_ids[f"{side}_{joint.coupling.actuator}"]
                p.setJointMotorControl2(r, child, p.VELOCITY_CONTROL, force=0, physicsClientId=c)
                gear = p.createConstraint(r, actuator, r, child, p.JOINT_GEAR, [0, 0, 1], [0, 0, 0], [0, 0, 0],
                                          physicsClientId=c)
                m, off = joint.coupling.multiplier, joint.coupling.offset
                p.changeConstraint(gear, gearRatio=-1.0 / m, erp=0.8, relativePositionTarget=-off / m,
                                   maxForce=GEAR_MAX_FORCE, physicsClientId=c)
                self._coupled.append((actuator, child, m, off))

    # ------------------------------------------------------------------ control
    def teleport(self, q: np.ndarray) -> None:
        """Put the canonical joints (and their coupled joints) at ``q`` at rest; targets = q.

        ``q`` is in reported joint values: the physical joints go to q + the zero offsets."""
        c, r = self.client, self.robot
        q = self._checked(q)
        for jid, value in zip(self.canonical_ids, q + self.calibration.joint_offsets):
            p.resetJointState(r, jid, float(value), 0.0, physicsClientId=c)
        by_id = dict(zip(self.canonical_ids, q))
        for actuator, child, m, off in self._coupled:
            p.resetJointState(r, child, m * by_id[actuator] + off, 0.0, physicsClientId=c)
        self.set_targets(q)

    def set_targets(self, q: np.ndarray) -> None:
        """Position targets for the 24 canonical joints (clipped to the joint limits), in reported
        joint values: the physical joints are driven to q + the zero offsets."""
        q = np.clip(self._checked(q), d.POSITION_LOWER, d.POSITION_UPPER)
        self._targets = q
        physical = q + self.calibration.joint_offsets
        p.setJointMotorControlArray(
            self.robot, self.canonical_ids, p.POSITION_CONTROL, targetPositions=physical.tolist(),
            forces=self._forces, positionGains=self._gains, physicsClientId=self.client)

    @staticmethod
    def _checked(q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (d.CANONICAL_DOF,):
            raise ValueError(f"expected {d.CANONICAL_DOF} joint values, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("joint targets must be finite")
        return q

    @property
    def targets(self) -> np.ndarray:
        return self._targets.copy()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self.tick += n

    @property
    def time(self) -> float:
        return self.tick * self.dt

    # ------------------------------------------------------------------ observation
    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions, velocities) of the canonical joints as the encoders report them (the
        physical position - the zero offsets)."""
        states = p.getJointStates(self.robot, self.canonical_ids, physicsClientId=self.client)
        return (np.array([s[0] for s in states]) - self.calibration.joint_offsets,
                np.array([s[1] for s in states]))

    def hand_joint_positions(self, side: str) -> dict[str, float]:
        """All 12 joints of one hand (actuated + coupled), as measured."""
        names = d.all_hand_joint_names(side)
        states = p.getJointStates(self.robot, [self.joint_ids[n] for n in names], physicsClientId=self.client)
        return {n: s[0] for n, s in zip(names, states)}

    def link_pose(self, link: str) -> np.ndarray:
        """World pose (4x4) of a robot link frame (URDF link frame, not its inertial frame)."""
        state = p.getLinkState(self.robot, self.link_ids[link], computeForwardKinematics=True,
                               physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        T[:3, 3] = state[4]
        return T

    def object_poses(self) -> dict[str, dict]:
        """Ground truth: every scene object's mesh-frame pose in world (evaluation only)."""
        out = {}
        for name, body in self.bodies.items():
            if name == "table":
                continue
            pos, quat = scene_loader.object_pose(self.client, body)
            out[name] = {"position": pos.tolist(), "quaternion_xyzw": quat.tolist()}
        return out

    def camera_poses(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(nominal, true) optical frame of ``left`` or ``right``: the nominal one is the URDF's
        (what the pipeline computes and the frames publish), the true one is where the sim
        renders from (the nominal head-camera body moved by the drawn calibration offset)."""
        nominal = self.link_pose({"left": d.HEAD_CAMERA_LEFT, "right": d.HEAD_CAMERA_RIGHT}[camera])
        offset = self.calibration.camera_offset
        if np.array_equal(offset, np.eye(4)):
            return nominal, nominal
        body = self.link_pose(d.HEAD_CAMERA_BODY)
        return nominal, body @ offset @ np.linalg.inv(body) @ nominal

    def _render(self, T: np.ndarray, extend: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(rgb, depth) from ``T`` with the head camera's K; ``extend`` px more columns past the
        right border (> 0) or the left one (< 0)."""
        w, h = self.camera_size
        K = self.K
        if extend < 0:
            K = K.copy()
            K[0, 2] -= extend
        engine = p.ER_BULLET_HARDWARE_OPENGL if self.renderer == "egl" else p.ER_TINY_RENDERER
        return render(self.client, K, T, w + abs(extend), h, lighting=self.lighting,
                      near=0.05, far=d.HEAD_CAMERA.max_depth, renderer=engine)

    def render_camera(self, camera: str, seq: int | None = None) -> CameraImage:
        """Render ``left`` or ``right`` of the head stereo pair at the current state."""
        if camera not in ("left", "right"):
            raise KeyError(camera)
        return self.render_cameras((camera,), seq)[camera]

    def render_cameras(self, cameras=("left", "right"), seq: int | None = None,
                       reuse_depth: bool = False) -> dict[str, CameraImage]:
        """Render the named head cameras; ``seq`` numbers the frame (its noise stream; default
        the physics tick). Published ``T_world_camera`` is the nominal pose. With the zed2
        sensor a camera's stereo depth needs no render of its partner: what the partner sees
        is reconstructed from the camera's own render, continued past the image border on the
        partner's side (sensor.matchable).

        ``reuse_depth`` (zed2; the realtime sim's ``depth_every``): a camera whose stereo depth
        was computed since the last reset gets that last stereo depth with its new RGB (the
        depth model is skipped); otherwise (and with the ideal sensor) this is ignored."""
        seq = self.tick if seq is None else int(seq)
        w = self.camera_size[0]
        out = {}
        for name in cameras:
            nominal, true = self.camera_poses(name)
            if self.sensor != "zed2":
                rgb, depth = self._render(true)
                out[name] = CameraImage(name, rgb, depth, self.K, nominal)
                continue
            rng = frame_rng(self.scene, name, seq)
            rgb_noise, depth_noise = self.noise_field().sample(rng)
            # The partner sits at +x of the left camera, -x of the right one: the render goes on
            # past the border on its side, where the partner sees what this camera does not
            # (rendered so whether or not the depth is computed: the frame's image is the same).
            side = +1 if name == "left" else -1
            m = round(zed.BEYOND_FRACTION * w)
            rgb, depth = self._render(true, side * m)
            image = slice(0, w) if side > 0 else slice(m, m + w)
            rgb = np.ascontiguousarray(rgb[:, image])
            if reuse_depth and name in self._stereo_depth:
                out[name] = CameraImage(name, zed.apply_rgb(rgb, self.exposure, rgb_noise),
                                        self._stereo_depth[name].copy(), self.K, nominal)
                continue
            beyond = depth[:, w:] if side > 0 else depth[:, :m]
            depth = np.ascontiguousarray(depth[:, image])
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            rgb = zed.apply_rgb(rgb, self.exposure, rgb_noise)
            depth = zed.stereo_depth(depth, None, gray, self.K, d.HEAD_CAMERA.baseline, side, rng,
                                     noise=depth_noise, beyond=beyond)
            self._stereo_depth[name] = depth.copy()
            out[name] = CameraImage(name, rgb, depth, self.K, nominal)
        return out

    def noise_field(self) -> zed.NoiseField:
        """The scene's unit sensor-noise field (sensor.NoiseField), from the scene's seed."""
        if self._noise is None:
            w, h = self.camera_size
            self._noise = zed.NoiseField(variation_rng(self.scene, "sensor noise"), (h, w))
        return self._noise

    def variation(self) -> dict:
        """The scene's drawn variation (ground truth: for scoring and analysis, never the pipeline)."""
        return {"sensor": self.sensor, "calibration_mode": self.calibration_mode, "physics_mode": self.physics_mode,
                "calibration": self.calibration.to_json(),
                "physics": {name: dyn.to_json() for name, dyn in self.dynamics.items()},
                "exposure": None if self.exposure is None else self.exposure.to_json()}
