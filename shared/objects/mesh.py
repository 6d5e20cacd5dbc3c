"""Triangle meshes of the object models: OBJ input/output, mass properties, surface sampling.

A `Mesh` is a closed (watertight) surface with faces wound counter-clockwise seen from outside,
in metres, in the object's canonical frame (see catalog.json). The same files are used by the
sim (visual geometry), perception (model points, rendering) and the planner (collision).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, HalfspaceIntersection

OBJ_DECIMALS = 6  # 1 µm: far below any physical tolerance, keeps the committed files stable


def _frozen(array, dtype) -> np.ndarray:
    out = np.array(array, dtype=dtype)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class Mesh:
    vertices: np.ndarray          # (N, 3) float64, metres
    faces: np.ndarray             # (M, 3) int64, counter-clockwise seen from outside
    uv: np.ndarray | None = None  # (N, 2) texture coordinates, one per vertex

    def __post_init__(self):
        object.__setattr__(self, "vertices", _frozen(self.vertices, np.float64).reshape(-1, 3))
        object.__setattr__(self, "faces", _frozen(self.faces, np.int64).reshape(-1, 3))
        if self.uv is not None:
            object.__setattr__(self, "uv", _frozen(self.uv, np.float64).reshape(-1, 2))
            if len(self.uv) != len(self.vertices):
                raise ValueError("a mesh needs exactly one uv per vertex")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("face index out of range")

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): the minimum and maximum corner of the axis-aligned bounding box."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extents(self) -> np.ndarray:
        return np.ptp(self.vertices, axis=0)

    @property
    def triangles(self) -> np.ndarray:
        """(M, 3, 3) corner positions of each face."""
        return self.vertices[self.faces]

    def face_areas(self) -> np.ndarray:
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def transformed(self, T) -> "Mesh":
        T = np.asarray(T, dtype=np.float64)
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.faces, self.uv)


def concatenate(meshes) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    return Mesh(np.concatenate([m.vertices for m in meshes]),
                np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]))


def convex_hull(points) -> Mesh:
    """The convex hull of a point set as a closed, outward-wound mesh of its hull vertices."""
    hull = ConvexHull(np.asarray(points, dtype=np.float64))
    faces = hull.simplices.copy()
    corners = hull.points[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    inward = np.einsum("ij,ij->i", normals, hull.equations[:, :3]) < 0
    faces[inward] = faces[inward][:, ::-1]
    used, faces = np.unique(faces, return_inverse=True)
    return Mesh(hull.points[used], faces.reshape(-1, 3))


def inset_convex(mesh: Mesh, distance: float) -> Mesh:
    """A convex mesh with every face plane moved inwards by `distance`."""
    hull = ConvexHull(mesh.vertices)
    halfspaces = hull.equations + np.array([0.0, 0.0, 0.0, distance])
    inside = mesh.vertices.mean(axis=0)
    if (halfspaces[:, :3] @ inside + halfspaces[:, 3]).max() >= 0:
        raise ValueError(f"a convex piece is too thin to inset by {distance} m")
    return convex_hull(HalfspaceIntersection(halfspaces, inside).intersections)


def simplify_convex(mesh: Mesh, max_vertices: int) -> Mesh:
    """The hull of at most `max_vertices` of a convex mesh's vertices, spread by farthest-point
    sampling (physics engines slow down with hulls of many vertices)."""
    points = mesh.vertices
    if len(points) <= max_vertices:
        return mesh
    chosen = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < max_vertices:
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return convex_hull(points[chosen])


# --- topology and mass properties ------------------------------------------------------------

def is_watertight(mesh: Mesh) -> bool:
    """Closed, oriented 2-manifold: every directed edge occurs once and its reverse once."""
    f = mesh.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    if len(np.unique(edges, axis=0)) != len(edges):
        return False
    forward = {tuple(e) for e in edges.tolist()}
    return all((b, a) in forward for a, b in forward)


def mass_properties(mesh: Mesh, mass: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, centre of mass and inertia tensor about the centre of mass of a uniform solid.

    Sums signed tetrahedra (origin, face): ∫ x xᵀ dV = V/20 (Σ vᵢvᵢᵀ + (Σ vᵢ)(Σ vᵢ)ᵀ) each.
    """
    t = mesh.triangles
    volumes = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0
    volume = float(volumes.sum())
    if volume <= 0:
        raise ValueError("mesh encloses no volume: not closed or wound inwards")
    corner_sum = t.sum(axis=1)
    com = (volumes[:, None] * corner_sum).sum(axis=0) / (4.0 * volume)
    second = np.einsum("i,ijk,ijl->kl", volumes / 20.0, t, t)
    second += np.einsum("i,ik,il->kl", volumes / 20.0, corner_sum, corner_sum)
    density = mass / volume
    second_about_com = density * second - mass * np.outer(com, com)
    inertia = np.trace(second_about_com) * np.eye(3) - second_about_com
    return volume, com, inertia


