"""Procedural solid modelling for the object models (numpy, Qhull for hulls; deterministic).

Three ways to build a closed, outward-wound surface, each producing one manifold shell (no
interpenetrating parts, so sampled model points all lie on the visible surface):

- `sweep`: stitch a sequence of closed loops (circles of a lathe, rounded rectangles of a tray,
  cross-sections of a handle) into a tube; an end loop that is a single point closes it with a
  fan. Quads can be left out to open a hole in which another sweep (a handle, a nozzle) starts.
- `extrude`: a planar silhouette extruded with per-vertex width and chamfered edges.
- `star_surface` then `shrink_wrap`: a signed-distance blob (plush shapes), first seen as rays
  from a centre, then relaxed onto its surface.

Winding rule of `sweep`: a face's normal is (loop direction) × (sweep direction); loops running
counter-clockwise about +z and sections rising in z give normals that point away from the axis.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .mesh import Mesh, convex_hull

SDF = Callable[[np.ndarray], np.ndarray]  # (N, 3) points -> (N,) signed distance, < 0 inside


# --- sweeps ---------------------------------------------------------------------------------

def sweep(sections: Sequence[np.ndarray], base: Mesh | None = None,
          omit: np.ndarray | None = None) -> tuple[Mesh, np.ndarray]:
    """Stitch consecutive sections into quads (two triangles each).

    A section is a new loop (K, 3) float array, a new pole (3,) float array (first or last
    section only: closes the tube with a fan), or a loop of existing vertex indices of `base`
    (K,) int array. `omit` (len(sections) - 1, K) bool marks quads to leave out. Returns the
    mesh (base plus the new vertices and faces) and the (S, K) vertex index grid.
    """
    vertices = [] if base is None else [base.vertices]
    count = next(len(s) for s in map(np.asarray, sections) if s.ndim == 2 or s.dtype.kind in "iu")
    next_index = 0 if base is None else len(base.vertices)
    rows = []
    for section in map(np.asarray, sections):
        if section.dtype.kind in "iu":
            rows.append(section)
            continue
        points = section.reshape(-1, 3)
        vertices.append(points)
        rows.append(np.arange(next_index, next_index + len(points)) if len(points) > 1
                    else np.full(count, next_index))
        next_index += len(points)
    grid = np.stack(rows)
    a, d = grid[:-1], grid[1:]
    b, c = np.roll(a, -1, axis=1), np.roll(d, -1, axis=1)
    quads = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=2)
    if omit is not None:
        quads = quads[~omit]
    faces = quads.reshape(-1, 3)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                  & (faces[:, 2] != faces[:, 0])]  # fans at poles
    if base is not None:
        faces = np.concatenate([base.faces, faces])
    return Mesh(np.concatenate(vertices), faces), grid


def patch_boundary(rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
    """(row, col) grid cells around the quad patch rows[0]..rows[1] × cols[0]..cols[1].

    Counter-clockwise in (col, row), which is the order a sweep starting in that hole needs;
    mirroring the rows gives the order a sweep ending in the mirrored hole needs.
    """
    (r0, r1), (c0, c1) = rows, cols
    cells = ([(r0, c) for c in range(c0, c1)] + [(r, c1) for r in range(r0, r1)]
             + [(r1, c) for c in range(c1, c0, -1)] + [(r, c0) for r in range(r1, r0, -1)])
    return np.array(cells)


def circle(radius: float, z: float, count: int) -> np.ndarray:
    """`count` points counter-clockwise about +z, starting on -x so that +x is point count/2."""
    angle = -np.pi + 2.0 * np.pi * np.arange(count) / count
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full(count, z)], -1)


def lathe(profile: Sequence[tuple[float, float]], count: int) -> list[np.ndarray]:
    """Sections of a surface of revolution about z from (radius, z) profile points; a point on
    the axis (radius 0) becomes a pole."""
    return [np.array([0.0, 0.0, z]) if r == 0 else circle(r, z, count) for r, z in profile]


def rounded_rectangle(half_x: float, half_y: float, radius: float,
                      count: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` points equally spaced along a rounded rectangle (counter-clockwise about +z,
    starting on -x like `circle`) and their outward unit normals, both (count, 2)."""
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    arcs = []
    for k, (sx, sy) in enumerate(corners):
        start = np.pi + k * np.pi / 2  # outward normal angle where this corner's arc begins
        a = np.linspace(start, start + np.pi / 2, 32)
        centre = np.array([sx * (half_x - radius), sy * (half_y - radius)])
        arcs.append(centre + radius * np.stack([np.cos(a), np.sin(a)], -1))
    dense = np.concatenate([[[-half_x, 0.0]], *arcs, [[-half_x, 0.0]]])
    length = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s = np.arange(count + 1) * length[-1] / count
    points = np.stack([np.interp(s, length, dense[:, i]) for i in range(2)], -1)[:-1]
    tangent = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    normals = np.stack([tangent[:, 1], -tangent[:, 0]], -1)
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


