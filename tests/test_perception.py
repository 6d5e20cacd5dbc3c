"""Perception core on sim scenes with the robot in view: pose per task, mug handle side,
not found, unknown names, catalog integrity, tracking, the learned-backend interface."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ofa.bench.perception import SimRig, pose_errors
from services.perception.backends import BackendUnavailable, load_backend
from services.perception.core import AmbiguousObject, ObjectNotFound, Perception, UnknownObject
from services.perception.models import object_model
from services.perception.robot import RobotMask
from shared.objects.catalog import load_catalog
from shared.objects.scenes import make_scene, task_spec, tasks


def as_before(task: str, split: str, seed: int) -> dict:
    """A placement that puts the task kind's default instance where the scene draws its target:
    the scene these tests were written for (before scenes drew among a kind's instances)."""
    target = make_scene(task, split, seed).target
    return {task_spec(task).object: {"xy": list(target.position[:2]), "yaw": target.yaw}}


@pytest.fixture(scope="module")
def rig():
    with SimRig() as r:
        yield r


@pytest.fixture(scope="module")
def perception():
    return Perception(robot_mask=RobotMask())


def test_catalog_has_what_perception_needs():
    catalog = load_catalog()
    for obj in catalog:
        assert obj.mesh_path.is_file() and len(obj.mesh.faces) > 0, obj.name
        assert obj.category and obj.symmetry.type in ("none", "discrete", "continuous")
        assert obj.diameter > 0 and len(obj.rgba) == 4
        assert obj.mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-6), f"{obj.name}: origin at the bottom"
    for task in tasks().values():
        model = object_model(task.object)
        assert model.height > 0 and model.radius > 0
        probe = model.icp_points[:200] + 0.001
        found = model.icp_points[model.nearest(probe)]
        exact = model.tree.query(probe)[0]
        assert np.all(np.linalg.norm(found - probe, axis=1) <= exact + 0.002)


# One scene per task, the split chosen so that the object is not hidden by a hand.
SCENES = [("grasp_cup", "background", 1), ("take_mug", "position", 0), ("hold_scanner", "in", 0),
          ("catch_loopy", "background", 0), ("pinch_toy", "position", 0), ("grasp_sanitizer", "in", 0),
          ("lift_tray", "in", 0)]


@pytest.mark.parametrize("task,split,seed", SCENES)
def test_pose_within_tolerance_on_every_task(rig, perception, task, split, seed):
    capture = rig.capture(task, split, seed, placement=as_before(task, split, seed))
    detection = perception.pose(capture.frame, capture.target, capture.joints, instance=True)
    assert detection.object == capture.target
    errors = pose_errors(capture.target, detection.T_world_object, capture.truth[capture.target])
    assert errors["add_sym"] < 0.1 * errors["diameter"]
    assert errors["translation"] < 0.005
    assert detection.confidence > 0.9
    summary = detection.mask_summary()
    assert summary["area"] == len(detection.pixels) > 0
    assert sum(summary["rle"]["counts"]) == capture.frame.width * capture.frame.height


@pytest.mark.parametrize("yaw_deg", [-90.0, 90.0])
def test_mug_handle_side_is_right(rig, perception, yaw_deg):
    """The same spot, the handle turned to either side: the estimate follows it."""
    capture = rig.capture("take_mug", "position", 0,
                          placement={"mug": {"xy": [0.5, 0.0], "yaw": math.radians(yaw_deg)}})
    detection = perception.pose(capture.frame, "mug", capture.joints)
    R = detection.T_world_object[:3, :3]
    handle = R[:, 0]                       # +x of the mug points through the handle
    assert math.degrees(math.atan2(handle[1], handle[0])) == pytest.approx(yaw_deg, abs=10.0)


