"""Tabletop segmentation from one depth image: the support plane, then the things on it.

0. Depth cleaning (`clean_depth`) for a stereo camera's depth: the noise is measured on the
   frame itself (second differences along image rows, robustly, as sigma = a z²: stereo
   depth error grows with the square of range); when it is above `noise_floor` at 1 m the
   depth is smoothed by an edge-preserving bilateral filter (range sigma `smooth_range`), and
   pixels beside a depth step (flying pixels mixing fore- and background) and isolated
   returns are dropped. A noise-free depth (a perfect render) passes unchanged.
1. Back-project the depth image into world points (the camera pose is known).
2. Support plane: RANSAC over a subsample with a gravity prior (normal within
   `max_tilt_deg` of world +z) and a height prior: the best-supported plane within
   `height_window` of the work cell's table top (shared/workcell.py) — the floor around the
   table often fills more of the image than the table itself — else the highest of the planes
   nearly as well supported as the best; refined by least squares on its inliers. Inlier
   distances are max(fixed, `noise_k` x sigma(z)) for each point; the plane's residuals then
   re-measure the noise scale `a` that every later tolerance reads.
3. Candidates: points between max(`min_height`, `noise_k` sigma(z)) and `max_height` above the
   plane whose foot lies inside the plane's observed extent (its inliers' convex hull), minus
   the points that lie on the robot's own geometry (`RobotMask`, from forward kinematics) when
   joint positions are known, minus isolated candidate pixels (fewer than `min_neighbours` of
   their 8 neighbours are candidates: table noise above the threshold).
4. Clusters: the candidates in a voxel grid (`voxel` m), 26-connected components; objects
   closer than a voxel merge (the scenes keep 2 cm between footprints).

Everything is numpy/scipy on the caller's thread; no state is kept between frames.
"""

from __future__ import annotations

import functools
import math

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull

from shared.workcell import TABLE


@dataclass(frozen=True)
class SegmentationParams:
    stride: int = 4                 # plane fit on every stride-th pixel in both directions
    ransac_iterations: int = 60
    plane_threshold: float = 0.008  # m, RANSAC inlier distance
    refine_threshold: float = 0.003 # m, least-squares refinement inlier distance
    max_tilt_deg: float = 20.0      # support plane normal vs world +z
    expected_height: float | None = TABLE.top_z   # m, the support's height if known (None: any)
    height_window: float = 0.05     # m around expected_height
    min_height: float = 0.006       # m above the plane: lower points belong to the plane
    max_height: float = 0.45        # m above the plane
    voxel: float = 0.01             # m, clustering grid
    min_points: int = 25            # smaller clusters are noise
    seed: int = 0
    # depth noise (stereo: sigma = a z², a in m per m²) and cleaning
    noise_floor: float = 0.0015     # a below this: the depth is taken as exact, not filtered
    smooth_px: int = 7              # bilateral filter window (px)
    smooth_range: float = 0.03      # m, its range sigma: steps larger than this are kept sharp
    edge_step: float = 0.02         # m (at least; and 6 sigma(z)): a larger 3x3 depth range is a discontinuity
    noise_k: float = 2.5            # tolerances in units of sigma(z)
    min_neighbours: int = 4         # of 8: a candidate pixel with fewer candidate neighbours is noise


class SegmentationError(RuntimeError):
    """No support plane in view (no depth, or nothing horizontal)."""


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray              # (3,) unit, pointing up (away from the floor)
    offset: float                   # n·x + offset = height above the plane
    hull: np.ndarray                # (k, 2) the observed extent, in plane coordinates
    frame: np.ndarray               # (4, 4) plane frame in world: z = normal, origin on it
    inliers: int
    noise: float = 0.0              # a: depth noise sigma = a z² (m, z in m), from the residuals

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset

    def to_plane(self, points: np.ndarray) -> np.ndarray:
        """World points -> plane frame coordinates (x, y on the plane, z = height)."""
        R, t = self.frame[:3, :3], self.frame[:3, 3]
        return (points - t) @ R


@dataclass(frozen=True, eq=False)
class Segment:
    label: int
    pixels: np.ndarray              # (n,) flat pixel indices into the image
    points: np.ndarray              # (n, 3) world points
    plane_xy: np.ndarray            # (n, 2) their feet on the plane (plane coordinates)
    heights: np.ndarray             # (n,) above the plane

    @property
    def size(self) -> int:
        return len(self.pixels)

    @property
    def top(self) -> float:
        return float(np.percentile(self.heights, 98)) if self.size else 0.0

    @property
    def bottom(self) -> float:
        return float(np.percentile(self.heights, 2)) if self.size else 0.0

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)

    def box(self, width: int) -> tuple[int, int, int, int]:
        """(u_min, v_min, u_max, v_max) in pixels, inclusive."""
        v, u = np.divmod(self.pixels, width)
        return int(u.min()), int(v.min()), int(u.max()), int(v.max())


