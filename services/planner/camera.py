"""Obstacles from the head camera: its depth image → occupied voxels for the collision world.

From one frame (depth, K, T_world_camera) and the joint positions the robot had when the frame
was taken:

1. clean the depth (`clean_depth`, on every `stride`-th pixel): a stereo camera's depth is
   noisy (its error grows with z², constant in inverse depth), has flying pixels at depth
   discontinuities (the matching window mixes fore- and background) and isolated speckle. In
   inverse depth, where the noise is the same everywhere (`depth_noise_at_1m`), a pixel keeps
   its depth only where at least `depth_min_support` pixels of its (2r+1)² neighbourhood agree
   with it within `depth_consistency_sigmas` noise sigmas: a flying pixel, between two
   surfaces, agrees with neither; a point of a real surface, even a thin bar or a corner, has
   agreeing neighbours. Its depth becomes the mean of those agreeing neighbours (an
   edge-preserving average: about half the noise);
2. back-project to world points; keep the region the arms can reach (a box around the work
   cell);
3. the table: fit its plane (`fit_table`) to the points near the nominal top and move the
   cloud by the rigid tilt and lift that puts the fitted plane on the nominal one (the camera's
   true pose is off its nominal one by a calibration error: the table would otherwise stand a
   few mm above or below its box, tilted); then drop the table's points: those at most
   `table_filter_height` or `table_filter_sigmas` times the point's vertical depth noise above
   the top, whichever is more, over its footprint grown by the margin (top, front edge, leg
   panels): the table is in the world as a box already;
4. drop the robot's own points: those within `robot_filter_margin` of its sphere model at those
   joint positions (forward kinematics), or of the torso, head and arm-base boxes;
5. voxelize at `voxel_size`, dropping voxels with fewer than `min_points_per_voxel` points
   (`obstacles_from_frame`);
6. drop the target object's voxels (per request, in `environment_for`, the target is not known
   when a frame arrives): those whose centre is within `object_filter_margin` of a model point
   at its estimated pose across the camera's ray and within that plus `object_filter_sigmas`
   depth-noise sigmas along it (the noise moves a seen point along its ray). The target is in
   the world as its full model, not as the half that the camera sees; a pose off by more than
   that leaves voxels of the target near it, which blocks the hand (a failed plan), never lets
   it through;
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
import cv2
import numpy as np
from scipy.spatial import cKDTree

from services.planner.collision import Environment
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


def _subsampled(frame: Frame, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Every `stride`-th row and column of the depth (float32, 0 = no return) and the K of
    that image."""
    depth = np.asarray(frame.depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an image, got shape {depth.shape}")
    sub = np.array(depth[::stride, ::stride], dtype=np.float32)
    sub[~np.isfinite(sub) | (sub < 0)] = 0.0
    K = np.array(frame.K, dtype=np.float64)
    K[:2] /= stride
    K[2, 2] = 1.0
    return sub, K


def world_points(frame: Frame, stride: int = 2) -> np.ndarray:
    """World points (N, 3) of the valid pixels, every `stride`-th row and column (raw depth)."""
    sub, K = _subsampled(frame, stride)
    points = backproject_pixels(K, sub)
    T = frame.T_world_camera
    return points @ T[:3, :3].T + T[:3, 3]


def clean_depth(depth: np.ndarray, tolerance: float, radius: int, min_support: int) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of the module docstring: (cleaned depth, the agreeing neighbours of each pixel).

    A pixel's neighbour agrees with it when both have a depth and their inverse depths differ by
    less than `tolerance` (1/m); a pixel with fewer than `min_support` agreeing neighbours in
    its (2·radius+1)² window gets no depth (0), the others the inverse of the mean inverse
    depth of themselves and their agreeing neighbours."""
    h, w = depth.shape
    r = int(radius)
    valid = depth > 0
    # holes and the border never agree with anything seen (inverse depth ≥ 1/20 m).
    inverse = np.full((h + 2 * r, w + 2 * r), -1e3, np.float32)
    core = inverse[r:r + h, r:r + w]
    np.divide(np.float32(1.0), depth, out=core, where=valid)
    total = np.where(valid, core, np.float32(0.0)).astype(np.float32)
    count = np.zeros((h, w), np.float32)
    diff = np.empty((h, w), np.float32)
    agree = np.empty((h, w), np.uint8)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx == 0:
                continue
            neighbour = inverse[r + dy:r + dy + h, r + dx:r + dx + w]
            cv2.absdiff(neighbour, core, dst=diff)
            cv2.compare(diff, float(tolerance), cv2.CMP_LT, dst=agree)
            cv2.accumulate(neighbour, total, mask=agree)
            cv2.accumulate(agree, count)
    count *= np.float32(1 / 255)
    keep = valid & (count >= min_support)
    out = np.zeros((h, w), np.float32)
    np.divide(count + np.float32(1.0), total, out=out, where=keep & (total > 0))
    return out, count


def depth_sigma(z: np.ndarray | float, at_1m: float):
    """Depth noise (m, one sigma) of a stereo camera at depth z: constant in disparity, so
    at_1m · z² (z in m)."""
    return at_1m * np.square(z)


def averaged_noise(support, config: PlannerConfig):
    """The part of the depth noise (as a factor of its sigma) left after averaging a pixel with
    `support` agreeing neighbours: the correlated share of the variance
    (`depth_noise_correlated`, matched over neighbouring windows) stays, the rest shrinks with
    the number averaged."""
    rho = config.depth_noise_correlated
    return np.sqrt(rho + (1.0 - rho) / (1.0 + np.asarray(support, dtype=np.float64)))


def fit_table(points: np.ndarray, config: PlannerConfig) -> tuple[np.ndarray, dict] | None:
    """The rigid correction (4x4) that puts the table plane seen in `points` on the nominal top
    (`TABLE.top_z`): a tilt about a point of the seen plane and a lift, no motion along the
    table. None when too little of the table is seen near the nominal top or the plane found is
    not plausibly it (tilted by more than `table_fit_max_tilt`, off by more than
    `table_fit_window`)."""
    inset = 0.02
    near = ((points[:, 0] >= TABLE.x_min + inset) & (points[:, 0] <= TABLE.x_max - inset)
            & (points[:, 1] >= TABLE.y_min + inset) & (points[:, 1] <= TABLE.y_max - inset)
            & (np.abs(points[:, 2] - TABLE.top_z) < config.table_fit_window))
    candidates = points[near]
    if len(candidates) < 200:
        return None
    if len(candidates) > 6000:
        candidates = candidates[::len(candidates) // 6000 + 1]
    A = np.column_stack([candidates[:, 0], candidates[:, 1], np.ones(len(candidates))])
    z = candidates[:, 2]
    plane = np.array([0.0, 0.0, TABLE.top_z])
    inliers = np.ones(len(z), dtype=bool)
    for _ in range(4):
        residual = z - A @ plane
        scale = 1.4826 * float(np.median(np.abs(residual[inliers])))
        inliers = np.abs(residual) < max(3.0 * scale, 0.004)
        if inliers.sum() < 100:
            return None
        plane = np.linalg.lstsq(A[inliers], z[inliers], rcond=None)[0]
    a, b, c = plane
    tilt = float(np.arctan(np.hypot(a, b)))
    pivot = candidates[inliers].mean(axis=0)
    pivot[2] = a * pivot[0] + b * pivot[1] + c
    lift = TABLE.top_z - float(pivot[2])
    if tilt > config.table_fit_max_tilt or abs(lift) > config.table_fit_window:
        return None
    normal = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1.0)
    axis = np.cross(normal, [0.0, 0.0, 1.0])
    sin = float(np.linalg.norm(axis))
    R = np.eye(3)
    if sin > 1e-12:
        k = axis / sin
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + sin * Kx + (1.0 - float(normal[2])) * Kx @ Kx
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot + [0.0, 0.0, lift] - R @ pivot
    return T, {"table_tilt_deg": round(float(np.degrees(tilt)), 3), "table_lift_mm": round(lift * 1e3, 2),
               "table_inliers": int(inliers.sum())}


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
    near_body = np.flatnonzero((points[:, 0] < TABLE.x_min) & ~mask)
    if len(near_body) and len(robot.boxes):
        # all boxes at once: within `margin` of a box <=> the excess over its half extents,
        # clipped at 0 (0 inside), is shorter than the margin
        centres = np.array([box.centre for box in robot.boxes])
        rotations = np.array([box.rotation for box in robot.boxes])
        halves = np.array([box.half for box in robot.boxes])
        local = np.einsum("nbj,bjk->nbk", points[near_body, None, :] - centres[None], rotations)
        excess = np.maximum(np.abs(local) - halves[None], 0.0)
        mask[near_body[(np.einsum("nbk,nbk->nb", excess, excess) < margin * margin).any(axis=1)]] = True
    return mask


def voxelize(points: np.ndarray, size: float, min_points: int, min_near: int = 0) -> np.ndarray:
    """Centres (V, 3) of the occupied voxels: the leaves of a coal OcTree (cells of `size` on
    a grid aligned with the world origin) built from the cells that hold at least `min_points`
    points (fewer is speckle) and whose 3x3x3 block of cells holds at least `min_near` (a real
    surface continues into the next cells; a stray noise point seldom has company)."""
    if not len(points):
        return np.zeros((0, 3))
    keys = np.floor(points / size).astype(np.int64)
    cells, counts = np.unique(keys, axis=0, return_counts=True)
    kept = counts >= min_points
    if min_near > min_points and kept.any():
        low = cells.min(axis=0) - 1
        span = cells.max(axis=0) - low + 2
        # one integer per cell, increasing in np.unique's (lexicographic) order
        weights = np.array([span[1] * span[2], span[2], 1], dtype=np.int64)
        codes = (cells - low) @ weights
        candidates = np.flatnonzero(kept)
        near = np.zeros(len(candidates), dtype=np.int64)
        for offset in np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3):
            wanted = codes[candidates] + offset @ weights
            at = np.minimum(np.searchsorted(codes, wanted), len(codes) - 1)
            hit = codes[at] == wanted
            near[hit] += counts[at[hit]]
        kept[candidates[near < min_near]] = False
    kept = (cells[kept] + 0.5) * size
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
    """The occupied voxels one frame shows (steps 1-5), before a target is known."""

    voxels: np.ndarray           # (V, 3) centres
    voxel_size: float
    info: dict
    camera_position: np.ndarray | None = None   # the optical centre, in the (corrected) world

    @property
    def stamp(self) -> float:
        return float(self.info.get("frame_stamp", 0.0))


def obstacles_from_frame(frame: Frame, q_robot, robot: PlannerRobot, config: PlannerConfig,
                         stride: int = 2) -> CameraObstacles:
    """Steps 1-5 of the module docstring: the voxels of what is neither robot nor table."""
    started = time.perf_counter()
    depth, K = _subsampled(frame, stride)
    seen = int((depth > 0).sum())
    if config.depth_filter_radius > 0:
        depth, support = clean_depth(depth, config.depth_consistency_sigmas * config.depth_noise_at_1m,
                                     config.depth_filter_radius, config.depth_min_support)
    else:
        support = np.zeros(depth.shape, np.float32)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    # each point's depth noise: the raw noise, less what averaging over its agreeing neighbours removes
    sigma = depth_sigma(z, config.depth_noise_at_1m) * averaged_noise(support[v, u], config)
    camera_points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    T = np.asarray(frame.T_world_camera, dtype=np.float64)
    points = camera_points @ T[:3, :3].T + T[:3, 3]
    camera = T[:3, 3].copy()
    keep = np.all((points >= REACH_LOWER) & (points <= REACH_UPPER), axis=1)
    points, z, sigma = points[keep], z[keep], sigma[keep]
    info = {"frame_seq": frame.seq, "frame_stamp": frame.stamp, "points": seen, "cleaned": len(camera_points)}
    if config.table_fit:
        fitted = fit_table(points, config)
        if fitted is not None:
            correction, fit_info = fitted
            points = points @ correction[:3, :3].T + correction[:3, 3]
            camera = correction[:3, :3] @ camera + correction[:3, 3]
            info.update(fit_info)
    # The table (its top, front edge and leg panels): everything up to just above the top over
    # its footprint, a little grown; "just above": by the larger of the fixed height and the
    # vertical part of the point's depth noise (the noise is along the ray: its vertical share
    # is the ray's). It is in the world as a box already.
    height = np.maximum(config.table_filter_height,
                        config.table_filter_sigmas * sigma * np.abs(points[:, 2] - camera[2]) / z)
    grow = config.table_filter_height
    over_table = ((points[:, 0] >= TABLE.x_min - grow) & (points[:, 0] <= TABLE.x_max + grow)
                  & (points[:, 1] >= TABLE.y_min - grow) & (points[:, 1] <= TABLE.y_max + grow))
    keep = ~(over_table & (points[:, 2] <= TABLE.top_z + height))
    points = points[keep]
    in_reach = len(points)
    robot_mask = robot_points_mask(points, robot, np.asarray(q_robot, dtype=np.float64), config.robot_filter_margin)
    points = points[~robot_mask]
    voxels = voxelize(points, config.voxel_size, config.min_points_per_voxel, config.min_points_near_voxel)
    info.update({"in_reach": in_reach, "robot_points": int(robot_mask.sum()), "voxels_seen": len(voxels),
                 "build_ms": round((time.perf_counter() - started) * 1e3, 2)})
    return CameraObstacles(voxels, config.voxel_size, info, camera)


def target_voxels_mask(voxels: np.ndarray, target_points: np.ndarray, config: PlannerConfig,
                       camera_position: np.ndarray | None) -> np.ndarray:
    """Step 6: which voxels are the target's: a model point within `object_filter_margin` of the
    voxel's centre across the camera's ray to the target, and within that plus
    `object_filter_sigmas` depth-noise sigmas along it (an ellipsoid about each model point,
    long along the ray: the noise moves seen points along their rays). Without a camera
    position, the sphere of `object_filter_margin`."""
    across = config.object_filter_margin
    if camera_position is None or not len(target_points):
        dist, _ = cKDTree(target_points).query(voxels, distance_upper_bound=across)
        return np.isfinite(dist)
    ray = target_points.mean(axis=0) - np.asarray(camera_position, dtype=np.float64)
    distance = float(np.linalg.norm(ray))
    ray /= distance
    full = (2 * config.depth_filter_radius + 1) ** 2 - 1 if config.depth_filter_radius > 0 else 0
    noise = float(depth_sigma(distance, config.depth_noise_at_1m) * averaged_noise(full, config))
    along = across + config.object_filter_sigmas * noise
    # Shrink the along-ray axis by across/along: the ellipsoid becomes a sphere of `across`.
    shrink = across / along - 1.0

    def squeezed(p):
        return p + shrink * np.outer(p @ ray, ray)

    dist, _ = cKDTree(squeezed(target_points)).query(squeezed(voxels), distance_upper_bound=across)
    return np.isfinite(dist)


def environment_for(obstacles: CameraObstacles | None, config: PlannerConfig,
                    target_name: str | None = None, target_points: np.ndarray | None = None) -> Environment:
    """Steps 6 and 7: the collision environment for planning toward a target (or none):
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
            # across the ray (a seen point of the target is at most the half diagonal, 8.7 mm,
            # from it; a distractor kept 2 cm from the target by the scene rules stays), or
            # within the depth noise along the ray.
            mine = target_voxels_mask(voxels, target_points, config, obstacles.camera_position)
            info["target_voxels_removed"] = int(mine.sum())
            voxels = voxels[~mine]
        if config.fill_down:
            voxels = fill_down(voxels, size, TABLE.top_z + config.table_filter_height)
    info["voxels"] = len(voxels)
    return Environment(voxels=voxels, voxel_size=size, object_points=target_points, object_name=target_name,
                       info=info)
