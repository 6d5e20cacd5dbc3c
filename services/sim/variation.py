"""What makes one twin scene differ from the nominal robot, as a real cell differs from its model.

Everything here is drawn from the scene's seed, so a scene is the same cell every time it is
loaded (lockstep stays bit-reproducible) and two seeds are two cells:

- **calibration** the pipeline does not know: the head camera's true pose is off its URDF pose by
  a small rigid transform, and each of the 12 arm joints has a zero offset (the physical joint =
  the reported joint + offset). The sim renders from the true pose and moves the physical
  joints; what it publishes (``T_world_camera``, joint state) is the nominal, reported view.
- **physics** of each scene object: mass, lateral friction, restitution about the catalog's value.

The sim alone may import this module: a pipeline service that read these offsets would be
calibrated by an oracle (tests/test_variation.py checks every service's imports). Ground truth
(``sim/ground_truth``, denied to the pipeline by the router) reports them for analysis.

Random streams: ``variation_rng(scene, tag)`` is seeded by sha256 of (task, split, seed, tag),
independent of the scene's own draw (shared/objects/scenes.py scene_rng) and of each other, so
adding a draw under a new tag changes no existing one. Per-frame noise comes from
``frame_rng(scene, camera, seq)``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from services.sim.revision import CALIBRATIONS
from shared.objects.catalog import load_catalog
from shared.objects.scenes import Scene
from shared.robot import description as d

PHYSICS_MODES = ("drawn", "nominal")

# Head camera mount: hand-eye calibration of a stereo head against the arms typically leaves
# residuals of 1-3 mm and 0.1-0.3 degrees, and a head mount settles by about as much over weeks
# of use. sigma per axis, clipped at CLIP_SIGMA sigma (no scene draws a gross miscalibration).
CAMERA_TRANSLATION_SIGMA_M = 0.002
CAMERA_ROTATION_SIGMA_DEG = 0.2
# Arm joint zero offsets: encoder zeroing of the RM65's joints by eye against the zero marks is
# good to a few tenths of a degree; 0.15 deg sigma puts 12 joints' errors together at ~1-3 mm
# at the palm, the order of what OFA's closed-loop policy has to absorb on a real arm.
JOINT_OFFSET_SIGMA_DEG = 0.15
CLIP_SIGMA = 2.5

# Object physics, as factors of the catalog value (catalog.json) and absolute restitution.
# Mass x0.8-1.25 (log-uniform, symmetric in ratio): a real cup, mug or bottle of the same kind
# varies by this much (wall thickness, glaze, fill). Friction x0.85-1.2: surfaces differ by
# finish and dust; the lower bound stays above what the hands need (the catalog's 1.0 against
# the fingertips' HAND_FRICTION 1.5 combines to 1.5; at x0.85 to 1.28, still far above the
# ~0.3 a 4-finger power grasp of a 0.35 kg can needs), so a grasp that holds on the nominal
# object holds on every drawn one. Restitution 0-0.2: plastic, ceramic and metal on a wooden
# table top bounce a little when dropped; 0 for the plush (compliant fleece) and the book.
MASS_FACTOR = (0.8, 1.25)
FRICTION_FACTOR = (0.85, 1.2)
RESTITUTION = (0.0, 0.2)
NO_BOUNCE_CATEGORIES = ("plush",)
NO_BOUNCE_OBJECTS = ("book",)


def _digest(*parts) -> bytes:
    return hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()


def scene_digest(scene: Scene) -> bytes:
    """The scene's identity for the twin's draws: (task, split, seed)."""
    return _digest("ofa-twin", scene.task, scene.split, scene.seed)


def variation_rng(scene: Scene, tag: str) -> np.random.Generator:
    """The per-scene random stream named ``tag`` (one per kind of draw)."""
    return np.random.default_rng(int.from_bytes(_digest(scene_digest(scene).hex(), tag)[:16], "little"))


def frame_rng(scene: Scene, camera: str, seq: int) -> np.random.Generator:
    """The random stream of one camera frame (its read noise, its depth noise)."""
    return np.random.default_rng(int.from_bytes(_digest(scene_digest(scene).hex(), "frame", camera, seq)[:16],
                                                "little"))


def strong(split: str) -> bool:
    """The "background" split varies the look strongly; every other split ("in", "position",
    "instance", …) moderately."""
    return split == "background"


def _clipped_normal(rng: np.random.Generator, sigma: float, size) -> np.ndarray:
    return np.clip(rng.normal(0.0, sigma, size), -CLIP_SIGMA * sigma, CLIP_SIGMA * sigma)


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rotvec))
    if angle == 0.0:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@dataclass(frozen=True)
class Calibration:
    """The sim's truth about the robot that its published model does not know."""

    camera_offset: np.ndarray   # 4x4: true head-camera body pose in the nominal body frame
    joint_offsets: np.ndarray   # (24,) rad, physical - reported (0 for the hand actuators)

    @property
    def exact(self) -> bool:
        return not self.joint_offsets.any() and np.array_equal(self.camera_offset, np.eye(4))

    def to_json(self) -> dict:
        return {"camera_offset": self.camera_offset.tolist(),
                "joint_offsets": dict(zip(d.CANONICAL_JOINT_NAMES, self.joint_offsets.tolist()))}