@dataclass(frozen=True, eq=False)
class Scene:
    """One segmented frame: the plane, the candidate points and the clusters among them."""

    plane: Plane
    width: int
    height: int
    points: np.ndarray              # (h*w, 3) world points of every pixel (garbage where depth 0)
    valid: np.ndarray               # (h*w,) depth > 0
    candidate: np.ndarray           # (h*w,) bool: above the plane, inside its extent, not robot
    robot: np.ndarray               # (h*w,) bool: on the robot's geometry
    segments: list[Segment] = field(default_factory=list)
    timing_ms: dict = field(default_factory=dict)
    depth: np.ndarray | None = None  # (h, w) the cleaned depth the points come from
    noise: float = 0.0              # a: depth noise sigma = a z² (the plane's estimate)

    def sigma(self, z) -> np.ndarray:
        """The depth noise (m, one sigma) at range z (m)."""
        return self.noise * np.square(z)


def measure_noise(depth: np.ndarray, step: int = 4) -> float:
    """a in sigma = a z²: the depth noise of a frame, from second differences along rows at
    `step` px (a local plane has none) over pixels with valid depth, robustly (median)."""
    d = depth[::2].astype(np.float64)            # every other row is plenty
    left, mid, right = d[:, :-2 * step], d[:, step:-step], d[:, 2 * step:]
    ok = (left > 0) & (mid > 0) & (right > 0)
    if ok.sum() < 100:
        return 0.0
    second = (left - 2 * mid + right)[ok] / np.square(mid[ok])
    small = np.abs(second) < 0.2                 # steps between surfaces are not noise
    if small.sum() < 100:
        return 0.0
    return float(1.4826 * np.median(np.abs(second[small])) / math.sqrt(6.0))


def clean_depth(depth: np.ndarray, params: "SegmentationParams",
                noise: float | None = None) -> tuple[np.ndarray, float]:
    """(cleaned depth, a): a noisy (stereo) depth smoothed edge-preservingly, with the pixels on
    depth steps (flying pixels) and isolated returns removed; a noise-free one unchanged.
    `noise`: the raw depth's a when already measured (on the whole frame, for a crop of it)."""
    a = measure_noise(depth) if noise is None else noise
    if a < params.noise_floor:
        return depth, a
    d = np.ascontiguousarray(depth, dtype=np.float32)
    valid = d > 0
    out = cv2.bilateralFilter(d, params.smooth_px, params.smooth_range, params.smooth_px)
    out[~valid] = 0.0
    # 3x3 depth range over valid pixels: a step (or a flying pixel between two surfaces)
    big = np.float32(1e3)
    lo = cv2.erode(np.where(valid, out, big), np.ones((3, 3), np.uint8))
    hi = cv2.dilate(out, np.ones((3, 3), np.uint8))
    step = np.maximum(np.float32(params.edge_step), np.float32(6.0 * a) * out * out)
    edge = valid & (hi - lo > step)
    keep = valid & ~edge
    neighbours = cv2.boxFilter(keep.astype(np.uint8), cv2.CV_16U, (3, 3), normalize=False)
    keep &= neighbours >= 6                     # itself + 5 of its 8 neighbours
    out[~keep] = 0.0
    return out, max(measure_noise(out), params.noise_floor)   # the noise left after smoothing


def world_points(depth: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray) -> np.ndarray:
    """(h*w, 3) world points of every pixel (depth 0 maps to the camera centre)."""
    h, w = depth.shape
    R, t = np.asarray(T_world_camera[:3, :3], dtype=np.float64), T_world_camera[:3, 3]
    dirs = _ray_directions(h, w, np.asarray(K, dtype=np.float64).tobytes(), R.tobytes())
    return dirs * depth.astype(np.float64).reshape(-1, 1) + t