def test_not_found_when_the_object_is_removed(rig, perception):
    present = rig.capture("grasp_cup", "background", 1)
    capture = rig.capture("grasp_cup", "background", 1, without=(present.target,))
    assert len(capture.truth) >= 1           # the distractors are still there
    with pytest.raises(ObjectNotFound) as error:
        perception.locate(capture.frame, "cup", capture.joints)
    assert error.value.code == "not_found"
    # asking for an object that was never in the scene is the same answer
    with pytest.raises(ObjectNotFound):
        perception.locate(present.frame, "scanner", present.joints)


def test_words_that_fit_two_cups_in_view_are_ambiguous_and_the_error_lists_them(rig, perception):
    """Two cups on the table: "cup" fits both, so perception names each (instance, looks,
    position) for the user to choose; looks that fit one of them find that one."""
    capture = rig.capture("grasp_cup", "in", 0, placement={"cup": {"xy": [0.48, -0.22], "yaw": 0.0},
                                                           "cup_wide": {"xy": [0.50, 0.02], "yaw": 0.0}})
    with pytest.raises(AmbiguousObject) as error:
        perception.locate(capture.frame, "the cup", capture.joints)
    assert error.value.code == "ambiguous"
    candidates = {c["object"]: c for c in error.value.details["candidates"]}
    assert set(candidates) == {"cup", "cup_wide"}
    assert candidates["cup_wide"]["looks"] == ["green", "wide", "short"]
    assert np.allclose(candidates["cup"]["position"][:2], [0.48, -0.22], atol=0.01)
    assert "cup_wide (green, wide, short) at" in str(error.value) and "cup (blue) at" in str(error.value)
    green = perception.locate(capture.frame, "the green cup", capture.joints)
    assert green.object == "cup_wide"
    assert np.allclose(green.T_world_object[:2, 3], [0.50, 0.02], atol=0.005)
    blue = perception.pose(capture.frame, "cup", capture.joints, instance=True)   # that instance only
    assert blue.object == "cup" and np.allclose(blue.T_world_object[:2, 3], [0.48, -0.22], atol=0.005)
    with pytest.raises(ObjectNotFound):
        perception.locate(capture.frame, "the red cup", capture.joints)


def test_a_kind_finds_whichever_instance_is_on_the_table(rig, perception):
    capture = rig.capture("catch_loopy", "instance", 1000)        # the held-out plush
    detection = perception.locate(capture.frame, "plush toy", capture.joints)
    assert detection.object == capture.target == "plush_bunny"


def test_unknown_names_are_rejected_with_the_known_ones(rig, perception):
    capture = rig.capture("grasp_cup", "in", 0)
    with pytest.raises(UnknownObject) as error:
        perception.locate(capture.frame, "teapot")
    assert "mug" in str(error.value) and "cup" in error.value.details["known"]
    assert perception.model("Coffee Mug").name == "mug"


def test_robot_points_are_never_objects(rig, perception):
    capture = rig.capture("grasp_cup", "in", 0, without=(make_scene("grasp_cup", "in", 0).target.name,))
    scene = perception.segment(capture.frame, capture.joints)
    assert scene.robot.sum() > 1000          # the arms and hands are in view
    assert not scene.segments                # and nothing of them is left to segment
    without_joints = Perception().segment(capture.frame)
    for segment in without_joints.segments:  # unfiltered hand clusters float: never candidates
        assert segment.bottom > 0.1


