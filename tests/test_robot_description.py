"""The robot description and its URDF: names, limits, coupling, hardware scale, camera model,
the generated file (reproducible, loads cleanly in pinocchio, PyBullet and Rerun)."""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from shared.robot import description as d
from shared.robot import shapes
from shared.robot.urdf import URDF_PATH, urdf_text
from tests.conftest import bullet_robot


@contextlib.contextmanager
def captured_stderr():
    """Capture what native code writes to file descriptor 2 (C++ and Rust warnings)."""
    with tempfile.TemporaryFile(mode="w+b") as sink:
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        text: list[str] = []
        try:
            yield text
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text.append(sink.read().decode(errors="replace"))


@pytest.fixture(scope="module")
def urdf_root() -> ET.Element:
    return ET.parse(URDF_PATH).getroot()


# --- names and the canonical vector --------------------------------------------------------


def test_canonical_order_is_arms_then_hands():
    names = d.CANONICAL_JOINT_NAMES
    assert len(names) == len(set(names)) == 24
    assert names[:6] == tuple(f"left_joint_{i}" for i in range(1, 7))
    assert names[6:12] == tuple(f"right_joint_{i}" for i in range(1, 7))
    assert names[12:18] == ("left_little", "left_ring", "left_middle", "left_index", "left_thumb_bend",
                            "left_thumb_rotation")
    assert names[18:] == d.hand_actuator_names("right")


def test_index_helpers_agree_with_the_names():
    for side in d.SIDES:
        assert d.CANONICAL_JOINT_NAMES[d.arm_slice(side)] == d.arm_joint_names(side)
        assert d.CANONICAL_JOINT_NAMES[d.hand_slice(side)] == d.hand_actuator_names(side)
    assert d.joint_index("right_thumb_rotation") == 23
    with pytest.raises(KeyError):
        d.joint_index("right_index_intermediate")   # coupled joints are not on the bus
    with pytest.raises(ValueError):
        d.arm_joint_names("middle")


def test_coupled_joints_are_named_after_their_finger():
    assert d.coupled_joint_names("right") == (
        "right_thumb_intermediate", "right_thumb_distal", "right_index_intermediate",
        "right_middle_intermediate", "right_ring_intermediate", "right_little_intermediate")


# --- limits ----------------------------------------------------------------------------------


def test_arm_limits_are_the_published_ones():
    degrees = [178, 130, 135, 178, 128, 360]
    speeds = [3.14, 3.14, 3.93, 3.93, 3.93, 3.93]
    for i, name in enumerate(d.arm_joint_names("left")):
        limits = d.joint_limits(name)
        assert limits.upper == pytest.approx(math.radians(degrees[i])) == -limits.lower
        assert limits.velocity == speeds[i]
        assert 5.0 <= limits.acceleration <= 10.0


def test_canonical_limit_arrays_follow_the_canonical_order():
    for i, name in enumerate(d.CANONICAL_JOINT_NAMES):
        limits = d.joint_limits(name)
        arrays = (d.POSITION_LOWER, d.POSITION_UPPER, d.VELOCITY_LIMIT, d.ACCELERATION_LIMIT, d.EFFORT_LIMIT)
        expected = (limits.lower, limits.upper, limits.velocity, limits.acceleration, limits.effort)
        assert tuple(a[i] for a in arrays) == expected
    assert not d.POSITION_UPPER.flags.writeable
    assert d.joint_limits("right_index").upper == 1.47
    assert d.joint_limits("left_thumb_rotation").upper == 1.308


# --- hand coupling and hardware scale --------------------------------------------------------


def test_coupling_expands_six_actuators_to_twelve_joints():
    actuators = np.array([0.2, 0.4, 0.6, 1.0, 0.5, 1.1])   # Inspire order
    joints = dict(zip(d.all_hand_joint_names("right"), d.expand_hand(actuators)))
    assert joints["right_index"] == 1.0
    assert joints["right_index_intermediate"] == pytest.approx(1.06399 * 1.0 - 0.04545)
    assert joints["right_little_intermediate"] == pytest.approx(1.06399 * 0.2 - 0.04545)
    assert joints["right_thumb_intermediate"] == pytest.approx(1.334 * 0.5)
    assert joints["right_thumb_distal"] == pytest.approx(0.667 * 0.5)
    assert joints["right_thumb_rotation"] == 1.1
    batch = d.expand_hand(np.tile(actuators, (3, 1)))
    assert batch.shape == (3, 12)