def diameter(points) -> float:
    """Largest distance between two points (computed on the convex hull's vertices)."""
    p = np.asarray(points, dtype=np.float64)
    p = p[ConvexHull(p).vertices]
    return float(np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=-1).max()))


def sample_surface(mesh: Mesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`count` points uniformly distributed over the surface, and their outward unit normals.

    Deterministic for a given seed, so that model point sets are reproducible.
    """
    rng = np.random.default_rng(seed)
    areas = mesh.face_areas()
    face = rng.choice(len(areas), size=count, p=areas / areas.sum())
    u, v = rng.random((2, count))
    flip = u + v > 1.0  # fold the square onto the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = mesh.triangles[face]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    normals = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


# --- OBJ files ------------------------------------------------------------------------------

def _number_rows(prefix: str, values: np.ndarray) -> list[str]:
    # + 0.0 turns rounded -0.0 into 0.0 so that the files do not flicker between platforms
    rounded = np.round(values, OBJ_DECIMALS) + 0.0
    return [prefix + " ".join(f"{x:.{OBJ_DECIMALS}f}" for x in row) for row in rounded]


def obj_text(parts: dict[str, Mesh], header: str = "") -> str:
    """Wavefront OBJ text with one named object ("o") per part; PyBullet loads each part of a
    collision OBJ as its own convex hull."""
    lines = [f"# {line}" for line in header.splitlines()]
    offset = 1
    for name, mesh in parts.items():
        lines.append(f"o {name}")
        lines += _number_rows("v ", mesh.vertices)
        if mesh.uv is not None:
            lines += _number_rows("vt ", mesh.uv)
            lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (mesh.faces + offset).tolist()]
        else:
            lines += [f"f {a} {b} {c}" for a, b, c in (mesh.faces + offset).tolist()]
        offset += len(mesh.vertices)
    return "\n".join(lines) + "\n"


def read_obj_parts(path: str | Path) -> dict[str, Mesh]:
    """Read an OBJ written by `obj_text` (or any triangle OBJ): one mesh per named object."""
    faces_by_part: dict[str, list] = {}
    faces = faces_by_part.setdefault("mesh", [])
    vertices, uvs = [], []
    for line in Path(path).read_text().splitlines():
        fields = line.split()
        if not fields:
            continue
        if fields[0] == "o":
            faces = faces_by_part.setdefault(" ".join(fields[1:]), [])
        elif fields[0] == "v":
            vertices.append([float(x) for x in fields[1:4]])
        elif fields[0] == "vt":
            uvs.append([float(x) for x in fields[1:3]])
        elif fields[0] == "f":
            if len(fields) != 4:
                raise ValueError(f"{path}: only triangles are supported, got {line!r}")
            faces.append([int(f.split("/")[0]) - 1 for f in fields[1:]])
    vertices = np.array(vertices, dtype=np.float64)
    uv = np.array(uvs, dtype=np.float64) if len(uvs) == len(vertices) else None
    meshes = {}
    for name, part_faces in faces_by_part.items():
        if part_faces:
            used, local = np.unique(np.array(part_faces), return_inverse=True)
            meshes[name] = Mesh(vertices[used], local.reshape(-1, 3),
                                None if uv is None else uv[used])
    return meshes


def read_obj(path: str | Path) -> Mesh:
    """All parts of an OBJ file as one mesh."""
    parts = list(read_obj_parts(path).values())
    return parts[0] if len(parts) == 1 else concatenate(parts)