def test_tracking_refines_from_the_last_pose(rig, perception):
    capture = rig.capture("hold_scanner", "in", 0, placement=as_before("hold_scanner", "in", 0))
    truth = capture.truth["scanner"]
    start = truth.copy()
    start[:3, 3] += [0.01, -0.008, 0.005]   # the last pose, a little off
    c, s = math.cos(0.1), math.sin(0.1)
    start[:3, :3] = start[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    detection = perception.track(capture.frame, "scanner", start, capture.joints)
    errors = pose_errors("scanner", detection.T_world_object, truth)
    assert errors["translation"] < 0.004 and errors["rotation_deg"] < 3.0
    assert "track" in detection.timing_ms


def test_a_pinched_object_is_tracked_through_the_lift_between_two_sightings(perception):
    """The verify stage samples the pose about once a second. Between the sighting at the
    grasp and the next one the duck rises 8 cm, pinched between finger tips that hide most of
    it: the track starts from the last pose carried with the palm."""
    from ofa.rollout import run_expert_episode
    from services.sim.world import SimWorld
    from shared.geometry import transform_from_pose
    from shared.messages import CameraFrame

    world, sightings = SimWorld(sensor="ideal", calibration="exact"), {}   # the revision-2 twin (see the figure below)

    def on_step(k, step, robot):
        if step.segment in ("close", "hold") and step.segment not in sightings:
            image, toy = world.render_camera("left"), world.object_poses()["toy"]
            frame = CameraFrame("left", k, world.time, image.rgb, image.depth, image.K, image.T_world_camera)
            sightings[step.segment] = (frame, world.joint_state()[0],
                                       transform_from_pose(toy["position"], toy["quaternion_xyzw"]))

    try:
        assert run_expert_episode(world, "pinch_toy", 0, on_step=on_step,
                                  placement=as_before("pinch_toy", "in", 0))["success"]
    finally:
        world.close()
    (_, joints_then, T_then), (frame, joints_now, T_now) = sightings["close"], sightings["hold"]
    assert T_now[2, 3] - T_then[2, 3] > 0.05
    detection = perception.track(frame, "toy", T_then, joints_now, joints_last=joints_then)
    # 6.8 mm off at twin revision 2 (the arms at full speed, under 5 mm before): a fifth of what
    # VERIFY needs of a 5 cm lift; a lost track is off by centimetres
    assert np.linalg.norm(detection.T_world_object[:3, 3] - T_now[:3, 3]) < 0.01
    with pytest.raises(ObjectNotFound):  # from the table pose alone it is lost
        perception.track(frame, "toy", T_then, joints_now)


def test_backend_folder_errors_are_clear(tmp_path):
    with pytest.raises(BackendUnavailable, match="no backend folder"):
        load_backend(tmp_path / "missing")
    with pytest.raises(BackendUnavailable, match="backend description"):
        load_backend(tmp_path)
    (tmp_path / "backend.json").write_text(json.dumps({"kind": "owlv2_sam"}))
    with pytest.raises(BackendUnavailable, match="transformers|weights"):
        load_backend(tmp_path)
    (tmp_path / "backend.json").write_text(json.dumps({"kind": "torchscript"}))
    with pytest.raises(BackendUnavailable, match="TorchScript model"):
        load_backend(tmp_path)


def test_learned_backend_interface_with_a_tiny_random_model(tmp_path, rig, perception):
    """A tiny randomly initialised scripted segmenter, loaded from a folder, drives locate."""
    torch = pytest.importorskip("torch")

    class TinySegmenter(torch.nn.Module):
        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.embed = torch.nn.Embedding(256, 4)
            self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)

        def forward(self, image, query):
            features = self.conv(image)                                # (1, 4, H, W)
            text = self.embed(query).mean(dim=1)                       # (1, 4)
            logits = (features * text[:, :, None, None]).sum(dim=1, keepdim=True)
            masks = torch.cat([logits, -logits, torch.full_like(logits, 10.0)], dim=1)
            return masks, torch.tensor([[0.1, 0.2, 0.3]])

    torch.jit.script(TinySegmenter()).save(str(tmp_path / "segmenter.pt"))
    (tmp_path / "backend.json").write_text(json.dumps({"kind": "torchscript", "model": "segmenter.pt"}))
    backend = load_backend(tmp_path)
    capture = rig.capture("hold_scanner", "in", 0, placement=as_before("hold_scanner", "in", 0))
    proposals = backend.propose(capture.frame.rgb, "scanner")
    assert proposals and proposals[0].mask.shape == capture.frame.depth.shape
    assert proposals[0].score == pytest.approx(1 / (1 + math.exp(-0.3)), abs=1e-6)
    # the last proposal is the whole image: the CAD fit on its depth points finds the scanner
    detection = perception.locate_with_backend(capture.frame, "scanner", backend, capture.joints)
    errors = pose_errors("scanner", detection.T_world_object, capture.truth["scanner"])
    assert errors["add_sym"] < 0.1 * errors["diameter"]