EXACT = Calibration(np.eye(4), np.zeros(d.CANONICAL_DOF))


def draw_calibration(scene: Scene, mode: str = "drawn") -> Calibration:
    if mode not in CALIBRATIONS:
        raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {mode!r}")
    if mode == "exact":
        return EXACT
    rng = variation_rng(scene, "calibration")
    T = np.eye(4)
    T[:3, 3] = _clipped_normal(rng, CAMERA_TRANSLATION_SIGMA_M, 3)
    T[:3, :3] = _rotation(_clipped_normal(rng, math.radians(CAMERA_ROTATION_SIGMA_DEG), 3))
    offsets = np.zeros(d.CANONICAL_DOF)
    for side in d.SIDES:
        arm = d.arm_slice(side)
        offsets[arm] = _clipped_normal(rng, math.radians(JOINT_OFFSET_SIGMA_DEG), arm.stop - arm.start)
    return Calibration(T, offsets)


@dataclass(frozen=True)
class ObjectDynamics:
    mass: float               # kg
    lateral_friction: float
    restitution: float

    def to_json(self) -> dict:
        return {"mass": self.mass, "lateral_friction": self.lateral_friction, "restitution": self.restitution}


def nominal_dynamics(name: str) -> ObjectDynamics:
    obj = load_catalog().get(name)
    return ObjectDynamics(float(obj.mass), float(obj.friction.lateral), 0.0)


def draw_physics(scene: Scene, mode: str = "drawn") -> dict[str, ObjectDynamics]:
    """Dynamics of each scene object (by name); "nominal" is the catalog's, restitution 0."""
    if mode not in PHYSICS_MODES:
        raise ValueError(f"physics must be one of {PHYSICS_MODES}, got {mode!r}")
    catalog = load_catalog()
    out = {}
    for obj in scene.objects:   # one stream per object: a scene's other objects do not shift its draw
        nominal = nominal_dynamics(obj.name)
        if mode == "nominal":
            out[obj.name] = nominal
            continue
        rng = variation_rng(scene, f"physics/{obj.name}")
        mass = nominal.mass * math.exp(rng.uniform(math.log(MASS_FACTOR[0]), math.log(MASS_FACTOR[1])))
        friction = nominal.lateral_friction * rng.uniform(*FRICTION_FACTOR)
        entry = catalog.get(obj.name)
        bounce = entry.compliance is None and entry.category not in NO_BOUNCE_CATEGORIES \
            and obj.name not in NO_BOUNCE_OBJECTS
        restitution = rng.uniform(*RESTITUTION) if bounce else 0.0
        out[obj.name] = ObjectDynamics(mass, friction, restitution)
    return out
