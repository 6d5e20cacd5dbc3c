"""Geometry helpers checked against pinocchio's independent SE(3) implementation."""

import numpy as np
import pinocchio as pin
import pytest

from shared import geometry as g


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def random_se3(rng):
    return pin.SE3.Random()


def test_quaternion_convention_is_xyzw_like_pinocchio(rng):
    for _ in range(50):
        M = pin.SE3.Random()
        q = pin.Quaternion(M.rotation)  # coeffs() are x, y, z, w
        np.testing.assert_allclose(g.quat_to_matrix(q.coeffs()), M.rotation, atol=1e-12)
        ours = g.matrix_to_quat(M.rotation)
        assert ours[3] >= 0
        np.testing.assert_allclose(np.abs(ours @ q.coeffs()), 1.0, atol=1e-12)  # same rotation up to sign


def test_axis_angle_matches_pinocchio_exp_log():
    for _ in range(50):
        w = np.random.uniform(-3, 3, 3)
        if np.linalg.norm(w) > np.pi:
            w *= 3.0 / np.linalg.norm(w)
        np.testing.assert_allclose(g.axis_angle_to_matrix(w), pin.exp3(w), atol=1e-12)
        np.testing.assert_allclose(g.matrix_to_axis_angle(pin.exp3(w)), pin.log3(pin.exp3(w)), atol=1e-9)


def test_transforms_compose_and_invert_like_se3():
    for _ in range(50):
        A, B = pin.SE3.Random(), pin.SE3.Random()
        np.testing.assert_allclose(g.compose(A.homogeneous, B.homogeneous), (A * B).homogeneous, atol=1e-12)
        np.testing.assert_allclose(g.invert_transform(A.homogeneous), A.inverse().homogeneous, atol=1e-12)
        pts = np.random.randn(5, 3)
        np.testing.assert_allclose(g.transform_points(A.homogeneous, pts), (A.rotation @ pts.T).T + A.translation, atol=1e-12)


def test_batched_inverse():
    Ts = np.stack([pin.SE3.Random().homogeneous for _ in range(4)])
    inv = g.invert_transform(Ts)
    for T, Ti in zip(Ts, inv):
        np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-12)


def test_relative_pose_is_the_pose_in_the_reference_frame():
    for _ in range(50):
        ref, cur = pin.SE3.Random(), pin.SE3.Random()
        dp, dw = g.relative_pose(ref.homogeneous, cur.homogeneous)
        rel = ref.inverse() * cur
        np.testing.assert_allclose(dp, rel.translation, atol=1e-12)
        np.testing.assert_allclose(g.axis_angle_to_matrix(dw), rel.rotation, atol=1e-9)


def test_rpy_matches_urdf_convention():
    rpy = np.array([0.3, -0.7, 1.9])
    np.testing.assert_allclose(g.rpy_to_matrix(rpy), pin.rpy.rpyToMatrix(*rpy), atol=1e-12)


def test_rotation_angle_and_pose_object():
    R = pin.exp3(np.array([0, 0, 0.5]))
    assert g.rotation_angle(np.eye(3), R) == pytest.approx(0.5)
    p = g.Pose([1, 2, 3], [0, 0, 0, 2.0])  # normalised
    assert np.allclose(p.quat_xyzw, [0, 0, 0, 1])
    q = g.Pose.from_json(p.to_json())
    np.testing.assert_allclose((p @ q.inverse()).matrix, np.eye(4), atol=1e-12)
    with pytest.raises(ValueError, match="not a rotation"):
        g.Pose([0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(ValueError, match="not a rotation"):
        g.Pose([0, 0, 0], [np.nan, 0, 0, 1])
