"""What perception precomputes from each catalog object's CAD model (once per process).

An :class:`ObjectModel` holds the model surface as points with outward normals (for ICP, a
KD-tree in the mesh frame; for render-and-compare, a denser set), the size figures the
identification gates on (height, footprint radius), the expected colour as chromaticity, and
the yaw range that the object's symmetry leaves to search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache, cached_property

import numpy as np
from scipy.spatial import cKDTree

from shared.objects.catalog import CatalogObject, load_catalog
from shared.objects.mesh import sample_surface

# Points on the model surface: the scoring set is dense enough that, seen from the head camera
# (~3 mm per pixel at 0.85 m at 640x360), every pixel the model covers gets a few points.
SCORING_POINTS = 6000
ICP_POINTS = 4000
# Nearest-point lookups (the ICP's correspondences) go through a grid around the model that
# stores the nearest ICP point of each cell: O(1) per query instead of a KD-tree descent.
GRID_CELL = 0.003
GRID_MARGIN = 0.03
GRID_K = 4


def chromaticity(rgb) -> np.ndarray:
    """(..., 2) r and g over r + g + b: colour with the brightness divided out."""
    rgb = np.asarray(rgb, dtype=np.float64)
    total = rgb.sum(axis=-1, keepdims=True) + 1e-6
    return (rgb / total)[..., :2]


# A camera's auto white balance misses by up to ~20 % in red or blue against green (mixed or
# coloured light); a colour is compared with the model's under every such gain.
WHITE_BALANCE_GAINS = np.linspace(0.8, 1.25, 10)


def colour_distance(rgb, chroma: np.ndarray) -> float:
    """Chromaticity distance of an observed colour (r, g, b) to a model's chromaticity, the
    least over the white-balance gains a camera may have applied (red and blue against green,
    WHITE_BALANCE_GAINS each): a scene's white balance shifts every colour in it alike, so
    this is what identification can rely on."""
    rgb = np.asarray(rgb, dtype=np.float64)
    r = rgb[0] / WHITE_BALANCE_GAINS[:, None]
    b = rgb[2] / WHITE_BALANCE_GAINS[None, :]
    total = r + rgb[1] + b + 1e-6
    dr, dg = r / total - chroma[0], rgb[1] / total - chroma[1]
    return float(np.sqrt((dr * dr + dg * dg).min()))


@dataclass(frozen=True, eq=False)
class ObjectModel:
    name: str
    obj: CatalogObject
    points: np.ndarray          # (N, 3) scoring points, mesh frame
    normals: np.ndarray         # (N, 3) their outward normals
    icp_points: np.ndarray      # (M, 3) ICP target points, mesh frame
    icp_normals: np.ndarray
    tree: cKDTree               # over icp_points
    height: float               # m, top of the model above its support face
    radius: float               # m, footprint radius about the frame's z axis
    chroma: np.ndarray          # (2,) chromaticity of the catalog colour
    yaw_period: float           # rad: yaws that differ by this give the same shape (2π: none)
    grid_origin: np.ndarray     # (3,) corner of the nearest-point grid, mesh frame
    grid_cell: float            # m
    grid: np.ndarray            # (a, b, c, GRID_K) int16: the ICP points nearest each cell centre

    def nearest(self, points: np.ndarray) -> np.ndarray:
        """(...,) index of the nearest ICP point to each mesh-frame point (the best of the
        GRID_K nearest to its cell's centre: exact but for rare ties), -1 for points outside
        the grid (farther than GRID_MARGIN from the model's box)."""
        flat_points = points.reshape(-1, 3)
        cells = ((flat_points - self.grid_origin) * (1.0 / self.grid_cell)).astype(np.int64)
        shape = self.grid.shape
        inside = ((flat_points >= self.grid_origin).all(axis=1) & (cells[:, 0] < shape[0])
                  & (cells[:, 1] < shape[1]) & (cells[:, 2] < shape[2]))
        out = np.full(len(flat_points), -1, dtype=np.int64)
        c = cells[inside]
        options = self.grid_flat[(c[:, 0] * shape[1] + c[:, 1]) * shape[2] + c[:, 2]]  # (n, k)
        diff = self.icp_points[options] - flat_points[inside][:, None, :]
        d2 = np.einsum("nki,nki->nk", diff, diff)
        out[inside] = np.take_along_axis(options, np.argmin(d2, axis=1)[:, None], 1)[:, 0]
        return out.reshape(points.shape[:-1])

    @cached_property
    def area(self) -> float:
        """m², the mesh's surface area (the scoring points' density is SCORING_POINTS / area)."""
        v = np.asarray(self.obj.mesh.vertices, dtype=np.float64)
        f = np.asarray(self.obj.mesh.faces)
        return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())

    def coverage_cell(self, depth: float, focal: float) -> int:
        """Pixels per side of the cells render-and-compare measures coverage on, at this range:
        big enough that a surface facing the camera puts about 2 scoring points in each (2 px
        for a cup at the head camera's range, 3 for the tray)."""
        per_pixel = len(self.points) / self.area * (depth / focal) ** 2
        return int(np.clip(math.ceil(math.sqrt(2.0 / max(per_pixel, 1e-9))), 2, 4))

    @cached_property
    def grid_flat(self) -> np.ndarray:
        return self.grid.reshape(-1, self.grid.shape[-1]).astype(np.int64)

    @property
    def diameter(self) -> float:
        return self.obj.diameter

    @property
    def continuous(self) -> bool:
        return self.obj.symmetry.type == "continuous"

    def canonical_rotation(self, R: np.ndarray) -> np.ndarray:
        """The one rotation among the symmetric equivalents of R that perception reports.

        Continuous symmetry about the model's z: the frame's x axis is turned as close to
        world +x as the axis allows (the yaw is unobservable, so it is fixed by convention).
        Discrete symmetry: the equivalent whose x axis is closest to world +x. Asymmetric
        models are returned as they are.
        """
        sym = self.obj.symmetry
        if sym.type == "none":
            return R
        axis = R @ np.asarray(sym.axis, dtype=np.float64)
        if sym.type == "continuous":
            x = np.array([1.0, 0.0, 0.0]) - axis * axis[0]
            if np.linalg.norm(x) < 1e-6:  # axis along world x: use world z instead
                x = np.array([0.0, 0.0, 1.0]) - axis * axis[2]
            x /= np.linalg.norm(x)
            # R' = R Rz(phi) with R' x_model = x; the model axis must be z for this form
            local = R.T @ x
            phi = math.atan2(local[1], local[0])
            c, s = math.cos(phi), math.sin(phi)
            return R @ _axis_rotation(np.asarray(sym.axis, dtype=np.float64), c, s)
        candidates = R @ sym.rotations()
        return candidates[int(np.argmax(candidates[:, 0, 0]))]


def _axis_rotation(axis: np.ndarray, c: float, s: float) -> np.ndarray:
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


@cache
def object_model(name: str) -> ObjectModel:
    """The precomputed model of a catalog object (name or alias; raises UnknownObjectError)."""
    obj = load_catalog().get(name)
    if obj.name != name:
        return object_model(obj.name)
    points, normals = sample_surface(obj.mesh, SCORING_POINTS, seed=1)
    icp_points, icp_normals = sample_surface(obj.mesh, ICP_POINTS, seed=2)
    for array in (points, normals, icp_points, icp_normals):
        array.flags.writeable = False
    sym = obj.symmetry
    if sym.type == "continuous":
        period = 0.0
    elif sym.type == "discrete":
        period = 2.0 * math.pi / sym.order
    else:
        period = 2.0 * math.pi
    tree = cKDTree(icp_points)
    lo = icp_points.min(axis=0) - GRID_MARGIN
    hi = icp_points.max(axis=0) + GRID_MARGIN
    axes = [np.arange(a + GRID_CELL / 2, b, GRID_CELL) for a, b in zip(lo, hi)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    grid = tree.query(centres.reshape(-1, 3), k=GRID_K, workers=-1)[1].astype(np.int16)
    grid = grid.reshape(*centres.shape[:3], GRID_K)
    grid.flags.writeable = False
    return ObjectModel(
        name=obj.name, obj=obj, points=points, normals=normals, icp_points=icp_points,
        icp_normals=icp_normals, tree=tree, grid_origin=lo, grid_cell=GRID_CELL, grid=grid,
        height=float(obj.mesh.vertices[:, 2].max()), radius=obj.footprint_radius,
        chroma=chromaticity(obj.rgba[:3]), yaw_period=period)
