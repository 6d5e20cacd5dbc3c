"""Load a Scene (shared/objects/scenes.py) into a PyBullet world, and read object poses back.

Pure PyBullet: every function takes the physics client id. Poses are mesh-frame poses (the
URDF base link frame = the catalog's mesh frame), never PyBullet's centre-of-mass frame, which
`getBasePositionAndOrientation` and `resetBasePositionAndOrientation` use for the base.

The table stands on z = 0; the world (floor plane, robot) is the caller's.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from pathlib import Path

import numpy as np
import pybullet as p

from shared.objects.catalog import load_catalog
from shared.objects.scenes import Lighting, Scene, TableLook
from shared.workcell import TABLE

TABLE_POSITION = ((TABLE.x_min + TABLE.x_max) / 2, (TABLE.y_min + TABLE.y_max) / 2, 0.0)


# Bullet combines two bodies' restitution as their product: the table's 1 makes an object's own
# restitution the one of its contact with the table (the robot's links and the floor keep 0).
TABLE_RESTITUTION = 1.0


def load_scene(client: int, scene: Scene, textures: MutableMapping[Path, int] | None = None,
               dynamics: Mapping | None = None) -> dict[str, int]:
    """Load the table and the scene's objects; returns body ids by name ("table", objects).

    ``dynamics`` (name -> services.sim.variation.ObjectDynamics) replaces the catalog's mass,
    lateral friction and restitution of those objects (see :func:`apply_dynamics`); without it
    the URDFs' (the catalog's) values hold.

    PyBullet cannot unload a texture: pass the same `textures` dict (path -> texture id) to
    every call in one physics world so that each file is loaded once, and a fresh one after
    `resetSimulation` (which invalidates the ids).
    """
    catalog = load_catalog()
    table = p.loadURDF(str(catalog.get("table").urdf_path), TABLE_POSITION, useFixedBase=True,
                       physicsClientId=client)
    _dress_table(client, table, scene.table, {} if textures is None else textures)
    bodies = {"table": table}
    for obj in scene.objects:
        bodies[obj.name] = p.loadURDF(str(catalog.get(obj.name).urdf_path), obj.position,
                                      obj.quat_xyzw, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                      physicsClientId=client)  # places the link frame
    if dynamics is not None:
        apply_dynamics(client, bodies, dynamics)
    return bodies


def apply_dynamics(client: int, bodies: Mapping[str, int], dynamics: Mapping) -> None:
    """Set each named object's mass (its inertia scaled with it: same shape, same density
    distribution), lateral friction and restitution; the table's restitution to
    TABLE_RESTITUTION. Rolling and spinning friction and the compliance stay the URDF's."""
    p.changeDynamics(bodies["table"], -1, restitution=TABLE_RESTITUTION, physicsClientId=client)
    for name, dyn in dynamics.items():
        body = bodies[name]
        info = p.getDynamicsInfo(body, -1, physicsClientId=client)
        scale = dyn.mass / info[0]
        p.changeDynamics(body, -1, mass=dyn.mass, localInertiaDiagonal=[scale * i for i in info[2]],
                         lateralFriction=dyn.lateral_friction, restitution=dyn.restitution,
                         physicsClientId=client)


def _dress_table(client: int, table: int, look: TableLook, textures: MutableMapping[Path, int]):
    if look.texture_path is None:
        p.changeVisualShape(table, -1, rgbaColor=look.rgba, physicsClientId=client)
        return
    if look.texture_path not in textures:
        textures[look.texture_path] = p.loadTexture(str(look.texture_path), physicsClientId=client)
    p.changeVisualShape(table, -1, rgbaColor=look.rgba,
                        textureUniqueId=textures[look.texture_path], physicsClientId=client)


def remove_scene(client: int, bodies: Mapping[str, int]) -> None:
    for body in bodies.values():
        p.removeBody(body, physicsClientId=client)


def _inertial_frame(client: int, body: int):
    """Pose of the centre-of-mass frame in the base link frame."""
    return p.getDynamicsInfo(body, -1, physicsClientId=client)[3:5]


def object_pose(client: int, body: int) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion xyzw with w >= 0) of the body's mesh frame in world."""
    com_position, com_orientation = p.getBasePositionAndOrientation(body, physicsClientId=client)
    position, orientation = p.multiplyTransforms(
        com_position, com_orientation, *p.invertTransform(*_inertial_frame(client, body)))
    quat = np.array(orientation)
    return np.array(position), (-quat if quat[3] < 0 else quat)


def set_object_pose(client: int, body: int, position, quat_xyzw) -> None:
    """Teleport a body so that its mesh frame is at (position, quat_xyzw) in world."""
    com = p.multiplyTransforms(position, quat_xyzw, *_inertial_frame(client, body))
    p.resetBasePositionAndOrientation(body, *com, physicsClientId=client)


def camera_lighting(lighting: Lighting) -> dict:
    """The scene's light as keyword arguments of `pybullet.getCameraImage` (TinyRenderer)."""
    return {"lightDirection": list(lighting.direction), "lightColor": list(lighting.color),
            "lightDistance": lighting.distance, "shadow": int(lighting.shadow),
            "lightAmbientCoeff": lighting.ambient, "lightDiffuseCoeff": lighting.diffuse,
            "lightSpecularCoeff": lighting.specular}