def pixel_points(depth: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(n, 3) world points of the flat pixel indices `pixels` (the same values as
    `world_points(...)[pixels]`, without back-projecting the whole frame)."""
    h, w = depth.shape
    R, t = np.asarray(T_world_camera[:3, :3], dtype=np.float64), T_world_camera[:3, 3]
    dirs = _ray_directions(h, w, np.asarray(K, dtype=np.float64).tobytes(), R.tobytes())
    return dirs[pixels] * depth.reshape(-1)[pixels].astype(np.float64)[:, None] + t


@functools.lru_cache(maxsize=4)
def _ray_directions(h: int, w: int, K_bytes: bytes, R_bytes: bytes) -> np.ndarray:
    """World directions of every pixel's ray (z = 1 in the camera): the head camera rarely
    moves, so the (h*w, 3) product with its rotation is made once, not per frame."""
    K = np.frombuffer(K_bytes).reshape(3, 3)
    R = np.frombuffer(R_bytes).reshape(3, 3)
    rays = np.empty((h, w, 3))
    rays[..., 0] = ((np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0])[None, :]
    rays[..., 1] = ((np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1])[:, None]
    rays[..., 2] = 1.0
    dirs = rays.reshape(-1, 3) @ R.T
    dirs.setflags(write=False)
    return dirs


def _plane_frame(normal: np.ndarray, offset: float, anchor: np.ndarray) -> np.ndarray:
    """A frame with z = normal, x as close to world x as possible, origin = anchor's foot."""
    x = np.array([1.0, 0.0, 0.0]) - normal * normal[0]
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, normal
    T[:3, 3] = anchor - normal * (anchor @ normal + offset)
    return T


def fit_plane(points: np.ndarray, params: SegmentationParams = SegmentationParams(),
              ranges: np.ndarray | None = None, noise: float = 0.0) -> Plane:
    """The support plane among (n, 3) world points (RANSAC with a gravity prior + refinement).
    `ranges` (n,): each point's depth, with `noise` the a of sigma = a z² (0: exact depth):
    the inlier distances grow with the noise where it exceeds the fixed ones."""
    if len(points) < 50:
        raise SegmentationError(f"only {len(points)} depth points: cannot find a support plane")
    if ranges is None:
        ranges = np.ones(len(points))
    rng = np.random.default_rng(params.seed)
    pick = np.arange(len(points)) if len(points) <= 4000 else rng.choice(len(points), 4000, replace=False)
    sample, sample_sigma = points[pick], noise * np.square(ranges[pick])
    # Hypotheses from points at the expected support height when there are enough of them:
    # with the floor in view, triples drawn from all points rarely land on the table at all.
    pool = sample
    if params.expected_height is not None:
        near_height = sample[np.abs(sample[:, 2] - params.expected_height) < params.height_window]
        pool = near_height if len(near_height) >= 50 else sample
    triples = pool[rng.integers(0, len(pool), (params.ransac_iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-9
    normals[ok] /= norms[ok, None]
    normals *= np.where(normals[:, 2:3] < 0, -1.0, 1.0)
    ok &= normals[:, 2] >= np.cos(np.radians(params.max_tilt_deg))
    if not ok.any():
        raise SegmentationError("no horizontal support plane in view")
    normals, triples = normals[ok], triples[ok]
    offsets = -np.einsum("ij,ij->i", normals, triples[:, 0])
    distance = np.abs(sample @ normals.T + offsets)          # (n, k)
    threshold = np.maximum(params.plane_threshold, params.noise_k * sample_sigma)
    counts = (distance < threshold[:, None]).sum(axis=0)
    heights = -offsets / normals[:, 2]
    near = (np.zeros(len(counts), dtype=bool) if params.expected_height is None
            else np.abs(heights - params.expected_height) < params.height_window)
    if near.any() and counts[near].max() >= 50:
        best = int(np.flatnonzero(near)[np.argmax(counts[near])])
    else:  # the highest of the planes that are nearly as well supported as the best
        good = counts >= 0.8 * counts.max()
        best = int(np.flatnonzero(good)[np.argmax(heights[good])])
    normal, offset = normals[best], offsets[best]
    sigma = noise * np.square(ranges)
    schedule = [(params.plane_threshold, params.noise_k), (params.refine_threshold, 2.0)]
    if noise > 0:   # more rounds: the noise is re-measured on the plane each time
        schedule = [(params.plane_threshold, params.noise_k)] * 2 + [(params.refine_threshold, 2.0)] * 2
    for fixed, k in schedule:
        residual = points @ normal + offset
        mask = np.abs(residual) < np.maximum(fixed, k * sigma)
        inliers = points[mask]
        if len(inliers) < 3:
            raise SegmentationError("the support plane has too few points")
        weights = 1.0 / np.maximum(sigma[mask], 1e-3) ** 2 if noise > 0 else np.ones(len(inliers))
        centre = (inliers * weights[:, None]).sum(axis=0) / weights.sum()
        _, _, vt = np.linalg.svd((inliers - centre) * np.sqrt(weights)[:, None], full_matrices=False)
        normal = vt[2] * (1.0 if vt[2, 2] > 0 else -1.0)
        offset = -normal @ centre
        if noise > 0:   # re-measure a on the plane: sigma of residual / z² (MAD, truncation-corrected)
            r = (inliers @ normal + offset) / np.square(ranges[mask])
            noise = max(float(1.4826 * np.median(np.abs(r))), 1e-6)
            sigma = noise * np.square(ranges)
    frame = _plane_frame(normal, offset, centre)
    xy = (inliers - frame[:3, 3]) @ frame[:3, :2]
    hull = xy[ConvexHull(xy).vertices] if len(xy) >= 3 else xy
    return Plane(normal, float(offset), hull, frame, len(inliers), float(noise))


def inside_convex_polygon(vertices: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Which (n, 2) points lie inside (or on) the convex polygon with counter-clockwise
    ``vertices`` (ConvexHull's order): left of every edge. False for all with < 3 vertices."""
    if len(vertices) < 3:
        return np.zeros(len(xy), dtype=bool)
    edges = np.roll(vertices, -1, axis=0) - vertices
    inside = np.ones(len(xy), dtype=bool)
    for start, edge in zip(vertices, edges):   # a few dozen edges; vectorised over points
        inside &= edge[0] * (xy[:, 1] - start[1]) - edge[1] * (xy[:, 0] - start[0]) >= 0.0
    return inside


def segment(depth: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray,
            robot_mask=None, params: SegmentationParams = SegmentationParams()) -> Scene:
    """Plane, candidates and clusters of one frame. `robot_mask(points) -> bool array` marks
    points on the robot (see robot.RobotMask)."""
    import time

    timing = {}
    t0 = time.perf_counter()
    h, w = depth.shape
    depth, noise = clean_depth(depth, params)
    timing["clean"] = (time.perf_counter() - t0) * 1e3
    points = world_points(depth, K, T_world_camera)
    flat_depth = depth.reshape(-1).astype(np.float64)
    valid = flat_depth > 0
    grid = np.zeros((h, w), dtype=bool)
    grid[::params.stride, ::params.stride] = True
    sub = grid.reshape(-1) & valid
    plane = fit_plane(points[sub], params, flat_depth[sub], noise if noise >= params.noise_floor else 0.0)
    noise = plane.noise if noise >= params.noise_floor else 0.0
    timing["plane"] = (time.perf_counter() - t0) * 1e3

    t1 = time.perf_counter()
    height = np.full(h * w, -1.0)
    height[valid] = plane.height(points[valid])
    low = np.maximum(params.min_height, params.noise_k * noise * np.square(flat_depth))
    above = valid & (height > low) & (height < params.max_height)
    if noise > 0:   # isolated points above the threshold are the table's noise tail
        grid_above = above.reshape(h, w).astype(np.uint8)
        count = cv2.boxFilter(grid_above, cv2.CV_16U, (3, 3), normalize=False).reshape(-1)
        above &= count >= params.min_neighbours + 1
    index = np.flatnonzero(above)
    local = plane.to_plane(points[index])
    inside = inside_convex_polygon(plane.hull, local[:, :2])
    index, local = index[inside], local[inside]
    robot = np.zeros(h * w, dtype=bool)
    if robot_mask is not None and len(index):
        on_robot = robot_mask(points[index])
        robot[index[on_robot]] = True
        index, local = index[~on_robot], local[~on_robot]
    candidate = np.zeros(h * w, dtype=bool)
    candidate[index] = True
    timing["candidates"] = (time.perf_counter() - t1) * 1e3

    t2 = time.perf_counter()
    segments = []
    if len(index):
        cells = np.floor(local / params.voxel).astype(np.int64)
        cells -= cells.min(axis=0)
        shape = tuple(cells.max(axis=0) + 1)
        occupied = np.zeros(shape, dtype=bool)
        occupied[cells[:, 0], cells[:, 1], cells[:, 2]] = True
        labels, count = ndimage.label(occupied, structure=np.ones((3, 3, 3), dtype=bool))
        point_label = labels[cells[:, 0], cells[:, 1], cells[:, 2]]
        order = np.argsort(point_label, kind="stable")
        bounds = np.searchsorted(point_label[order], np.arange(1, count + 2))
        for label in range(1, count + 1):
            members = order[bounds[label - 1]:bounds[label]]
            if len(members) < params.min_points:
                continue
            pix = index[members]
            if noise > 0 and local[members, 2].max() < (params.noise_k + 1.5) * noise * np.median(flat_depth[pix]) ** 2:
                continue    # no higher than the table's noise: a bump of it, not a thing on it
            segments.append(Segment(label, pix, points[pix], local[members, :2],
                                    local[members, 2]))
    timing["clusters"] = (time.perf_counter() - t2) * 1e3
    return Scene(plane, w, h, points, valid, candidate, robot, segments, timing, depth, noise)
