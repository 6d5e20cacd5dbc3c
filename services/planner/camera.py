"""Obstacles from the head camera: its depth image → occupied voxels for the collision world.

From one frame (depth, K, T_world_camera) and the joint positions the robot had when the frame
was taken:

1. back-project the depth image (every `stride`-th pixel) to world points;
2. keep the region the arms can reach (a box around the work cell);
3. drop the robot's own points: those within `robot_filter_margin` of its sphere model at those
   joint positions (forward kinematics), or of the torso, head and arm-base boxes;
4. drop the table (points at most `table_filter_height` above its top, over its footprint
   grown by as much: top, front edge, leg panels): the table is in the world as a box already;
5. drop the target object's voxels (a model point within `object_filter_margin` of the
   voxel's centre, at its estimated pose): the target is in the world as its full model, not
   as the half that the camera sees; a pose off by more than that leaves voxels of the target
   near it, which blocks the hand (a failed plan), never lets it through;
6. voxelize at `voxel_size`, dropping voxels with fewer than `min_points_per_voxel` points
   (`obstacles_from_frame`; the target is not known yet when a frame arrives, so step 5 and 7
   happen per request, in `environment_for`);
7. objects on a table stand on it: each voxel over the table is extended down to the table top
   (`fill_down`), which covers the unseen lower back of what the camera sees from above.

The result is an `Environment` (collision.py) whose voxels the checker avoids by
`obstacle_clearance`; `Environment.octree()` gives the same voxels as a coal OcTree for exact
(coal/pinocchio) queries.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import coal
import numpy as np
from scipy.spatial import cKDTree

from services.planner.collision import Environment, box_distance
from services.planner.config import PlannerConfig
from services.planner.robot_model import PlannerRobot
from shared.camera import backproject_pixels
from shared.robot import description as d
from shared.workcell import TABLE

# The region the arms can reach, with room: points elsewhere are never in the way.
REACH_LOWER = np.array([-0.35, -1.0, 0.3])
REACH_UPPER = np.array([1.15, 1.0, 1.95])


@dataclass(frozen=True)
class Frame:
    """What the planner needs of a camera frame (shared.messages.CameraFrame has more)."""

    depth: np.ndarray            # (h, w) metres along the optical axis, 0 = no return
    K: np.ndarray                # (3, 3)
    T_world_camera: np.ndarray   # (4, 4) optical frame in world
    stamp: float = 0.0
    seq: int = 0

    @classmethod
    def from_message(cls, msg) -> "Frame":
        return cls(np.asarray(msg.depth), np.asarray(msg.K, dtype=np.float64),
                   np.asarray(msg.T_world_camera, dtype=np.float64), float(msg.stamp), int(msg.seq))


def world_points(frame: Frame, stride: int = 2) -> np.ndarray:
    """World points (N, 3) of the valid pixels, every `stride`-th row and column."""
    depth = np.asarray(frame.depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an image, got shape {depth.shape}")
    sub = depth[::stride, ::stride]
    K = np.array(frame.K, dtype=np.float64)
    K[0, 0] /= stride
    K[1, 1] /= stride
    K[0, 2] /= stride
    K[1, 2] /= stride
    points = backproject_pixels(K, np.where(np.isfinite(sub), sub, 0.0))
    T = frame.T_world_camera
    return points @ T[:3, :3].T + T[:3, 3]


def robot_points_mask(points: np.ndarray, robot: PlannerRobot, q, margin: float) -> np.ndarray:
    """Which points lie on the robot at configuration q (within `margin` of its spheres or
    fixed boxes)."""
    mask = np.zeros(len(points), dtype=bool)
    if not len(points):
        return mask
    tree = cKDTree(points)
    for side in d.SIDES:
        centres, radii, _ = robot.world_spheres(side, q)
        for hits in tree.query_ball_point(centres, radii + margin):
            mask[hits] = True
    near_body = np.flatnonzero(points[:, 0] < TABLE.x_min)
    for box in robot.boxes:
        if len(near_body):
            mask[near_body[box_distance(points[near_body], box) < margin]] = True
    return mask


def voxelize(points: np.ndarray, size: float, min_points: int) -> np.ndarray:
    """Centres (V, 3) of the occupied voxels: the leaves of a coal OcTree (cells of `size` on
    a grid aligned with the world origin) built from the cells that hold at least `min_points`
    points (fewer is speckle)."""
    if not len(points):
        return np.zeros((0, 3))
    keys = np.floor(points / size).astype(np.int64)
    cells, counts = np.unique(keys, axis=0, return_counts=True)
    kept = (cells[counts >= min_points] + 0.5) * size
    if not len(kept):
        return np.zeros((0, 3))
    boxes = np.asarray(coal.makeOctree(kept, size).toBoxes())
    return np.ascontiguousarray(boxes[:, :3])


def fill_down(voxels: np.ndarray, size: float, floor_z: float) -> np.ndarray:
    """Extend every voxel over the table down to `floor_z` (a column per voxel)."""
    if not len(voxels):
        return voxels
    over = ((voxels[:, 0] >= TABLE.x_min) & (voxels[:, 0] <= TABLE.x_max)
            & (voxels[:, 1] >= TABLE.y_min) & (voxels[:, 1] <= TABLE.y_max))
    keys = np.floor(voxels / size).astype(np.int64)
    bottom = int(np.floor(floor_z / size))
    columns = keys[over]
    depth = np.maximum(columns[:, 2] - bottom, 0)
    rows = np.repeat(columns, depth, axis=0)
    rows[:, 2] = np.repeat(columns[:, 2], depth) - (np.arange(int(depth.sum())) - np.repeat(np.cumsum(depth) - depth, depth)) - 1
    cells = np.unique(np.concatenate([keys, rows]), axis=0)
    return (cells + 0.5) * size


@dataclass(frozen=True)
class CameraObstacles:
    """The occupied voxels one frame shows (steps 1-6), before a target is known."""

    voxels: np.ndarray           # (V, 3) centres
    voxel_size: float
    info: dict

    @property
    def stamp(self) -> float:
        return float(self.info.get("frame_stamp", 0.0))


def obstacles_from_frame(frame: Frame, q_robot, robot: PlannerRobot, config: PlannerConfig,
                         stride: int = 2) -> CameraObstacles:
    """Steps 1-4 and 6 of the module docstring: the voxels of what is neither robot nor table."""
    started = time.perf_counter()
    points = world_points(frame, stride)
    seen = len(points)
    keep = np.all((points >= REACH_LOWER) & (points <= REACH_UPPER), axis=1)
    # The table (its top, front edge and leg panels): everything up to just above the top
    # over its footprint, a little grown. It is in the world as a box already.
    h = config.table_filter_height
    over_table = ((points[:, 0] >= TABLE.x_min - h) & (points[:, 0] <= TABLE.x_max + h)
                  & (points[:, 1] >= TABLE.y_min - h) & (points[:, 1] <= TABLE.y_max + h))
    keep &= ~(over_table & (points[:, 2] <= TABLE.top_z + h))
    points = points[keep]
    in_reach = len(points)
    robot_mask = robot_points_mask(points, robot, np.asarray(q_robot, dtype=np.float64), config.robot_filter_margin)
    points = points[~robot_mask]
    voxels = voxelize(points, config.voxel_size, config.min_points_per_voxel)
    info = {"frame_seq": frame.seq, "frame_stamp": frame.stamp, "points": seen, "in_reach": in_reach,
            "robot_points": int(robot_mask.sum()), "voxels_seen": len(voxels),
            "build_ms": round((time.perf_counter() - started) * 1e3, 2)}
    return CameraObstacles(voxels, config.voxel_size, info)


def environment_for(obstacles: CameraObstacles | None, config: PlannerConfig,
                    target_name: str | None = None, target_points: np.ndarray | None = None) -> Environment:
    """Steps 5 and 7: the collision environment for planning toward a target (or none):
    the target's own voxels go, its model comes in, and what is left stands on the table."""
    target_points = np.zeros((0, 3)) if target_points is None else np.asarray(target_points, dtype=np.float64)
    info: dict = {}
    voxels = np.zeros((0, 3))
    size = config.voxel_size
    if obstacles is not None:
        voxels = obstacles.voxels
        info = dict(obstacles.info)
        if len(target_points) and len(voxels):
            # A voxel is the target's when a model point lies within the margin of its centre
            # (a seen point of the target is at most the half diagonal, 8.7 mm, from it; a
            # distractor kept 2 cm from the target by the scene rules stays).
            dist, _ = cKDTree(target_points).query(voxels, distance_upper_bound=config.object_filter_margin)
            info["target_voxels_removed"] = int(np.isfinite(dist).sum())
            voxels = voxels[~np.isfinite(dist)]
        if config.fill_down:
            voxels = fill_down(voxels, size, TABLE.top_z + config.table_filter_height)
    info["voxels"] = len(voxels)
    return Environment(voxels=voxels, voxel_size=size, object_points=target_points, object_name=target_name,
                       info=info)
