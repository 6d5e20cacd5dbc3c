"""Camera obstacles from a stereo camera's depth (services/planner/camera.py): the depth filter,
the table fit, and on rendered ZED2-like frames (noise, holes, flying pixels, a camera off its
nominal pose) no obstacle left by the target or on the table, a distractor next to it kept."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.planner.camera import Frame, clean_depth, environment_for, fit_table, obstacles_from_frame
from services.planner.config import PlannerConfig
from services.planner.core import Planner
from services.sim.world import SimWorld
from shared.geometry import transform_from_pose
from shared.objects.catalog import load_catalog
from shared.objects.scenes import make_scene
from shared.workcell import TABLE


@pytest.fixture(scope="module")
def planner():
    return Planner()


@pytest.fixture(scope="module")
def world():
    w = SimWorld()   # the zed2 sensor, a drawn calibration
    assert w.sensor == "zed2" and w.calibration_mode == "drawn"
    yield w
    w.close()


# --- the depth filter and the table fit (synthetic) ---------------------------------------------


def test_flying_pixels_go_thin_parts_stay_and_the_noise_halves():
    rng = np.random.default_rng(0)
    h, w = 90, 120
    inverse = np.full((h, w), 1 / 1.0)            # background at 1 m
    inverse[20:70, 20:60] = 1 / 0.7               # a box at 0.7 m
    inverse[10:80, 90:92] = 1 / 0.8               # a bar 2 px wide at 0.8 m
    truth = inverse.copy()
    sigma = 0.01                                  # inverse depth noise (1/m): 1 cm at 1 m
    noisy = inverse + sigma * rng.standard_normal((h, w))
    # flying pixels on the box's left and right edges: between fore- and background
    flying = np.zeros((h, w), bool)
    flying[20:70, [19, 60]] = True
    noisy[flying] = 1 / 1.0 + rng.uniform(0.25, 0.75, flying.sum()) * (1 / 0.7 - 1 / 1.0)
    depth = (1 / noisy).astype(np.float32)
    depth[rng.random((h, w)) < 0.05] = 0.0        # dropouts
    cleaned, _ = clean_depth(depth, 3 * sigma, 2, 4)
    seen = depth > 0
    assert (cleaned[flying & seen] > 0).mean() < 0.1
    bar = np.zeros((h, w), bool)
    bar[12:78, 90:92] = True
    assert (cleaned[bar & seen] > 0).mean() > 0.95
    plane = np.zeros((h, w), bool)
    plane[:, 65:85] = True
    assert (cleaned[plane & seen] > 0).mean() > 0.99
    error = lambda d, m: np.std(1 / d[m] - truth[m])  # noqa: E731
    kept = plane & (cleaned > 0)
    assert error(cleaned, kept) < 0.6 * error(depth, kept)


def test_the_table_fit_undoes_a_tilted_and_lifted_camera():
    rng = np.random.default_rng(1)
    xy = rng.uniform([0.3, -0.5], [0.9, 0.5], (5000, 2))
    tilt, lift = np.radians(0.4), 0.005
    z = TABLE.top_z + lift + np.tan(tilt) * (xy[:, 0] - 0.6) + 0.004 * rng.standard_normal(len(xy))
    table = np.column_stack([xy, z])
    box = np.column_stack([rng.uniform(0.5, 0.56, (300, 2)), rng.uniform(0.76, 0.82, 300)])   # on it
    correction, info = fit_table(np.vstack([table, box]), PlannerConfig())
    fixed = table @ correction[:3, :3].T + correction[:3, 3]
    assert abs(np.median(fixed[:, 2]) - TABLE.top_z) < 5e-4
    assert abs(np.polyfit(fixed[:, 0], fixed[:, 2], 1)[0]) < np.tan(np.radians(0.05))
    assert abs(info["table_lift_mm"] + 5) < 1.0 and abs(info["table_tilt_deg"] - 0.4) < 0.05
    # nothing else moves more than the tilt about a point on the table does
    moved = box @ correction[:3, :3].T + correction[:3, 3] - box
    assert np.all(np.abs(moved[:, :2]) < 0.002)


# --- rendered ZED2 frames --------------------------------------------------------------------------


def _environment(planner, world, scene, config=None):
    config = config or planner.config
    world.reset(scene)
    image = world.render_camera("left")
    obstacles = obstacles_from_frame(Frame(image.depth, image.K, image.T_world_camera), world.joint_state()[0],
                                     planner.robot, config)
    target = scene.target
    points = planner.object_points(target.name, transform_from_pose(target.position, target.quat_xyzw))
    return environment_for(obstacles, config, target.name, points), points, obstacles


@pytest.mark.parametrize("task,seed", [("take_mug", 0), ("grasp_cup", 1), ("hold_scanner", 1), ("lift_tray", 0)])
def test_nothing_is_left_of_the_target_or_the_table(planner, world, task, seed):
    scene = make_scene(task, "in", seed)
    assert len(scene.objects) == 1
    env, target_points, _ = _environment(planner, world, scene)
    voxels = env.voxels
    if len(voxels):
        to_target = cKDTree(target_points).query(voxels)[0]
        assert to_target.min() > 0.04, "voxels of the target are left near it"
        over_table = ((voxels[:, 0] > TABLE.x_min) & (voxels[:, 0] < TABLE.x_max)
                      & (voxels[:, 1] > TABLE.y_min) & (voxels[:, 1] < TABLE.y_max))
        on_top = over_table & (voxels[:, 2] < TABLE.top_z + 0.03)
        # none where the hands go (15 cm round the target); elsewhere at most one stray column
        # of two voxels (the depth noise's correlated tail, a 1-in-20 frame event)
        assert not np.any(on_top & (to_target < 0.15)), "table points left as obstacles by the target"
        assert on_top.sum() <= 2, "table points left as obstacles"


@pytest.mark.parametrize("can_xy", [[0.5, -0.152], [0.615, -0.25]], ids=["beside", "behind"])
def test_a_distractor_next_to_the_target_stays(planner, world, can_xy):
    """A can 2.5 cm from the cup, beside it or behind it as the camera sees it (along the ray,
    where the target's removal reaches farthest): every voxel the frame shows of it stays when
    the cup's go, from its top down to the table."""
    scene = make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.5, -0.25]}, "can": {"xy": can_xy}})
    assert [o.name for o in scene.objects] == ["cup", "can"] and scene.target.name == "cup"
    can = scene.objects[1]
    env, _, obstacles = _environment(planner, world, scene)
    can_points = cKDTree(planner.object_points("can", transform_from_pose(can.position, can.quat_xyzw)))
    seen = obstacles.voxels[can_points.query(obstacles.voxels)[0] < 0.015]
    assert len(seen) > 30
    kept = {tuple(v) for v in np.round(env.voxels / env.voxel_size - 0.5).astype(int)}
    assert all(tuple(v) in kept for v in np.round(seen / env.voxel_size - 0.5).astype(int))
    height = load_catalog().get("can").extents[2]
    assert seen[:, 2].max() > TABLE.top_z + height - 0.02
    near_can = env.voxels[can_points.query(env.voxels)[0] < 0.015]
    assert near_can[:, 2].min() < TABLE.top_z + 0.02   # filled down to the table (fill_down)
