"""The robot's own body in the camera's view: which observed points lie on it.

The arms and hands hang over the table in front of the head camera; their points must never
be taken for objects. With the joint positions (the canonical 24-vector of the robot state)
forward kinematics places every visual primitive of the URDF (boxes, cylinders, spheres) in
world, and a point is "robot" when it lies inside one of them grown by `margin`. The test is a
lookup in a voxel grid of the grown primitives (built once per configuration; a
lookup of 10^5 points takes ~2 ms; a configuration within 1e-4 rad of the last one reuses its
grid).
"""

from __future__ import annotations

import threading

import coal
import numpy as np
import pinocchio as pin

from shared.robot.kinematics import RobotKinematics
from shared.robot.urdf import URDF_PATH

_KINDS = {"box": 0, "cylinder": 1, "sphere": 2}


class RobotMask:
    """Point-in-robot tests at a joint configuration. Thread-safe (one lock around FK)."""

    # rad: configurations this close share the cached grid (1e-4 rad moves a point 1 m from the
    # joint by 0.1 mm, far inside the margin). A robot at rest reports joints that differ by
    # ~1e-6 rad from frame to frame (the position controllers settle), and the grid takes
    # ~25-70 ms to build.
    same_configuration = 1e-4

    def __init__(self, margin: float = 0.005, voxel: float = 0.01, urdf_path=URDF_PATH):
        self.margin = margin
        self.voxel = voxel
        self._cache = None
        self._kin = RobotKinematics(urdf_path)
        self._geom = pin.buildGeomFromUrdf(self._kin.model, str(urdf_path), pin.VISUAL)
        self._geom_data = self._geom.createData()
        self._lock = threading.Lock()
        kinds, sizes = [], []
        for obj in self._geom.geometryObjects:
            g = obj.geometry
            if isinstance(g, coal.Box):
                kinds.append(0)
                sizes.append(np.asarray(g.halfSide, dtype=np.float64))
            elif isinstance(g, coal.Cylinder):
                kinds.append(1)
                sizes.append(np.array([g.radius, g.radius, g.halfLength]))
            elif isinstance(g, coal.Sphere):
                kinds.append(2)
                sizes.append(np.array([g.radius] * 3))
            else:  # a mesh or other shape: its bounding sphere
                kinds.append(2)
                g.computeLocalAABB()
                sizes.append(np.array([g.aabb_radius] * 3))
        self._kinds = np.array(kinds)
        self._half = np.array(sizes)
        self._radius = np.where(self._kinds == 0, np.linalg.norm(self._half, axis=1),
                                np.where(self._kinds == 1, np.hypot(self._half[:, 0], self._half[:, 2]),
                                         self._half[:, 0]))

    def poses(self, q) -> np.ndarray:
        """(S, 4, 4) world poses of the primitives at canonical joint vector q."""
        q_pin = self._kin.to_pinocchio(q)
        with self._lock:
            pin.forwardKinematics(self._kin.model, self._kin.data, q_pin)
            pin.updateGeometryPlacements(self._kin.model, self._kin.data, self._geom, self._geom_data)
            return np.array([m.homogeneous for m in self._geom_data.oMg])

    def contains(self, q, points: np.ndarray) -> np.ndarray:
        """(n,) bool: the world points that lie on the robot (within `margin`, rounded up to
        the voxel grid)."""
        points = np.asarray(points, dtype=np.float64)
        if not len(points):
            return np.zeros(0, dtype=bool)
        origin, grid = self.occupancy(q)
        cells = np.floor((points - origin) / self.voxel).astype(np.int64)
        inside = np.all((cells >= 0) & (cells < np.array(grid.shape)), axis=1)
        out = np.zeros(len(points), dtype=bool)
        c = cells[inside]
        out[inside] = grid[c[:, 0], c[:, 1], c[:, 2]]
        return out

    def occupancy(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(origin, bool grid) of the voxels the robot (grown by `margin`) occupies at q;
        the last configuration's grid is cached."""
        q = np.asarray(q, dtype=np.float64)
        with self._lock:
            if self._cache is not None and np.abs(self._cache[0] - q).max() <= self.same_configuration:
                return self._cache[1], self._cache[2]
        poses = self.poses(q)
        # a voxel is the robot's when its centre lies in a primitive grown by the margin plus
        # half the voxel's diagonal: then every point within `margin` of the robot is caught
        grow = self.margin + self.voxel * np.sqrt(3.0) / 2.0
        reach = np.linalg.norm(self._half, axis=1)[:, None] + grow
        lo = (poses[:, :3, 3] - reach).min(axis=0)
        hi = (poses[:, :3, 3] + reach).max(axis=0)
        origin = np.floor(lo / self.voxel) * self.voxel
        shape = tuple(np.ceil((hi - origin) / self.voxel).astype(int) + 1)
        grid = np.zeros(shape, dtype=bool)
        for s, pose in enumerate(poses):
            half = self._half[s] + grow
            corners = np.array(np.meshgrid(*[[-1, 1]] * 3, indexing="ij")).reshape(3, -1).T * half
            world = corners @ pose[:3, :3].T + pose[:3, 3]
            c0 = np.maximum(np.floor((world.min(axis=0) - origin) / self.voxel).astype(int), 0)
            c1 = np.minimum(np.ceil((world.max(axis=0) - origin) / self.voxel).astype(int) + 1, shape)
            axes = [np.arange(a, b) for a, b in zip(c0, c1)]
            cells = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            local = (origin + (cells + 0.5) * self.voxel - pose[:3, 3]) @ pose[:3, :3]
            if self._kinds[s] == 0:
                inside = np.all(np.abs(local) <= half, axis=1)
            elif self._kinds[s] == 1:
                inside = (np.hypot(local[:, 0], local[:, 1]) <= half[0]) & (np.abs(local[:, 2]) <= half[2])
            else:
                inside = np.linalg.norm(local, axis=1) <= half[0]
            c = cells[inside]
            grid[c[:, 0], c[:, 1], c[:, 2]] = True
        with self._lock:
            self._cache = (q.copy(), origin, grid)
        return origin, grid

    def for_configuration(self, q):
        """A `points -> bool` callable bound to configuration q (what segmentation takes)."""
        q = np.array(q, dtype=np.float64)
        return lambda points: self.contains(q, points)