# --- tubes along a path ---------------------------------------------------------------------

def rounded_path(corners: Sequence[Sequence[float]], radius: float, count: int) -> np.ndarray:
    """`count` points equally spaced along a polyline whose inner corners are filleted."""
    corners = np.asarray(corners, dtype=np.float64)
    dense = [corners[0]]
    for prev, corner, nxt in zip(corners[:-2], corners[1:-1], corners[2:]):
        back = (prev - corner) / np.linalg.norm(prev - corner)
        ahead = (nxt - corner) / np.linalg.norm(nxt - corner)
        half = 0.5 * np.arccos(np.clip(back @ ahead, -1.0, 1.0))
        bisector = (back + ahead) / np.linalg.norm(back + ahead)
        centre = corner + bisector * radius / np.sin(half)
        start = corner + back * radius / np.tan(half) - centre
        end = corner + ahead * radius / np.tan(half) - centre
        sweep_angle = np.arccos(np.clip(start @ end / radius**2, -1.0, 1.0))
        for t in np.linspace(0.0, 1.0, 24):  # slerp between the two tangent points
            dense.append(centre + (np.sin((1 - t) * sweep_angle) * start
                                   + np.sin(t * sweep_angle) * end) / np.sin(sweep_angle))
    dense.append(corners[-1])
    dense = np.array(dense)
    length = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s = np.linspace(0.0, length[-1], count)
    return np.stack([np.interp(s, length, dense[:, i]) for i in range(3)], -1)


def tube_sections(start: np.ndarray, path: np.ndarray, binormal,
                  shape: Callable[[np.ndarray, np.ndarray, float], tuple] | None = None
                  ) -> list[np.ndarray]:
    """Loops that carry the cross-section `start` (K, 3), centred on path[0], along a path lying
    in the plane normal to `binormal`: one loop per path[1:].

    The cross-section is expressed in the start frame as (u along the binormal, v along the
    path normal) and placed at each path point; `shape(u, v, s)` may reshape it (s = 0..1).
    """
    binormal = np.asarray(binormal, dtype=np.float64)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normals = np.cross(tangents, binormal)
    u = (start - path[0]) @ binormal
    v = (start - path[0]) @ normals[0]
    loops = []
    for k in range(1, len(path)):
        s = k / (len(path) - 1)
        uk, vk = (u, v) if shape is None else shape(u, v, s)
        loops.append(path[k] + uk[:, None] * binormal + vk[:, None] * normals[k])
    return loops


def superellipse(u: np.ndarray, v: np.ndarray, power: float = 4.0) -> tuple:
    """Pull a rectangular cross-section's points radially onto a superellipse: round corners."""
    a, b = np.abs(u).max(), np.abs(v).max()
    scale = (np.abs(u / a) ** power + np.abs(v / b) ** power) ** (-1.0 / power)
    return u * scale, v * scale


# --- extrusions -----------------------------------------------------------------------------