def test_coupled_limits_cover_what_the_linkage_reaches():
    for joint in d.RIGHT_HAND_JOINTS:
        if joint.coupling is None:
            continue
        driver = d.HAND_ACTUATOR_LIMITS[joint.coupling.actuator]
        limits = joint.limits()
        for value in (driver.lower, driver.upper):
            assert limits.lower - 1e-12 <= joint.coupling(value) <= limits.upper + 1e-12


def test_hardware_scale_maps_1000_to_open_and_thumb_across_the_palm():
    open_hand = d.hardware_to_radians([1000, 1000, 1000, 1000, 1000, 0])
    np.testing.assert_allclose(open_hand, 0.0)
    closed = d.hardware_to_radians([0, 0, 0, 0, 0, 1000])
    np.testing.assert_allclose(closed, [1.47, 1.47, 1.47, 1.47, 0.6, 1.308])
    values = np.array([[0, 250, 500, 750, 1000, 333], [10, 20, 30, 40, 50, 60]], dtype=float)
    np.testing.assert_allclose(d.radians_to_hardware(d.hardware_to_radians(values)), values)


# --- camera model ----------------------------------------------------------------------------


def test_intrinsics_scale_with_resolution_and_state_the_fov():
    K = d.camera_intrinsics(640, 360)
    assert K[0, 0] == K[1, 1] == pytest.approx(320 / math.tan(math.radians(48)))
    assert (K[0, 2], K[1, 2]) == (319.5, 179.5)
    K2 = d.camera_intrinsics(1280, 720)
    assert K2[0, 0] == pytest.approx(2 * K[0, 0])
    np.testing.assert_array_equal(d.camera_intrinsics(), K)
    assert 90 <= d.HEAD_CAMERA.horizontal_fov_deg <= 100
    assert d.HEAD_CAMERA.vertical_fov_deg == pytest.approx(2 * math.degrees(math.atan(180 / K[1, 1])))
    with pytest.raises(ValueError):
        d.camera_intrinsics(640, 480)


def test_stereo_baseline_is_120_mm_left_on_the_robots_left():
    origins = d.head_camera_optical_origins()
    left, right = origins[d.HEAD_CAMERA_LEFT].xyz, origins[d.HEAD_CAMERA_RIGHT].xyz
    assert np.linalg.norm(np.subtract(left, right)) == pytest.approx(0.12)
    assert left[1] > right[1]


# --- the generated URDF ----------------------------------------------------------------------


def test_regenerating_reproduces_the_committed_urdf():
    assert urdf_text() == URDF_PATH.read_text(encoding="utf-8"), \
        "run `python -m shared.robot.urdf` and commit shared/robot/data/ofa_dual_arm.urdf"


def test_urdf_has_the_names_of_the_design(urdf_root):
    joints = {j.get("name"): j for j in urdf_root.iter("joint")}
    links = {link.get("name") for link in urdf_root.iter("link")}
    for name in d.CANONICAL_JOINT_NAMES:
        assert joints[name].get("type") == "revolute"
    for side in d.SIDES:
        frames = [d.wrist_frame(side), d.palm_frame(side), d.hand_base_frame(side),
                  *(d.fingertip_frame(side, f) for f in d.FINGERTIPS)]
        assert set(frames) <= links
    assert {d.HEAD_CAMERA_LEFT, d.HEAD_CAMERA_RIGHT, d.BASE_LINK} <= links


def test_coupled_joints_are_mimic_joints_of_their_actuator(urdf_root):
    joints = {j.get("name"): j for j in urdf_root.iter("joint")}
    for side in d.SIDES:
        for joint in d.RIGHT_HAND_JOINTS:
            mimic = joints[f"{side}_{joint.name}"].find("mimic")
            if joint.coupling is None:
                assert mimic is None
                continue
            assert mimic.get("joint") == f"{side}_{joint.coupling.actuator}"
            assert float(mimic.get("multiplier")) == joint.coupling.multiplier
            assert float(mimic.get("offset")) == joint.coupling.offset


def test_masses_are_the_published_ones(urdf_root):
    mass = {link.get("name"): float(link.find("inertial/mass").get("value"))
            for link in urdf_root.iter("link")}
    for side in d.SIDES:
        assert mass[d.arm_link_name(side, 0)] == d.RM65_BASE_MASS
        assert [mass[d.arm_link_name(side, i)] for i in range(1, 7)] == list(d.RM65_LINK_MASSES)
        hand = [mass[d.hand_base_frame(side)],
                *(mass[d.hand_link_name(n)] for n in d.all_hand_joint_names(side))]
        assert sum(hand) == pytest.approx(d.HAND_MASS, abs=1e-6)


