"""Primitive geometry of every link: collision shapes (what grasps touch), visual colours, and
the inertia each link gets from its shapes.

Sizes are the real robot's outer dimensions, rounded (RM65-B joint modules ~90 / 75 / 64 mm
across, Inspire RH56 palm ~78 mm wide and ~34 mm thick, fingers ~16 mm). URDF has no capsule:
a fingertip is a cylinder ending in a sphere. Every shape is given in its link's frame; hand
shapes are given for the right hand and mirrored for the left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from shared.geometry import rpy_to_matrix
from shared.robot import description as d

# Colours (rgba) that read as the robot: white arm tubes, grey actuator housings, a dark hand.
MATERIALS: dict[str, tuple[float, float, float, float]] = {
    "arm_white": (0.90, 0.90, 0.92, 1.0),
    "joint_grey": (0.42, 0.44, 0.48, 1.0),
    "hand_dark": (0.16, 0.16, 0.18, 1.0),
    "finger_grey": (0.62, 0.63, 0.66, 1.0),
    "torso_blue": (0.22, 0.32, 0.46, 1.0),
    "base_grey": (0.28, 0.28, 0.30, 1.0),
    "camera_black": (0.05, 0.05, 0.06, 1.0),
    "lens_blue": (0.15, 0.25, 0.60, 1.0),
}


@dataclass(frozen=True)
class Shape:
    """A URDF primitive. size: box (x, y, z); cylinder (radius, length) along its z; sphere (r,)."""

    kind: str
    size: tuple[float, ...]
    origin: d.Origin = d.Origin()
    material: str = "arm_white"
    collides: bool = True   # False: visual detail only

    def volume(self) -> float:
        if self.kind == "box":
            return math.prod(self.size)
        if self.kind == "cylinder":
            radius, length = self.size
            return math.pi * radius**2 * length
        return 4.0 / 3.0 * math.pi * self.size[0] ** 3

    def unit_inertia(self) -> np.ndarray:
        """Inertia tensor per unit mass about the shape's centre, in the shape's own axes."""
        if self.kind == "box":
            x, y, z = np.square(self.size)
            return np.diag([y + z, x + z, x + y]) / 12.0
        if self.kind == "cylinder":
            radius, length = self.size
            across = (3 * radius**2 + length**2) / 12.0
            return np.diag([across, across, radius**2 / 2.0])
        return np.eye(3) * 0.4 * self.size[0] ** 2


def box(size, xyz=(0.0, 0.0, 0.0), material="arm_white", rpy=(0.0, 0.0, 0.0)) -> Shape:
    return Shape("box", tuple(size), d.Origin(tuple(xyz), tuple(rpy)), material)


def sphere(radius, xyz, material="arm_white") -> Shape:
    return Shape("sphere", (radius,), d.Origin(tuple(xyz)), material)


_AXIS_RPY = {"x": (0.0, math.pi / 2, 0.0), "y": (math.pi / 2, 0.0, 0.0), "z": (0.0, 0.0, 0.0)}


def cylinder(radius, length, axis: str, xyz=(0.0, 0.0, 0.0), material="arm_white", collides=True) -> Shape:
    """A cylinder along a link axis ("x", "y" or "z") centred at xyz."""
    return Shape("cylinder", (radius, length), d.Origin(tuple(xyz), _AXIS_RPY[axis]), material, collides)


def cylinder_between(start, end, radius, material) -> Shape:
    """A cylinder whose axis runs from point `start` to point `end`."""
    start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    direction = end - start
    length = float(np.linalg.norm(direction))
    z = direction / length
    pitch = math.atan2(math.hypot(z[0], z[1]), z[2])    # tilt of the z axis, then its azimuth
    yaw = math.atan2(z[1], z[0])
    centre = tuple(float(c) for c in (start + end) / 2.0)
    return Shape("cylinder", (radius, length), d.Origin(centre, (0.0, pitch, yaw)), material)


def rounded_segment(end, radius, material) -> tuple[Shape, Shape]:
    """A last phalanx from its joint (the link origin) to the tip point `end`: a cylinder ending
    in a sphere that touches `end` (the fingertip pad)."""
    end = np.asarray(end, dtype=float)
    pad_centre = end * (1.0 - radius / np.linalg.norm(end))
    return (cylinder_between((0.0, 0.0, 0.0), pad_centre, radius, material),
            sphere(radius, tuple(pad_centre), material))


def mirrored(shape: Shape) -> Shape:
    """The shape on the left hand (every primitive is symmetric, so M R M suffices)."""
    return replace(shape, origin=d.mirror_origin(shape.origin))


# ---------------------------------------------------------------------------------------------
# Inertia
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Inertial:
    mass: float
    centre: tuple[float, float, float]
    tensor: np.ndarray   # 3x3 about the centre, link axes


def inertial_of(shapes: tuple[Shape, ...], mass: float) -> Inertial:
    """Mass spread at uniform density over the colliding shapes (overlaps counted twice: the
    few-percent error is immaterial for a position-controlled arm)."""
    solids = [s for s in shapes if s.collides]
    volumes = np.array([s.volume() for s in solids])
    masses = mass * volumes / volumes.sum()
    centres = np.array([s.origin.xyz for s in solids])
    centre = masses @ centres / mass
    tensor = np.zeros((3, 3))
    for shape, m, c in zip(solids, masses, centres):
        R = rpy_to_matrix(shape.origin.rpy)
        r = c - centre
        tensor += m * (R @ shape.unit_inertia() @ R.T + (r @ r) * np.eye(3) - np.outer(r, r))
    return Inertial(mass, tuple(float(v) for v in centre), tensor)


# ---------------------------------------------------------------------------------------------
# RM65-B arm (link frames as in description.RM65_JOINT_ORIGINS)
# ---------------------------------------------------------------------------------------------

_R_SHOULDER, _R_ELBOW, _R_WRIST = 0.045, 0.0375, 0.032


def arm_shapes(joint_number: int) -> tuple[Shape, ...]:
    """Shapes of arm link `joint_number` (0 = the fixed base, 1–6 = links moved by joints)."""
    return _ARM_SHAPES[joint_number]


_ARM_SHAPES: tuple[tuple[Shape, ...], ...] = (
    # base: mounting flange and J1 module, 0 … 0.10 along the base z
    (cylinder(0.05, 0.10, "z", (0.0, 0.0, 0.05), "joint_grey"),),
    # link 1: column from the base up to the shoulder housing (link frame at the j2 axis)
    (cylinder(_R_SHOULDER, 0.0955, "z", (0.0, 0.0, -0.0928)),),
    # link 2: shoulder housing (about j2), upper arm along x, elbow housing (about j3)
    (cylinder(_R_SHOULDER, 0.105, "z", material="joint_grey"),
     cylinder(0.035, 0.176, "x", (0.128, 0.0, 0.0)),
     cylinder(_R_ELBOW + 0.003, 0.095, "z", (0.256, 0.0, 0.0), "joint_grey")),
    # link 3: forearm tube along -y toward the wrist
    (cylinder(_R_ELBOW - 0.004, 0.10, "y", (0.0, -0.085, 0.0)),),
    # link 4: end of the forearm (its z is the forearm axis) and the J5 housing (about y)
    (cylinder(_R_ELBOW - 0.004, 0.045, "z", (0.0, 0.0, -0.0525)),
     cylinder(_R_WRIST + 0.003, 0.085, "y", material="joint_grey")),
    # link 5: wrist tube along -y toward the flange
    (cylinder(_R_WRIST, 0.08, "y", (0.0, -0.075, 0.0)),),
    # link 6: J6 output and tool flange, ending at the flange face (z = 0)
    (cylinder(_R_WRIST, 0.029, "z", (0.0, 0.0, -0.0145), "joint_grey"),),
)


# ---------------------------------------------------------------------------------------------
# Inspire RH56 hand (right hand; link frames from description.RIGHT_HAND_JOINTS)
# ---------------------------------------------------------------------------------------------

_PALM_THICKNESS = 0.034
_PALM = (box((_PALM_THICKNESS, 0.105, 0.078),   # its -x face is the palm surface (palm frame)
             (d.PALM_XYZ_RIGHT[0] + _PALM_THICKNESS / 2, -0.0775, -0.0035), "hand_dark"),
         cylinder(0.032, 0.025, "y", (0.0, -0.0125, 0.0), "hand_dark"))   # wrist, on the flange
# Curled fingers converge: these leave adjacent fingertips apart when the hand closes. The last
# phalanges are 5% slimmer.
_FINGER_RADIUS = {"thumb": 0.0095, "index": 0.0082, "middle": 0.0082, "ring": 0.0079, "little": 0.0075}
_TIP_ON_LINK = dict(d.RIGHT_FINGERTIPS.values())   # last link → its fingertip point


def _next_joint_xyz(joint_name: str) -> tuple[float, float, float]:
    child = next(j for j in d.RIGHT_HAND_JOINTS if j.parent == joint_name)
    return child.origin.xyz


def _right_hand_link_shapes(joint: d.HandJoint) -> tuple[Shape, ...]:
    if joint.name == "thumb_rotation":   # the thumb's base knuckle, at the palm's edge
        return (sphere(0.011, (-0.0044, 0.0054, -0.0046), "hand_dark"),)
    radius = _FINGER_RADIUS[joint.name.split("_")[0]]    # "thumb_bend" → "thumb"
    if joint.name in _TIP_ON_LINK:
        return rounded_segment(_TIP_ON_LINK[joint.name], 0.95 * radius, "finger_grey")
    return (cylinder_between((0.0, 0.0, 0.0), _next_joint_xyz(joint.name), radius, "finger_grey"),)


def hand_base_shapes(side: str) -> tuple[Shape, ...]:
    return _PALM if d.check_side(side) == "right" else tuple(mirrored(s) for s in _PALM)


def hand_link_shapes(side: str, joint_name: str) -> tuple[Shape, ...]:
    """Shapes of the link moved by hand joint `joint_name` (side-less, e.g. "index")."""
    joint = next(j for j in d.RIGHT_HAND_JOINTS if j.name == joint_name)
    shapes = _right_hand_link_shapes(joint)
    return shapes if d.check_side(side) == "right" else tuple(mirrored(s) for s in shapes)


def hand_link_masses() -> dict[str, float]:
    """The hand's 540 g over its base and links, in proportion to their shapes' volume."""
    volumes = {"": sum(s.volume() for s in _PALM)}
    for joint in d.RIGHT_HAND_JOINTS:
        volumes[joint.name] = sum(s.volume() for s in _right_hand_link_shapes(joint))
    total = sum(volumes.values())
    return {name: d.HAND_MASS * v / total for name, v in volumes.items()}


# ---------------------------------------------------------------------------------------------
# Platform: mobile base, torso with the shoulder plates, head; and the ZED2 body
# ---------------------------------------------------------------------------------------------


def _shoulder_plate(side: str) -> Shape:
    """The plate an arm base bolts onto: its front face is the mount plane."""
    mount = d.ARM_MOUNTS[side]
    normal = rpy_to_matrix(mount.rpy)[:, 2]
    centre = np.asarray(mount.xyz) - 0.02 * normal
    return box((0.13, 0.12, 0.04), tuple(float(c) for c in centre), "torso_blue", rpy=mount.rpy)


def platform_links() -> dict[str, tuple[tuple[Shape, ...], float]]:
    """The fixed links (shapes in base_link = world axes, mass in kg). Masses are not
    published; the base is fixed in every use, so they only need to be plausible."""
    return {
        d.BASE_LINK: ((box((0.60, 0.50, 0.30), (-0.25, 0.0, 0.15), "base_grey"),), 40.0),
        d.TORSO_LINK: ((box((0.18, 0.20, 1.05), (-0.21, 0.0, 0.825), "torso_blue"),
                        box((0.14, 0.42, 0.16), (-0.19, 0.0, 1.17), "torso_blue"),
                        *(_shoulder_plate(side) for side in d.SIDES)), 18.0),
        d.HEAD_LINK: ((box((0.08, 0.08, 0.08), (-0.16, 0.0, 1.395), "base_grey"),   # clear of the torso
                       box((0.13, 0.20, 0.12), (-0.135, 0.0, 1.50), "arm_white")), 2.0),
    }
def camera_shapes() -> tuple[Shape, ...]:
    """The ZED2 body in its own frame, with its two lenses as visual details."""
    size = d.HEAD_CAMERA.body_size
    lens_y = d.HEAD_CAMERA.baseline / 2
    return (box(size, material="camera_black"),
            *(cylinder(0.009, 0.004, "x", (size[0] / 2, y, 0.0), "lens_blue", collides=False)
              for y in (lens_y, -lens_y)))
