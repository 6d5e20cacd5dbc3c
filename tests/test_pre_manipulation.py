"""Pre-manipulation poses (paper Eq. 1): the offsets data, Eq. 1 itself, mirroring, symmetry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared import pre_manipulation as pm
from shared.geometry import make_transform, rotation_angle, rpy_to_matrix, transform_from_pose
from shared.objects.catalog import Symmetry, load_catalog
from shared.objects.scenes import make_scene, task_spec, tasks
from shared.robot import description as d
from shared.robot.kinematics import IKOptions, robot_kinematics


def yaw_pose(x, y, z, yaw):
    return make_transform(rpy_to_matrix((0.0, 0.0, yaw)), (x, y, z))


def test_eq1_for_known_inputs():
    # An object turned 90 degrees about z at (0.5, -0.2, 0.75); an offset 0.1 m along the
    # object's x with the palm turned -90 degrees about the object's x.
    T_o = yaw_pose(0.5, -0.2, 0.75, math.pi / 2)
    delta = make_transform(rpy_to_matrix((-math.pi / 2, 0.0, 0.0)), (0.1, 0.0, 0.02))
    T_m = pm.pre_manipulation_pose(T_o, delta)
    # t_m = t_o + R_o Δt_o: the object's x is world +y.
    np.testing.assert_allclose(T_m[:3, 3], [0.5, -0.1, 0.77], atol=1e-12)
    # R_m = R_o ΔR
    np.testing.assert_allclose(T_m[:3, :3], rpy_to_matrix((0, 0, math.pi / 2)) @ rpy_to_matrix((-math.pi / 2, 0, 0)),
                               atol=1e-12)
    np.testing.assert_allclose(T_m, T_o @ delta, atol=1e-12)


def test_cylinder_side_pose_is_the_data_moved_back_by_the_standoff():
    spec = pm.candidate_specs("cylinder", ["right"])[0]
    assert spec.name == "side"
    offset = spec.hands["right"]
    T_o = yaw_pose(0.5, -0.2, 0.75, 0.0)
    [best] = [c for c in pm.pre_manipulation_poses(T_o, "cylinder", None, ["right"]) if c.name == "side"]
    T_m, T_g = best.poses["right"], best.grasps["right"]
    np.testing.assert_allclose(T_g[:3, 3], T_o[:3, 3] + offset.position, atol=1e-12)
    # T_m is the grasp moved back along -normal by the standoff (5 cm).
    np.testing.assert_allclose(T_m[:3, 3], T_g[:3, 3] - 0.05 * T_g[:3, 2], atol=1e-12)
    np.testing.assert_allclose(T_m[:3, :3], T_g[:3, :3], atol=1e-12)
    # Palm upright facing +y (the cup's axis), fingers forward, thumb side (right hand: -y
    # of the palm) up.
    np.testing.assert_allclose(T_m[:3, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T_m[:3, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T_m[:3, 1], [0, 0, -1], atol=1e-12)


def test_every_catalog_category_but_the_table_has_offsets_that_face_the_object():
    catalog = load_catalog()
    wanted = {o.category for o in catalog if o.role != "fixture"}
    assert wanted <= set(pm.categories())
    for category in pm.categories():
        for spec in pm.candidate_specs(category, None):
            for side, offset in spec.hands.items():
                R = offset.rotation
                np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
                assert np.linalg.det(R) == pytest.approx(1.0)
                # a hand clear of the object, within an arm's short reach of it (the scanner's
                # 12 cm: its turned thumb stands 9.6 cm out of the palm)
                assert 0.02 <= offset.standoff <= 0.15, (category, spec.name)
                # The palm faces the object: the middle of every object of the category lies
                # in front of the palm surface.
                for obj in (o for o in catalog if o.category == category):
                    middle = np.array([0.0, 0.0, obj.extents[2] / 2])
                    assert (middle - offset.position) @ R[:, 2] > 0.0, (obj.name, spec.name, side)


def test_the_left_hand_gets_the_mirror_image():
    right = pm.candidate_specs("cylinder", ["right"])[0].hands["right"]
    left = pm.candidate_specs("cylinder", ["left"])[0].hands["left"]
    mirror = np.diag([1.0, -1.0, 1.0])
    np.testing.assert_allclose(left.position, mirror @ right.position)
    np.testing.assert_allclose(left.rotation[:, 0], mirror @ right.rotation[:, 0])   # fingers
    np.testing.assert_allclose(left.rotation[:, 2], mirror @ right.rotation[:, 2])   # normal
    # The left palm's y points toward its index = up, the same physical grasp mirrored.
    np.testing.assert_allclose(left.rotation[:, 1], [0, 0, 1], atol=1e-12)
    tray = pm.candidate_specs("tray", None)
    assert [c.sides for c in tray] == [("left", "right")]
    np.testing.assert_allclose(tray[0].hands["left"].position, mirror @ tray[0].hands["right"].position)


def test_tasks_get_candidates_for_their_hands():
    catalog = load_catalog()
    for name, spec in tasks().items():
        category = catalog.get(spec.object).category
        for candidate in pm.candidate_specs(category, spec.hands):
            assert set(candidate.sides) == set(spec.hands)


@pytest.mark.parametrize("yaw", [0.0, 0.7, 2.0, -2.9])
def test_a_symmetric_object_gives_the_same_pose_whatever_yaw_the_estimate_has(yaw):
    cup = load_catalog().get("cup")
    reference = pm.for_object("cup", yaw_pose(0.5, -0.2, 0.75, 0.0))[0].poses["right"]
    turned = pm.for_object("cup", yaw_pose(0.5, -0.2, 0.75, yaw))[0].poses["right"]
    assert cup.symmetry.type == "continuous"
    # Variants are 10 degrees apart: at most 5 degrees (and the matching arc) between them.
    assert rotation_angle(reference[:3, :3], turned[:3, :3]) <= math.radians(5.0) + 1e-9
    assert np.linalg.norm(reference[:3, 3] - turned[:3, 3]) <= 0.09 * math.radians(5.0) + 1e-6


@pytest.mark.parametrize("yaw", [0.1, math.pi - 0.1, -math.pi + 0.05])
def test_the_tray_gives_each_hand_its_own_end(yaw):
    best = pm.for_object("tray", yaw_pose(0.5, 0.0, 0.75, yaw), ["left", "right"])[0]
    assert best.poses["right"][1, 3] < -0.2 < 0.2 < best.poses["left"][1, 3]
    assert best.poses["right"][:3, 2] @ [0, 1, 0] > 0.95    # palms face each other
    assert best.poses["left"][:3, 2] @ [0, -1, 0] > 0.95


def test_a_bimanual_candidates_hands_turn_alike():
    """The tray's hands may turn about the vertical through their fingertips (a person takes a
    tray's ends at a slant too): in every variant the left hand's grasp is the mirror image of
    the right one's in the object's (symmetry-rotated) frame, whatever the turn."""
    spec = pm.candidate_specs("tray", ["left", "right"])[0]
    assert len(spec.turns.angles) > 1
    T_o = yaw_pose(0.5, 0.05, 0.75, 0.1)
    variants = pm.pre_manipulation_variants(T_o, spec, load_catalog().get("tray").symmetry)
    assert {round(v.turn, 6) for v in variants} == {round(a, 6) for a in spec.turns.angles}
    # fallback turns: the reachable straight variants come first, whatever the turned ones cost
    assert spec.turns.fallback and variants[0].reachable and variants[0].turn == 0.0
    first_turned = next(i for i, v in enumerate(variants) if v.turn != 0.0)
    assert all(v.turn == 0.0 for v in variants[:first_turned]) and variants[first_turned - 1].reachable
    mirror = np.diag([1.0, -1.0, 1.0])
    for v in variants:
        T_frame = T_o @ make_transform(rpy_to_matrix((0.0, 0.0, v.symmetry_angle)), (0.0, 0.0, 0.0))
        right, left = (np.linalg.inv(T_frame) @ v.grasps[side] for side in ("right", "left"))
        np.testing.assert_allclose(left[:3, 3], mirror @ right[:3, 3], atol=1e-9)
        for column in (0, 2):  # fingers, normal
            np.testing.assert_allclose(left[:3, column], mirror @ right[:3, column], atol=1e-9)
        if v.turn:
            straight = [u for u in variants if u.variant == v.variant and u.turn == 0.0][0]
            assert rotation_angle(straight.grasps["right"][:3, :3], v.grasps["right"][:3, :3]) == \
                pytest.approx(abs(v.turn), abs=1e-9)

def test_symmetric_objects_get_a_variant_the_arm_reaches():
    """The geometric reach score picks variants that IK reaches, across every task's
    collection and position-test rectangles (IK only: collisions are the planner's)."""
    kin = robot_kinematics()
    catalog = load_catalog()
    q0 = d.initial_configuration()
    for task in ("grasp_cup", "grasp_sanitizer", "lift_tray", "pinch_toy"):
        spec = task_spec(task)
        # the tray's hook grasp does not reach its position-test rectangle (docs/dataset.md)
        for split in ("in",) if task == "lift_tray" else ("in", "position"):
            for seed in range(6):
                target = make_scene(task, split, seed).target
                obj = catalog.get(target.name)
                T_o = transform_from_pose(target.position, target.quat_xyzw)
                best = pm.pre_manipulation_poses(T_o, obj.category, obj.symmetry, spec.hands)[0]
                assert best.reachable
                for side, T_m in best.poses.items():
                    result = kin.solve_ik_multi_seed(side, T_m, q0, options=IKOptions(limit_margin=0.05))
                    assert result.success, (task, split, seed, result.reason)


def test_the_reach_cost_flags_poses_out_of_reach():
    far = yaw_pose(1.2, -0.2, 0.8, 0.0)
    assert pm.reach_cost("right", far) >= pm.UNREACHABLE
    near = pm.for_object("cup", yaw_pose(0.5, -0.2, 0.75, 0.0))[0]
    assert near.reachable and near.cost < 1.0


def test_bad_input_gives_clear_errors():
    with pytest.raises(pm.PreManipulationError, match="no pre-manipulation offsets for category 'support'"):
        pm.candidate_specs("support")
    with pytest.raises(pm.PreManipulationError, match="no candidate for hands left\\+right"):
        pm.candidate_specs("cylinder", ["left", "right"])
    bad = yaw_pose(0.5, 0.0, 0.75, 0.0)
    bad[0, 3] = float("nan")
    with pytest.raises(pm.PreManipulationError, match="finite"):
        pm.pre_manipulation_poses(bad, "cylinder")
    skew = yaw_pose(0.5, 0.0, 0.75, 0.0)
    skew[:3, :3] *= 2.0
    with pytest.raises(pm.PreManipulationError, match="rotation"):
        pm.pre_manipulation_poses(skew, "cylinder", Symmetry("continuous"))


def test_a_category_may_lift_further_than_the_default(tmp_path):
    default = pm.manipulation_lift()
    assert np.allclose(pm.manipulation_lift("cylinder"), default)
    mug = pm.manipulation_lift("mug")
    assert mug[2] > default[2]  # a mug hanging from its handle needs the extra height
    grasp = yaw_pose(0.5, -0.2, 0.8, 0.0)
    _, lifted = pm.manipulation_poses(grasp, "mug")
    assert np.allclose(lifted[:3, 3] - grasp[:3, 3], mug) and np.allclose(lifted[:3, :3], grasp[:3, :3])
    data = pm.OFFSETS_PATH.read_text().replace('"lift": [0.0, 0.0, 0.11]', '"lift": [0.0, 0.11]')
    (tmp_path / "offsets.json").write_text(data)
    with pytest.raises(pm.PreManipulationError, match="lift of mug must be 3 finite numbers"):
        pm.manipulation_lift("mug", tmp_path / "offsets.json")


def test_a_category_may_state_the_hand_shape_its_pre_manipulation_pose_has(tmp_path):
    # the scanner's thumb turned across behind the grip; the cup's hand arrives open
    scanner = pm.for_object("scanner", yaw_pose(0.5, -0.2, 0.75, 0.0), ["right"])[0]
    assert scanner.hand_shape is not None and scanner.hand_shape[5] > 1.0 and np.all(scanner.hand_shape[:4] == 0.0)
    assert scanner.to_json()["hand_shape"] == scanner.hand_shape.tolist()
    cup = pm.for_object("cup", yaw_pose(0.5, -0.2, 0.75, 0.0), ["right"])[0]
    assert cup.hand_shape is None and cup.to_json()["hand_shape"] is None
    bad = pm.OFFSETS_PATH.read_text().replace('"hand_shape": [0.0, 0.0, 0.0, 0.0, 0.0, 1.2]',
                                              '"hand_shape": [0.0, 0.0, 0.0, 0.0, 0.0, 9.0]')
    (tmp_path / "offsets.json").write_text(bad)
    with pytest.raises(pm.PreManipulationError, match="hand shape of handheld"):
        pm.hand_shape("handheld", tmp_path / "offsets.json")