def test_inertias_are_physical(urdf_root):
    for link in urdf_root.iter("link"):
        if float(link.find("inertial/mass").get("value")) == 0.0:
            continue
        a = {k: float(v) for k, v in link.find("inertial/inertia").attrib.items()}
        tensor = np.array([[a["ixx"], a["ixy"], a["ixz"]], [a["ixy"], a["iyy"], a["iyz"]],
                           [a["ixz"], a["iyz"], a["izz"]]])
        principal = np.linalg.eigvalsh(tensor)
        assert principal.min() > 0, link.get("name")
        assert principal[0] + principal[1] >= principal[2] * (1 - 1e-3), link.get("name")   # triangle


def test_every_moving_link_collides_fingers_included(urdf_root):
    links = {link.get("name"): link for link in urdf_root.iter("link")}
    for side in d.SIDES:
        for name in (*d.arm_joint_names(side), *d.all_hand_joint_names(side)):
            link = d.hand_link_name(name) if "joint" not in name else d.arm_link_name(side, int(name[-1]))
            assert links[link].find("collision") is not None, link


def test_left_hand_mirrors_the_right():
    pairs = zip(shapes.hand_link_shapes("left", "index"), shapes.hand_link_shapes("right", "index"))
    for left, right in pairs:
        assert left.origin.xyz == pytest.approx(d.mirror_point(right.origin.xyz))
    assert d.palm_origin("left").rpy == d.palm_origin("right").rpy


# --- loaders ---------------------------------------------------------------------------------


def test_pinocchio_loads_without_warnings_with_six_variables_per_hand():
    pin = pytest.importorskip("pinocchio")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with captured_stderr() as err:
            model, collision, visual = pin.buildModelsFromUrdf(str(URDF_PATH), [str(URDF_PATH.parent)],
                                                               mimic=True)
    assert err == [""]
    assert model.nq == model.nv == 24
    assert len(collision.geometryObjects) > 0 and len(visual.geometryObjects) > 0


def test_pybullet_loads_without_warnings():
    p = pytest.importorskip("pybullet")
    client = p.connect(p.DIRECT)
    try:
        with captured_stderr() as err:
            body = p.loadURDF(str(URDF_PATH), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                              physicsClientId=client)
        assert p.getNumJoints(body, physicsClientId=client) > 48
    finally:
        p.disconnect(client)
    assert "warning" not in err[0].lower() and "error" not in err[0].lower(), err[0]


def test_no_two_links_touch_open_or_with_the_fingers_closed():
    """Self-collision clean: only parent and child links (which PyBullet skips) may touch."""
    from shared.robot.kinematics import robot_kinematics

    with bullet_robot() as (p, client, body, joints):
        index = {info[1].decode(): info[0] for info in joints}
        adjacent = {(info[16], info[0]) for info in joints}
        links = range(-1, len(joints))
        for hardware in ([1000] * 5 + [0], [0, 0, 0, 0, 1000, 0]):
            q = d.initial_configuration()
            for side in d.SIDES:
                q[d.hand_slice(side)] = d.hardware_to_radians(hardware)
            for name, value in robot_kinematics().all_joint_positions(q).items():
                p.resetJointState(body, index[name], value, physicsClientId=client)
            touching = [(a, b) for a in links for b in links if a < b and (a, b) not in adjacent
                        and p.getClosestPoints(body, body, 0.0, a, b, physicsClientId=client)]
            assert not touching, [(joints[a][12], joints[b][12]) for a, b in touching]


def test_rerun_loads_the_urdf_without_error(tmp_path: Path):
    rr = pytest.importorskip("rerun")
    from rerun.urdf import UrdfTree

    tree = UrdfTree.from_file_path(URDF_PATH)
    assert tree.name == "ofa_dual_arm"
    assert tree.get_joint_by_name("right_thumb_distal").mimic.joint == "right_thumb_bend"
    recording = rr.RecordingStream("ofa_robot_description_test")
    rrd = tmp_path / "robot.rrd"
    with captured_stderr() as err:
        recording.save(rrd)
        recording.log_file_from_path(URDF_PATH, static=True)
        recording.flush()
        recording.disconnect()
    assert "error" not in err[0].lower(), err[0]
    entities = {chunk.entity_path for chunk in rr.chunk.RrdReader(rrd).stream().to_chunks()}
    for link in ("right_index_intermediate_link", "left_thumb_distal_link", "head_camera"):
        assert any(f"/visual_geometries/" in e and link in e for e in entities), link
