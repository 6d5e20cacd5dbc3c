"""The demonstrator's correction: T_m from the estimate stays, the grasp lands on the true object."""

from __future__ import annotations

import math

import numpy as np

from ofa.correction import corrected, nearest_symmetric_pose, object_error
from shared.geometry import make_transform
from shared.objects.catalog import Symmetry, load_catalog
from shared.pre_manipulation import for_object


def yawed(yaw: float, xyz) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.asarray(xyz, float))


def test_the_error_of_an_asymmetric_object_is_the_pose_difference():
    T_true, T_est = yawed(0.30, [0.50, -0.20, 0.75]), yawed(0.28, [0.504, -0.197, 0.751])
    error = object_error(T_est, T_true, Symmetry("none"))
    np.testing.assert_allclose(error @ T_est, T_true, atol=1e-12)


def test_a_cup_turned_by_its_symmetry_is_only_its_small_physical_error_away():
    """A cup estimated 90° off about its axis is the same cup: the correction is the 4 mm shift."""
    T_true, T_est = yawed(0.0, [0.50, -0.20, 0.75]), yawed(math.pi / 2, [0.504, -0.20, 0.75])
    cup = load_catalog().get("cup")
    error = object_error(T_est, T_true, cup.symmetry)
    assert np.linalg.norm(error[:3, 3]) < 0.0045
    angle = math.degrees(math.acos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.1
    nearest = nearest_symmetric_pose(T_true, T_est, cup.symmetry)
    np.testing.assert_allclose(nearest[:3, 3], T_true[:3, 3])


def test_corrected_keeps_t_m_and_moves_the_grasp_onto_the_true_object():
    scanner = load_catalog().get("scanner")
    T_true, T_est = yawed(0.10, [0.50, -0.20, 0.75]), yawed(0.12, [0.506, -0.196, 0.752])
    pm_est = next(c for c in for_object(scanner.name, T_est, ("right",)) if c.reachable)
    pm_true = next(c for c in for_object(scanner.name, T_true, ("right",)) if c.name == pm_est.name
                   and c.variant == pm_est.variant)
    pm = corrected(pm_est, T_est, T_true, scanner.symmetry)
    np.testing.assert_array_equal(pm.poses["right"], pm_est.poses["right"])          # T_m: the pipeline's
    np.testing.assert_allclose(pm.grasps["right"], pm_true.grasps["right"], atol=1e-9)  # the grasp: the truth's
    assert np.linalg.norm(pm.grasps["right"][:3, 3] - pm_est.grasps["right"][:3, 3]) > 0.004
