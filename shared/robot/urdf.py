"""Writes the platform's URDF from `description` (facts) and `shapes` (geometry).

    python -m shared.robot.urdf        # regenerates shared/robot/data/ofa_dual_arm.urdf

The committed file is this generator's output byte for byte (a test checks it), so the facts
live in one place. Coupled hand joints are `<mimic>` joints: pinocchio reads them (each hand
then has 6 configuration variables); PyBullet ignores them and the sim couples them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from shared.robot import description as d
from shared.robot import shapes

ROBOT_NAME = "ofa_dual_arm"
URDF_PATH = Path(__file__).resolve().parent / "data" / f"{ROBOT_NAME}.urdf"


# ---------------------------------------------------------------------------------------------
# XML fragments
# ---------------------------------------------------------------------------------------------


def _num(value: float, decimals: int = 9) -> str:
    """Deterministic text for a float; nm / nrad resolution, no '-0.0'."""
    return repr(round(float(value), decimals) + 0.0)


def _vec(values, decimals: int = 9) -> str:
    return " ".join(_num(v, decimals) for v in values)


def _origin(origin: d.Origin) -> str:
    return f'<origin xyz="{_vec(origin.xyz)}" rpy="{_vec(origin.rpy)}"/>'


def _geometry(shape: shapes.Shape) -> str:
    if shape.kind == "box":
        return f'<box size="{_vec(shape.size)}"/>'
    if shape.kind == "cylinder":
        radius, length = shape.size
        return f'<cylinder radius="{_num(radius)}" length="{_num(length)}"/>'
    return f'<sphere radius="{_num(shape.size[0])}"/>'


def _placed_geometry(shape: shapes.Shape) -> list[str]:
    return [f"      {_origin(shape.origin)}", f"      <geometry>{_geometry(shape)}</geometry>"]


def _visual(shape: shapes.Shape) -> list[str]:
    rgba = _vec(shapes.MATERIALS[shape.material], 3)
    material = f'      <material name="{shape.material}"><color rgba="{rgba}"/></material>'
    return ["    <visual>", *_placed_geometry(shape), material, "    </visual>"]


def _collision(shape: shapes.Shape) -> list[str]:
    return ["    <collision>", *_placed_geometry(shape), "    </collision>"]


def _inertial(inertial: shapes.Inertial) -> list[str]:
    entries = {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2), "izz": (2, 2)}
    tensor = " ".join(f'{name}="{inertial.tensor[i, j] + 0.0:.6g}"' for name, (i, j) in entries.items())
    return ["    <inertial>", f'      <origin xyz="{_vec(inertial.centre)}" rpy="0.0 0.0 0.0"/>',
            f'      <mass value="{_num(inertial.mass)}"/>', f"      <inertia {tensor}/>", "    </inertial>"]


_MASSLESS = shapes.Inertial(0.0, (0.0, 0.0, 0.0), np.zeros((3, 3)))


def _link(name: str, parts: tuple[shapes.Shape, ...] = (), mass: float = 0.0) -> list[str]:
    """A link with its shapes; without shapes it is a pure frame (zero mass, which PyBullet
    accepts silently, unlike a missing <inertial>)."""
    inertial = shapes.inertial_of(parts, mass) if parts else _MASSLESS
    lines = [f'  <link name="{name}">', *_inertial(inertial)]
    for shape in parts:
        lines += _visual(shape)
    for shape in parts:
        if shape.collides:
            lines += _collision(shape)
    return [*lines, "  </link>"]


def _fixed_joint(parent: str, child: str, origin: d.Origin = d.Origin()) -> list[str]:
    return [f'  <joint name="{child}_joint" type="fixed">', f'    <parent link="{parent}"/>',
            f'    <child link="{child}"/>', f"    {_origin(origin)}", "  </joint>"]


def _revolute_joint(name: str, parent: str, child: str, origin: d.Origin, axis, limits: d.JointLimits,
                    coupling: tuple[str, d.Coupling] | None = None) -> list[str]:
    lines = [f'  <joint name="{name}" type="revolute">', f'    <parent link="{parent}"/>',
             f'    <child link="{child}"/>', f"    {_origin(origin)}", f'    <axis xyz="{_vec(axis)}"/>',
             f'    <limit lower="{_num(limits.lower)}" upper="{_num(limits.upper)}" '
             f'effort="{_num(limits.effort)}" velocity="{_num(limits.velocity)}"/>']
    if coupling is not None:
        driver, c = coupling
        lines.append(f'    <mimic joint="{driver}" multiplier="{_num(c.multiplier)}" '
                     f'offset="{_num(c.offset)}"/>')
    return [*lines, "  </joint>"]


# ---------------------------------------------------------------------------------------------
# The robot, part by part
# ---------------------------------------------------------------------------------------------


def _platform() -> list[str]:
    lines = []
    for name, (parts, mass) in shapes.platform_links().items():
        lines += _link(name, parts, mass)
        if name != d.BASE_LINK:
            lines += _fixed_joint(d.BASE_LINK, name)
    return lines


def _arm(side: str) -> list[str]:
    base = d.arm_link_name(side, 0)
    lines = [*_link(base, shapes.arm_shapes(0), d.RM65_BASE_MASS),
             *_fixed_joint(d.TORSO_LINK, base, d.ARM_MOUNTS[side])]
    for number, (origin, limits, mass) in enumerate(
            zip(d.RM65_JOINT_ORIGINS, d.ARM_JOINT_LIMITS, d.RM65_LINK_MASSES), start=1):
        link = d.arm_link_name(side, number)
        lines += _link(link, shapes.arm_shapes(number), mass)
        lines += _revolute_joint(d.arm_joint_names(side)[number - 1], d.arm_link_name(side, number - 1), link,
                                 origin, (0.0, 0.0, 1.0), limits)
    wrist = d.wrist_frame(side)
    return [*lines, *_link(wrist), *_fixed_joint(d.arm_link_name(side, d.ARM_DOF), wrist)]


def _hand(side: str) -> list[str]:
    base, masses = d.hand_base_frame(side), shapes.hand_link_masses()
    # On link_6 itself rather than on the wrist frame, so that hand and flange are parent and
    # child, whose contact PyBullet's self-collision skips.
    lines = [*_link(base, shapes.hand_base_shapes(side), masses[""]),
             *_fixed_joint(d.arm_link_name(side, d.ARM_DOF), base, d.HAND_MOUNT)]
    for joint in d.hand_joints(side):
        name = f"{side}_{joint.name}"
        parent = base if not joint.parent else d.hand_link_name(f"{side}_{joint.parent}")
        coupling = None if joint.coupling is None else (f"{side}_{joint.coupling.actuator}", joint.coupling)
        link = d.hand_link_name(name)
        lines += _link(link, shapes.hand_link_shapes(side, joint.name), masses[joint.name])
        lines += _revolute_joint(name, parent, link, joint.origin, joint.axis, joint.limits(), coupling)
    lines += [*_link(d.palm_frame(side)), *_fixed_joint(base, d.palm_frame(side), d.palm_origin(side))]
    for finger, (link, xyz) in d.RIGHT_FINGERTIPS.items():
        tip = d.fingertip_frame(side, finger)
        lines += [*_link(tip), *_fixed_joint(d.hand_link_name(f"{side}_{link}"), tip,
                                             d.Origin(d.hand_point(side, xyz)))]
    return lines


def _head_camera() -> list[str]:
    body = d.HEAD_CAMERA_BODY
    lines = [*_link(body, shapes.camera_shapes(), d.HEAD_CAMERA.mass),
             *_fixed_joint(d.HEAD_LINK, body, d.HEAD_CAMERA_MOUNT)]
    for optical, origin in d.head_camera_optical_origins().items():
        lines += [*_link(optical), *_fixed_joint(body, optical, origin)]
    return lines


def urdf_text() -> str:
    """The whole URDF as text (deterministic)."""
    lines = ['<?xml version="1.0"?>',
             "<!-- Generated by shared/robot/urdf.py from shared/robot/description.py. Do not edit. -->",
             f'<robot name="{ROBOT_NAME}">', *_platform(), *_head_camera()]
    for side in d.SIDES:
        lines += [*_arm(side), *_hand(side)]
    return "\n".join([*lines, "</robot>", ""])


def write_urdf(path: Path = URDF_PATH) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(urdf_text(), encoding="utf-8")
    return path


if __name__ == "__main__":
    print(write_urdf(Path(sys.argv[1]) if len(sys.argv) > 1 else URDF_PATH))