def test_the_support_extent_test_matches_scipy_and_world_points_follow_the_camera():
    from scipy.spatial import ConvexHull, Delaunay

    from services.perception.segmentation import inside_convex_polygon, world_points

    rng = np.random.default_rng(3)
    for _ in range(10):
        vertices = rng.normal(size=(40, 2))
        hull = vertices[ConvexHull(vertices).vertices]
        points = rng.normal(size=(4000, 2)) * 1.5
        ours, scipy_says = inside_convex_polygon(hull, points), Delaunay(hull).find_simplex(points) >= 0
        assert np.count_nonzero(ours != scipy_says) <= 2   # points on an edge may go either way
    # the cached ray directions must follow a camera that moved (same intrinsics)
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    for angle in (0.0, 0.3):
        T = np.eye(4)
        T[:3, :3] = [[1, 0, 0], [0, math.cos(angle), -math.sin(angle)], [0, math.sin(angle), math.cos(angle)]]
        T[:3, 3] = [0.1, 0.2, 1.0]
        centre = world_points(depth, K, T).reshape(48, 64, 3)[24, 32]
        np.testing.assert_allclose(centre, T[:3, :3] @ [0, 0, 2.0] + T[:3, 3], atol=1e-9)


# --- the revision-3 twin: a ZED2-like stereo camera and a head-camera calibration error --------

# One scene per task, the first seed of the "in" split whose target is the task's default instance.
ZED2_SCENES = [("grasp_cup", 6), ("take_mug", 0), ("hold_scanner", 2), ("catch_loopy", 0),
               ("pinch_toy", 2), ("grasp_sanitizer", 2), ("lift_tray", 0)]


@pytest.fixture(scope="module")
def zed2_rig():
    with SimRig(sensor="zed2", calibration="drawn") as r:
        yield r


@pytest.mark.parametrize("task,seed", ZED2_SCENES)
def test_pose_on_the_stereo_camera_is_within_its_goal(zed2_rig, perception, task, seed):
    """On a frame of the ZED2-like sensor (noise growing with range², holes, flying pixels, the
    exposure and white balance of the scene) the pose is within a centimetre of the truth and
    ADD-S < 0.1 d; against the truth seen through the nominal camera (what the frame's camera
    pose allows at best; the truth is off it by the head camera's calibration error, ~5 mm at
    the object) within 8 mm (the median over the bench's scenes is 1-2 mm; a small object such as
    the duck, ~100 points, keeps the correlated stereo noise over its few pixels: 5.5 mm here)."""
    from shared.objects.scenes import task_spec

    capture = zed2_rig.capture(task, "in", seed)
    assert capture.target == task_spec(task).object          # the default instance
    detection = perception.pose(capture.frame, capture.target, capture.joints, instance=True)
    truth = pose_errors(capture.target, detection.T_world_object, capture.truth[capture.target])
    seen = pose_errors(capture.target, detection.T_world_object, capture.truth_nominal[capture.target])
    assert truth["add_s"] < 0.1 * truth["diameter"]
    assert truth["translation"] <= 0.01
    assert seen["translation"] <= 0.008
    assert detection.confidence > 0.5


