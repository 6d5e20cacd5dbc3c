"""The twin's per-scene variation: calibration errors only the sim knows, object physics drawn
within stated ranges, and no pipeline service that could read them."""

import ast
import math
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from services.sim import variation as v
from services.sim.world import SimWorld
from shared.objects.catalog import load_catalog
from shared.objects.scenes import make_scene, tasks
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ("perception", "planner", "policy", "robot", "supervisor")


def imported_modules(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{alias.name}" for alias in node.names}
    return out


def test_no_pipeline_service_imports_the_variation():
    files = [f for s in PIPELINE for f in (ROOT / "services" / s).rglob("*.py")]
    assert files
    for f in files:
        bad = {m for m in imported_modules(f) if m.startswith("services.sim")}
        assert not bad, f"{f.relative_to(ROOT)} imports {bad}: only the sim may know its calibration"


def test_calibration_draws_are_small_reproducible_and_per_scene():
    scenes = [make_scene("grasp_cup", "in", s) for s in range(50)]
    draws = [v.draw_calibration(s) for s in scenes]
    for c in draws:
        t = c.camera_offset[:3, 3]
        assert np.all(np.abs(t) <= v.CLIP_SIGMA * v.CAMERA_TRANSLATION_SIGMA_M + 1e-12)
        angle = math.degrees(math.acos(np.clip((np.trace(c.camera_offset[:3, :3]) - 1) / 2, -1, 1)))
        assert angle <= math.sqrt(3) * v.CLIP_SIGMA * v.CAMERA_ROTATION_SIGMA_DEG + 1e-9
        arms = np.r_[c.joint_offsets[d.arm_slice("left")], c.joint_offsets[d.arm_slice("right")]]
        assert np.count_nonzero(arms) == 12 and np.count_nonzero(c.joint_offsets) == 12
        assert np.all(np.abs(np.degrees(arms)) <= v.CLIP_SIGMA * v.JOINT_OFFSET_SIGMA_DEG + 1e-9)
    assert np.array_equal(v.draw_calibration(scenes[3]).joint_offsets, draws[3].joint_offsets)
    assert not np.array_equal(draws[0].joint_offsets, draws[1].joint_offsets)
    all_t = np.array([c.camera_offset[:3, 3] for c in draws])
    assert 0.5 * v.CAMERA_TRANSLATION_SIGMA_M < all_t.std() < 1.5 * v.CAMERA_TRANSLATION_SIGMA_M
    assert v.draw_calibration(scenes[0], "exact").exact


def test_the_camera_renders_from_the_true_pose_and_publishes_the_nominal_one():
    scene = make_scene("grasp_cup", "in", 1000)
    worlds = [SimWorld(renderer="tiny", camera_size=(320, 180), sensor="ideal", calibration=c) for c in ("drawn", "exact")]
    try:
        for w in worlds:
            w.reset(scene)
        drawn, exact = (w.render_camera("left") for w in worlds)
        nominal = worlds[1].link_pose(d.HEAD_CAMERA_LEFT)
        assert np.array_equal(drawn.T_world_camera, nominal) and np.array_equal(exact.T_world_camera, nominal)
        _, true = worlds[0].camera_poses("left")
        assert 1e-4 < np.linalg.norm(true[:3, 3] - nominal[:3, 3]) < 0.01
        assert (drawn.rgb != exact.rgb).any(axis=2).mean() > 0.01
        assert not np.array_equal(drawn.depth, exact.depth)
        # Both cameras move as one rigid head: the baseline is unchanged.
        left, right = worlds[0].camera_poses("left")[1], worlds[0].camera_poses("right")[1]
        np.testing.assert_allclose((np.linalg.inv(left) @ right)[:3, 3], [d.HEAD_CAMERA.baseline, 0, 0], atol=1e-9)
    finally:
        for w in worlds:
            w.close()


def test_a_joint_target_reaches_target_plus_offset_while_the_state_reports_the_target():
    kin = RobotKinematics()
    w = SimWorld(renderer="tiny", camera_size=(320, 180))
    try:
        w.reset(make_scene("grasp_cup", "in", 1000))
        offsets = w.calibration.joint_offsets
        q = d.initial_configuration().copy()
        q[d.arm_slice("right")] += 0.1
        w.set_targets(q)
        w.step(480)
        reported, _ = w.joint_state()
        arm = d.arm_slice("right")
        np.testing.assert_allclose(reported[arm], q[arm], atol=2e-3)
        assert np.array_equal(w.targets, q)
        frame = d.palm_frame("right")
        physical = w.link_pose(frame)
        at_nominal = kin.frame_pose(q, frame)
        at_true = kin.frame_pose(q + offsets, frame)
        miss = np.linalg.norm(physical[:3, 3] - at_nominal[:3, 3])
        assert np.linalg.norm(physical[:3, 3] - at_true[:3, 3]) < 0.3 * miss
        assert 2e-4 < miss < 0.02
        # teleport: the physical joint at q + offset, reported q
        w.teleport(q)
        reported, _ = w.joint_state()
        np.testing.assert_allclose(reported, q, atol=1e-12)
        physical_q = np.array([s[0] for s in p.getJointStates(w.robot, w.canonical_ids, physicsClientId=w.client)])
        np.testing.assert_allclose(physical_q, q + offsets, atol=1e-12)
    finally:
        w.close()


def test_physics_draws_stay_in_their_ranges():
    catalog = load_catalog()
    for task in tasks():
        for seed in range(30):
            scene = make_scene(task, "in", seed)
            for name, dyn in v.draw_physics(scene).items():
                obj = catalog.get(name)
                assert v.MASS_FACTOR[0] <= dyn.mass / obj.mass <= v.MASS_FACTOR[1]
                assert v.FRICTION_FACTOR[0] <= dyn.lateral_friction / obj.friction.lateral <= v.FRICTION_FACTOR[1]
                assert v.RESTITUTION[0] <= dyn.restitution <= v.RESTITUTION[1]
                if obj.compliance is not None:
                    assert dyn.restitution == 0.0
            nominal = v.draw_physics(scene, "nominal")
            assert all(n.mass == catalog.get(k).mass for k, n in nominal.items())


@pytest.mark.parametrize("physics", ["drawn", "nominal"])
def test_physics_values_are_applied_to_the_bodies(physics):
    w = SimWorld(renderer="tiny", camera_size=(320, 180), physics=physics)
    try:
        scene = make_scene("catch_loopy", "in", 1001)
        w.reset(scene)
        catalog = load_catalog()
        for name, dyn in w.dynamics.items():
            info = p.getDynamicsInfo(w.bodies[name], -1, physicsClientId=w.client)
            assert info[0] == pytest.approx(dyn.mass) and info[1] == pytest.approx(dyn.lateral_friction)
            if physics == "nominal":
                assert info[0] == pytest.approx(catalog.get(name).mass)
            else:
                assert info[5] == pytest.approx(dyn.restitution)
        assert any(dyn.mass != catalog.get(n).mass for n, dyn in w.dynamics.items()) == (physics == "drawn")
        report = w.variation()
        assert set(report["physics"]) == {o.name for o in scene.objects}
        assert len(report["calibration"]["joint_offsets"]) == d.CANONICAL_DOF
    finally:
        w.close()
