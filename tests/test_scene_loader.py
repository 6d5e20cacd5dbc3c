"""Scenes in PyBullet: bodies, mesh-frame poses, resting stability, table look, lighting."""

import numpy as np
import pybullet as p
import pytest

from services.sim.scene_loader import (camera_lighting, load_scene, object_pose, remove_scene,
                                       set_object_pose)
from shared.geometry import quat_to_matrix, rotation_angle
from shared.objects.scenes import make_scene, tasks
from shared.workcell import TABLE


@pytest.fixture()
def client():
    cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    p.setTimeStep(1 / 240, physicsClientId=cid)
    yield cid
    p.disconnect(cid)


def _pose_error(client, body, position, quat_xyzw):
    actual_position, actual_quat = object_pose(client, body)
    return (np.linalg.norm(actual_position - np.asarray(position)),
            rotation_angle(quat_to_matrix(actual_quat), quat_to_matrix(quat_xyzw)))


@pytest.mark.parametrize("task", list(tasks()))
def test_objects_load_at_their_mesh_pose_and_rest_stably(client, task):
    """Placed exactly (< 1 mm), then 1 s at 240 Hz moves nothing by 2 mm or 1 degree."""
    scene = make_scene(task, "background", 2)
    bodies = load_scene(client, scene)
    assert set(bodies) == {"table", *(o.name for o in scene.objects)}
    for obj in scene.objects:
        distance, angle = _pose_error(client, bodies[obj.name], obj.position, obj.quat_xyzw)
        assert distance < 1e-3 and angle < 1e-3
    for _ in range(240):
        p.stepSimulation(physicsClientId=client)
    for obj in scene.objects:
        distance, angle = _pose_error(client, bodies[obj.name], obj.position, obj.quat_xyzw)
        assert distance < 2e-3 and np.degrees(angle) < 1.0, f"{obj.name} moved"


def test_object_pose_is_the_mesh_frame_not_the_centre_of_mass(client):
    bodies = load_scene(client, make_scene("take_mug", "in", 0))
    mug = bodies["mug"]
    target = ([0.5, -0.1, 0.9], p.getQuaternionFromEuler([0.3, -0.2, 1.0]))
    set_object_pose(client, mug, *target)
    distance, angle = _pose_error(client, mug, *target)
    assert distance < 1e-6 and angle < 1e-6
    com, _ = p.getBasePositionAndOrientation(mug, physicsClientId=client)
    assert np.linalg.norm(np.subtract(com, target[0])) > 0.02  # what a naive reading returns
    assert object_pose(client, mug)[1][3] >= 0


def test_table_top_is_where_the_work_cell_says(client):
    load_scene(client, make_scene("grasp_cup", "in", 0))
    for x, y in [(0.3, -0.5), (0.65, 0.0), (1.0, 0.55)]:
        hit = p.rayTest((x, y, 2.0), (x, y, 0.0), physicsClientId=client)[0]
        assert hit[3][2] == pytest.approx(TABLE.top_z, abs=1e-4)


def test_remove_scene_removes_every_body(client):
    bodies = load_scene(client, make_scene("lift_tray", "background", 1))
    remove_scene(client, bodies)
    assert p.getNumBodies(physicsClientId=client) == 0


def _render_table_corner(client, lighting):
    """A top view of a bare corner of the table (no objects are placed there)."""
    view = p.computeViewMatrix([0.95, 0.5, 1.2], [0.95, 0.5, 0.75], [1, 0, 0])
    projection = p.computeProjectionMatrixFOV(20, 1.0, 0.05, 5.0)
    rgb = p.getCameraImage(32, 32, view, projection, renderer=p.ER_TINY_RENDERER,
                           physicsClientId=client, **camera_lighting(lighting))[2]
    return np.asarray(rgb, dtype=np.float64).reshape(32, 32, 4)[..., :3]


def test_table_texture_and_tint_are_applied_and_each_texture_loaded_once(client):
    textures = {}
    scenes = [make_scene("grasp_cup", "background", seed) for seed in range(8)]
    for scene in scenes:
        bodies = load_scene(client, scene, textures)
        shape = p.getVisualShapeData(bodies["table"], physicsClientId=client)[0]
        assert shape[7] == pytest.approx(scene.table.rgba)
        if scene.table.texture in ("checker", "stripes"):  # high-contrast patterns show
            assert _render_table_corner(client, scene.lighting).std(axis=(0, 1)).max() > 30
        remove_scene(client, bodies)
    assert set(textures) == {s.table.texture_path for s in scenes}
    assert len(set(textures.values())) == len(textures)
    plain = make_scene("grasp_cup", "in", 0)
    bodies = load_scene(client, plain, textures)
    assert p.getVisualShapeData(bodies["table"], physicsClientId=client)[0][7] == \
        pytest.approx(plain.table.rgba)
    assert _render_table_corner(client, plain.lighting).std(axis=(0, 1)).max() < 3


def test_lighting_renders_differently(client):
    """The scene's light is accepted by TinyRenderer and changes the image."""
    scene = make_scene("grasp_cup", "in", 0)
    load_scene(client, scene)
    view = p.computeViewMatrix([0.1, 0, 1.4], [0.55, 0, 0.75], [1, 0, 0])
    projection = p.computeProjectionMatrixFOV(60, 1.0, 0.05, 5.0)

    def render(lighting):
        rgb = p.getCameraImage(48, 48, view, projection, renderer=p.ER_TINY_RENDERER,
                               physicsClientId=client, **camera_lighting(lighting))[2]
        return np.asarray(rgb, dtype=np.float64).reshape(48, 48, 4)[..., :3]

    other = make_scene("grasp_cup", "background", 0).lighting
    assert np.abs(render(scene.lighting) - render(other)).mean() > 5


@pytest.mark.parametrize("task, height, half_width", [
    ("grasp_cup", 0.06, 0.037), ("take_mug", 0.05, 0.041), ("hold_scanner", 0.06, 0.018),
    ("catch_loopy", 0.06, 0.06), ("pinch_toy", 0.012, 0.015), ("grasp_sanitizer", 0.07, 0.034),
])
def test_friction_lets_two_pads_lift_the_object(client, task, height, half_width):
    """Two 4 x 3 cm pads squeezing across y with at most 15 N lift the object 5 cm."""
    scene = make_scene(task, "in", 0, placement={tasks()[task].object: {"xy": [0.5, -0.2],
                                                                         "yaw": 0.0}})
    body = load_scene(client, scene)[scene.target.name]
    pad_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.005, 0.015],
                                       physicsClientId=client)
    pads = []
    for side in (1, -1):
        start = np.array([0.5, -0.2 + side * (half_width + 0.02), TABLE.top_z + height])
        pad = p.createMultiBody(0.2, pad_shape, -1, start, physicsClientId=client)
        p.changeDynamics(pad, -1, lateralFriction=1.0, physicsClientId=client)
        pads.append((side, start, p.createConstraint(pad, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0],
                                                     [0, 0, 0], start, physicsClientId=client)))
    start_z = object_pose(client, body)[0][2]
    for step in range(480):
        lift = np.clip((step - 120) / 120, 0.0, 1.0) * 0.05
        for side, start, constraint in pads:  # aim 1 cm into the object: squeeze
            target = start + [0.0, -side * (0.02 + 0.01), lift]
            p.changeConstraint(constraint, target, maxForce=15.0, physicsClientId=client)
        p.stepSimulation(physicsClientId=client)
    assert object_pose(client, body)[0][2] - start_z > 0.045