def test_stereo_depth_is_cleaned_and_its_noise_measured(zed2_rig, rig):
    """The segmentation measures the stereo depth's noise (a in sigma = a z², ~1 cm at 1 m raw)
    and smooths it; a perfect render is measured as exact and left alone."""
    from services.perception.segmentation import SegmentationParams, clean_depth, measure_noise

    noisy = zed2_rig.capture("grasp_cup", "in", 6).frame.depth
    exact = rig.capture("grasp_cup", "in", 6).frame.depth
    assert 0.004 < measure_noise(noisy) < 0.03
    assert measure_noise(exact) < SegmentationParams().noise_floor
    cleaned, a = clean_depth(noisy, SegmentationParams())
    assert a < 0.7 * measure_noise(noisy)
    assert (cleaned > 0).sum() <= (noisy > 0).sum()          # nothing invented where there was no depth
    same, _ = clean_depth(exact, SegmentationParams())
    assert same is exact


def test_the_bench_reports_both_sensors_side_by_side():
    """`ofa bench perception` on one task and split: the ideal and zed2 sensors in one table
    with their ratio, errors against the truth and the nominal-camera truth, the calibration
    error between them."""
    from ofa.bench.perception import bench_perception

    result = bench_perception(scenes=1, seed=0, task_names=["grasp_sanitizer"], splits=["in"])
    ideal, zed2 = result["summary"]["ideal"], result["summary"]["zed2"]
    assert ideal["present"] == zed2["present"] == 1 and ideal["absent"] == zed2["absent"] == 2
    assert ideal["locate"]["recall"] == zed2["locate"]["recall"] == 1.0
    assert ideal["nominal_translation_mm"]["median"] < 0.5       # a perfect render: only the method's error
    assert zed2["calibration_mm"]["median"] == ideal["calibration_mm"]["median"] > 0   # the same scene, the same error
    assert "| metric | ideal | zed2 | ratio | goal |" in result["report"]
    assert {r["sensor"] for r in result["records"]} == {"ideal", "zed2"}


def test_a_lifted_object_is_tracked_on_the_stereo_camera(perception):
    """The VERIFY stage's evidence on the ZED2-like sensor: the demonstrator grasps and lifts
    the plush toy while perception tracks it three times a second from its previous answer
    (with the joints of that sighting), as the perception node does for `"track": true`.
    Every tracked pose of the lifted toy is within 1 cm of the truth seen through the nominal
    camera (a fifth of the 5 cm lift VERIFY judges; 2-3 mm median, 6 mm at most measured;
    before the track read the cleaned depth with noise-scaled tolerances, it fell back to the
    table search on half the frames), and none is lost or found by the table search."""
    from ofa.rollout import run_expert_episode
    from services.sim.world import SimWorld
    from shared.geometry import transform_from_pose
    from shared.messages import CameraFrame

    world, looks, due = SimWorld(sensor="zed2", calibration="drawn"), [], [0.0]

    def on_step(k, step, robot):
        if step.segment in ("arrive", "descend", "approach") or world.time < due[0]:
            return
        due[0] = world.time + 0.33
        image, toy = world.render_camera("left"), world.object_poses()["loopy"]
        nominal, true = world.camera_poses("left")
        frame = CameraFrame("left", k, world.time, image.rgb, image.depth, image.K, image.T_world_camera)
        looks.append((frame, world.joint_state()[0],
                      nominal @ np.linalg.inv(true) @ transform_from_pose(toy["position"], toy["quaternion_xyzw"])))

    try:
        assert run_expert_episode(world, "catch_loopy", 0, on_step=on_step)["success"]
    finally:
        world.close()
    _, joints_last, T_last = looks[0]            # the toy as the grasp closes: the track's start
    rest_z, lifted = T_last[2, 3], 0
    for frame, joints, T_true in looks[1:]:
        detection = perception.track(frame, "loopy", T_last, joints, joints_last=joints_last)
        assert "track_lost" not in detection.timing_ms                # not the search on the table
        error = np.linalg.norm(detection.T_world_object[:3, 3] - T_true[:3, 3])
        if T_true[2, 3] - rest_z > 0.03:
            lifted += 1
            assert error < 0.01, f"{error * 1e3:.1f} mm off at {T_true[2, 3] - rest_z:.3f} m up"
        T_last, joints_last = detection.T_world_object, joints
    assert lifted >= 3