def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ear_clip(polygon: np.ndarray) -> np.ndarray:
    """Triangulate a simple counter-clockwise polygon (n, 2): (n - 2, 3) vertex indices."""
    remaining = list(range(len(polygon)))
    triangles = []
    while len(remaining) > 3:
        for k in range(len(remaining)):
            a, b, c = remaining[k - 1], remaining[k], remaining[(k + 1) % len(remaining)]
            pa, pb, pc = polygon[a], polygon[b], polygon[c]
            if _cross2(pb - pa, pc - pb) <= 0:
                continue  # reflex corner
            others = polygon[[i for i in remaining if i not in (a, b, c)]]
            inside = ((_cross2(pb - pa, others - pa) >= 0) & (_cross2(pc - pb, others - pb) >= 0)
                      & (_cross2(pa - pc, others - pc) >= 0))
            if not inside.any():
                triangles.append((a, b, c))
                remaining.pop(k)
                break
        else:
            raise ValueError("polygon is not simple and counter-clockwise")
    triangles.append(tuple(remaining))
    return np.array(triangles)


def offset_polygon(polygon: np.ndarray, distance: float) -> np.ndarray:
    """Move every edge of a counter-clockwise polygon inwards by `distance` (mitred corners)."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    edges /= np.linalg.norm(edges, axis=1, keepdims=True)
    inward = np.stack([-edges[:, 1], edges[:, 0]], -1)
    before, after = np.roll(inward, 1, axis=0), inward
    mitre = (before + after) / (1.0 + np.einsum("ij,ij->i", before, after))[:, None]
    return polygon + distance * mitre


def extrude(polygon, half_widths, bevel: float = 0.0) -> tuple[Mesh, list[np.ndarray]]:
    """Extrude a counter-clockwise silhouette (n, 2) given in the (x, z) plane along y, vertex i
    to ±half_widths[i], chamfering all edges by `bevel`. Returns the mesh and its loops (from +y
    to -y), so that callers can build collision pieces from chosen silhouette vertices."""
    polygon = np.asarray(polygon, dtype=np.float64)
    half_widths = np.broadcast_to(np.asarray(half_widths, dtype=np.float64), len(polygon))
    inset = offset_polygon(polygon, bevel)
    layers = [(inset, half_widths), (polygon, half_widths - bevel),
              (polygon, bevel - half_widths), (inset, -half_widths)]
    if bevel == 0.0:
        layers = [layers[1], layers[2]]
    loops = [np.stack([p[:, 0], y, p[:, 1]], -1) for p, y in layers]
    band, grid = sweep(loops)
    cap = ear_clip(inset)
    faces = np.concatenate([band.faces, grid[0][cap][:, ::-1], grid[-1][cap]])
    return Mesh(band.vertices, faces), loops


# --- blob surfaces --------------------------------------------------------------------------

def icosphere(subdivisions: int) -> Mesh:
    """Unit sphere by repeated midpoint subdivision of an icosahedron."""
    golden = (1.0 + 5.0**0.5) / 2.0
    corners = [(0, s1, s2 * golden) for s1 in (-1, 1) for s2 in (-1, 1)]
    corners = np.array([np.roll(c, k) for c in corners for k in range(3)], dtype=np.float64)
    sphere = convex_hull(corners)
    vertices, faces = list(sphere.vertices), sphere.faces
    for _ in range(subdivisions):
        midpoint: dict[tuple[int, int], int] = {}

        def middle(i, j):
            key = (min(i, j), max(i, j))
            if key not in midpoint:
                midpoint[key] = len(vertices)
                vertices.append((vertices[i] + vertices[j]) / 2.0)
            return midpoint[key]

        finer = []
        for a, b, c in faces.tolist():
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            finer += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        faces = np.array(finer)
    vertices = np.array(vertices)
    return Mesh(vertices / np.linalg.norm(vertices, axis=1, keepdims=True), faces)


def star_surface(sdf: SDF, centre, reach: float, subdivisions: int, steps: int = 400) -> Mesh:
    """The outermost crossing of the blob's surface along rays from `centre` through the
    vertices of an icosphere: a closed mesh of the blob with hidden concavities filled."""
    sphere = icosphere(subdivisions)
    centre = np.asarray(centre, dtype=np.float64)
    radii = np.linspace(reach, 0.0, steps)
    rays = centre + sphere.vertices[:, None, :] * radii[None, :, None]
    inside = sdf(rays.reshape(-1, 3)).reshape(len(sphere.vertices), steps) < 0
    first_inside = inside.argmax(axis=1)
    if not inside.any(axis=1).all() or (first_inside == 0).any():
        raise ValueError("the blob must contain its centre and lie within reach")
    outside_r, inside_r = radii[first_inside - 1], radii[first_inside]
    for _ in range(40):  # bisection to far below the 1 µm file precision
        mid = 0.5 * (outside_r + inside_r)
        is_inside = sdf(centre + sphere.vertices * mid[:, None]) < 0
        inside_r = np.where(is_inside, mid, inside_r)
        outside_r = np.where(is_inside, outside_r, mid)
    return Mesh(centre + sphere.vertices * inside_r[:, None], sphere.faces)


def _vertex_normals(mesh: Mesh) -> np.ndarray:
    t = mesh.triangles
    face_normals = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    normals = np.zeros_like(mesh.vertices)
    for k in range(3):
        np.add.at(normals, mesh.faces[:, k], face_normals)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def project_onto(sdf: SDF, points: np.ndarray, steps: int = 3, h: float = 1e-5) -> np.ndarray:
    """Newton steps p <- p - f ∇f / |∇f|² that move points onto the zero level of `sdf`."""
    offsets = np.eye(3) * h
    for _ in range(steps):
        gradient = np.stack([(sdf(points + o) - sdf(points - o)) / (2 * h) for o in offsets], -1)
        points = points - (sdf(points) / (gradient**2).sum(axis=1))[:, None] * gradient
    return points


def shrink_wrap(mesh: Mesh, sdf: SDF, iterations: int = 40) -> Mesh:
    """Relax a surface onto the blob: alternate tangential umbrella smoothing (even vertex
    spacing) with projection onto the zero level. Pulls the webs that `star_surface` spans
    across hidden concavities (ear behind head) into the crease between the parts."""
    count = len(mesh.vertices)
    edges = np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]])
    degree = np.bincount(edges[:, 0], minlength=count)[:, None]
    vertices = mesh.vertices
    for _ in range(iterations):
        mean = np.zeros_like(vertices)
        np.add.at(mean, edges[:, 0], vertices[edges[:, 1]])
        shift = mean / degree - vertices
        normals = _vertex_normals(Mesh(vertices, mesh.faces))
        shift -= np.einsum("ij,ij->i", shift, normals)[:, None] * normals
        vertices = project_onto(sdf, vertices + 0.5 * shift)
    return Mesh(vertices, mesh.faces)


def ellipsoid_sdf(centre, radii) -> SDF:
    """Approximate signed distance of an axis-aligned ellipsoid (exact on its surface)."""
    centre, radii = np.asarray(centre, dtype=np.float64), np.asarray(radii, dtype=np.float64)
    return lambda p: (np.linalg.norm((p - centre) / radii, axis=-1) - 1.0) * radii.min()


def blob_sdf(ellipsoids: Sequence[tuple], blend: float, floor: float = 0.0) -> SDF:
    """Smooth union of ellipsoids (polynomial smooth-min of width `blend`), cut flat at z=floor."""
    parts = [ellipsoid_sdf(c, r) for c, r in ellipsoids]

    def sdf(p):
        d = parts[0](p)
        for part in parts[1:]:
            e = part(p)
            h = np.maximum(blend - np.abs(d - e), 0.0) / blend
            d = np.minimum(d, e) - h * h * blend / 4.0
        return np.maximum(d, floor - p[..., 2])

    return sdf


def sector_hulls(rows: Sequence[np.ndarray], sectors: int) -> list[Mesh]:
    """Convex pieces of a swept wall: the hull of the loops `rows` (each (K, 3)) over each of
    `sectors` equal runs of loop points (neighbours share their boundary points)."""
    count = len(rows[0])
    bounds = np.linspace(0, count, sectors + 1).round().astype(int)
    return [convex_hull(np.concatenate([row[np.arange(lo, hi + 1) % count] for row in rows]))
            for lo, hi in zip(bounds[:-1], bounds[1:])]
