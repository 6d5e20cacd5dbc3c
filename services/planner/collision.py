"""The collision world and the batched validity checker.

The **environment** (`Environment`) is what the planner avoids besides the robot itself: the
table (a box, shared.workcell; always there), obstacles seen by the head camera (occupied
voxels of its point cloud, after removing the robot's own points, the table and the target; see
camera.py), optional extra boxes, and the target object (points on its catalog model at the
pose being planned for, so the hand keeps `object_clearance` from it on its way to the
pre-manipulation pose).

The **checker** (`CollisionChecker`) answers, for a batch of configurations of the moving
arm(s), the smallest clearance to anything less the clearance required for that kind of
obstacle (negative = too close). It checks the moving arms' spheres (robot_model.py) against

- the torso, head, arm bases and the table: a precomputed distance grid bounds every sphere's
  distance (`StaticField`), and only the spheres it cannot clear are measured exactly;
- the camera voxels and the object points: nearest-neighbour distances (KD-trees);
- the arm's own links and the other arm (moving, or standing at its current configuration):
  sphere-to-sphere distances, culled first by the links' then by the sphere groups' bounding
  spheres;
- extra boxes: exact sphere-to-box distances, culled the same way.

The allowed-collision set is the smallest that works: a link and its parent (they share a joint
housing) and link 1 with its own arm base; everything else is checked (`allowed_pairs`).

Performance: one configuration costs ~10 µs in a batch of a few hundred (an edge of a motion,
a whole trajectory), so motions are checked in batches. The arrays are laid out coordinate by
coordinate (x, y and z as separate contiguous arrays), which numpy runs several times faster
than (…, 3) vectors; the one matrix product per batch wants a single-threaded BLAS on a small
shared machine (`limit_blas_threads`).
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from services.planner.config import PlannerConfig
from services.planner.robot_model import LINKS, Box, PlannerRobot
from shared.robot import description as d
from shared.workcell import TABLE


def limit_blas_threads(threads: int = 1) -> bool:
    """Set numpy's OpenBLAS to `threads` threads (the planner's products are small: with two
    busy cores, BLAS threads only wait on each other, ~10x slower). Returns whether it worked."""
    import numpy

    for path in glob.glob(os.path.join(os.path.dirname(numpy.__file__), os.pardir, "numpy.libs", "*openblas*")):
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_", "openblas_set_num_threads"):
            if hasattr(lib, name):
                getattr(lib, name)(ctypes.c_int(threads))
                return True
    return False


def table_box() -> Box:
    """The table of the work cell as one block from the floor to its top: its top and the leg
    panels under it (which the camera does not see) and everything between them, which no
    hand needs."""
    centre = np.array([(TABLE.x_min + TABLE.x_max) / 2, (TABLE.y_min + TABLE.y_max) / 2, TABLE.top_z / 2])
    half = np.array([(TABLE.x_max - TABLE.x_min) / 2, (TABLE.y_max - TABLE.y_min) / 2, TABLE.top_z / 2])
    return Box("table", centre, np.eye(3), half)


def box_distance(points: np.ndarray, box: Box) -> np.ndarray:
    """Signed distance from points (..., 3) to a box (negative inside)."""
    local = (points - box.centre) @ box.rotation
    excess = np.abs(local) - box.half
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
    return outside + np.minimum(excess.max(axis=-1), 0.0)


@dataclass
class Environment:
    """Everything but the robot. Points are world positions; `voxel_radius` is the radius of the
    sphere that contains one voxel (its half diagonal)."""

    boxes: tuple[Box, ...] = ()          # obstacles beyond the work cell's table (always there)
    voxels: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    voxel_size: float = 0.01
    object_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    object_name: str | None = None
    info: dict = field(default_factory=dict)

    @property
    def voxel_radius(self) -> float:
        return math.sqrt(3.0) / 2.0 * self.voxel_size

    @cached_property
    def voxel_tree(self) -> cKDTree | None:
        return cKDTree(self.voxels) if len(self.voxels) else None

    @cached_property
    def object_tree(self) -> cKDTree | None:
        return cKDTree(self.object_points) if len(self.object_points) else None

    def octree(self):
        """The voxels as a coal OcTree (for exact coal / pinocchio collision queries), or None."""
        import coal

        return coal.makeOctree(self.voxels, self.voxel_size) if len(self.voxels) else None


@dataclass(frozen=True)
class CheckResult:
    """Per configuration: the worst clearance margin (m; >= 0 is valid) and what it is to."""

    margin: np.ndarray                 # (N,) smallest (distance - required clearance); +inf: nothing near
    worst: list[str] | None = None     # (N,) "right_index_link vs table", with explain=True

    @property
    def valid(self) -> np.ndarray:
        return self.margin >= 0.0


# --- sphere groups ------------------------------------------------------------------------------

GROUP_SIZE = 8          # spheres per group (padded): the unit of the vectorised distance tests
GROUP_RADIUS = 0.06     # m, a group's bounding sphere is at most this big when it can be split
_PAD = -1e6             # radius of a padding slot: its distance to anything is huge


def group_spheres(centres: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
    """Split spheres into compact groups (indices) of at most GROUP_SIZE: halve along the
    widest axis until each group is small."""
    def bounding(idx):
        c = centres[idx]
        mid = (c.min(axis=0) + c.max(axis=0)) / 2
        return float(np.max(np.linalg.norm(c - mid, axis=1) + radii[idx]))

    out, todo = [], [np.arange(len(radii))]
    while todo:
        idx = todo.pop()
        if len(idx) <= GROUP_SIZE and (len(idx) == 1 or bounding(idx) <= GROUP_RADIUS):
            out.append(idx)
            continue
        c = centres[idx]
        axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
        order = idx[np.argsort(c[:, axis], kind="stable")]
        half = len(order) // 2
        todo += [order[half:], order[:half]]
    return sorted(out, key=lambda g: int(g[0]))


@dataclass
class _Groups:
    """Padded sphere groups: centres (n, G, 3) in their body frame, radii (n, G) (padding:
    _PAD), bounding spheres, the owning body and each slot's label."""

    centres: np.ndarray
    radii: np.ndarray
    mids: np.ndarray
    rhos: np.ndarray
    body: np.ndarray
    labels: list[list[str]]

    @classmethod
    def build(cls, centres, radii, labels, body_of_sphere) -> "_Groups":
        gc, gr, gm, grho, gb, gl = [], [], [], [], [], []
        for body in np.unique(body_of_sphere):
            members = np.flatnonzero(body_of_sphere == body)
            for idx in group_spheres(centres[members], radii[members]):
                idx = members[idx]
                c, r = centres[idx], radii[idx]
                mid = (c.min(axis=0) + c.max(axis=0)) / 2
                pad = GROUP_SIZE - len(idx)
                gc.append(np.vstack([c, np.repeat(mid[None], pad, axis=0)]))
                gr.append(np.concatenate([r, np.full(pad, _PAD)]))
                gm.append(mid)
                grho.append(float(np.max(np.linalg.norm(c - mid, axis=1) + r)))
                gb.append(int(body))
                gl.append([labels[i] for i in idx] + [""] * pad)
        return cls(np.array(gc), np.array(gr), np.array(gm), np.array(grho), np.array(gb), gl)

    def bounds(self, bodies: int) -> tuple[np.ndarray, np.ndarray]:
        """Bounding sphere (centre in the body frame, radius; -inf when empty) of each body."""
        mids, rhos = np.zeros((bodies, 3)), np.full(bodies, -np.inf)
        for b in range(bodies):
            own = np.flatnonzero(self.body == b)
            if not len(own):
                continue
            lo = (self.mids[own] - self.rhos[own, None]).min(axis=0)
            hi = (self.mids[own] + self.rhos[own, None]).max(axis=0)
            mids[b] = (lo + hi) / 2
            rhos[b] = float(np.max(np.linalg.norm(self.mids[own] - mids[b], axis=1) + self.rhos[own]))
        return mids, rhos


def _boxes_soa(boxes: list[Box]):
    return (np.array([b.centre for b in boxes]).reshape(-1, 3), np.array([b.rotation for b in boxes]).reshape(-1, 3, 3),
            np.array([b.half for b in boxes]).reshape(-1, 3))


def _box_gap_soa(x, y, z, centres, rotations, halves):
    """Signed distances of points (coordinates x, y, z of any one shape S) to boxes given
    per point (arrays of shape S + (3,), S + (3, 3), S + (3,)), or to boxes along a last
    axis when x, y, z have it."""
    dx, dy, dz = x - centres[..., 0], y - centres[..., 1], z - centres[..., 2]
    ex = np.abs(dx * rotations[..., 0, 0] + dy * rotations[..., 1, 0] + dz * rotations[..., 2, 0]) - halves[..., 0]
    ey = np.abs(dx * rotations[..., 0, 1] + dy * rotations[..., 1, 1] + dz * rotations[..., 2, 1]) - halves[..., 1]
    ez = np.abs(dx * rotations[..., 0, 2] + dy * rotations[..., 1, 2] + dz * rotations[..., 2, 2]) - halves[..., 2]
    px, py, pz = np.maximum(ex, 0.0), np.maximum(ey, 0.0), np.maximum(ez, 0.0)
    return np.sqrt(px * px + py * py + pz * pz) + np.minimum(np.maximum(np.maximum(ex, ey), ez), 0.0)


class StaticField:
    """A grid of the smallest clearance margin to the fixed boxes (torso, head, arm bases, the
    table): M(x) = min over boxes of (distance to the box - its required clearance). M is
    1-Lipschitz, so for a sphere (x, R) and the grid point g nearest x, M(x) - R >= M(g) - R -
    |x - g|: a sphere whose bound is positive is clear without looking at the boxes; the
    others are measured exactly. Built once per process and clearance setting (~1 s)."""

    CELL = 0.02
    LOWER = np.array([-0.9, -1.15, 0.1])
    UPPER = np.array([1.15, 1.15, 2.05])

    def __init__(self, boxes: list[tuple[Box, float]]):
        self.boxes = [b for b, _ in boxes]
        self.clearance = np.array([c for _, c in boxes])
        self.centres, self.rotations, self.halves = _boxes_soa(self.boxes)
        axes = [np.arange(lo, hi + 1e-9, self.CELL) for lo, hi in zip(self.LOWER, self.UPPER)]
        self.shape = tuple(len(a) for a in axes)
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        field_ = np.full(self.shape, np.inf)
        for k, (box, c) in enumerate(boxes):
            gap = _box_gap_soa(gx, gy, gz, self.centres[k], self.rotations[k], self.halves[k]) - c
            np.minimum(field_, gap, out=field_)
        self.field = field_.astype(np.float32)
        self._limit = np.array(self.shape) - 1

    def bound(self, x, y, z) -> np.ndarray:
        """A lower bound of M at points given coordinate by coordinate (any equal shapes)."""
        cell, lo = self.CELL, self.LOWER
        ix = np.clip(np.rint((x - lo[0]) / cell), 0, self._limit[0])
        iy = np.clip(np.rint((y - lo[1]) / cell), 0, self._limit[1])
        iz = np.clip(np.rint((z - lo[2]) / cell), 0, self._limit[2])
        value = self.field[ix.astype(np.intp), iy.astype(np.intp), iz.astype(np.intp)]
        dx, dy, dz = x - (lo[0] + ix * cell), y - (lo[1] + iy * cell), z - (lo[2] + iz * cell)
        return value - np.sqrt(dx * dx + dy * dy + dz * dz)

    def exact(self, x, y, z, exclude: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """M at points (K,) coordinate by coordinate, and the box that sets it (K,),
        optionally without the boxes named `exclude`."""
        gap = _box_gap_soa(x[:, None], y[:, None], z[:, None], self.centres, self.rotations, self.halves)
        gap = gap - self.clearance
        if exclude is not None:
            gap[:, [b.name == exclude for b in self.boxes]] = np.inf
        which = np.argmin(gap, axis=1)
        return gap[np.arange(len(x)), which], which


_FIELDS: dict[tuple, StaticField] = {}
_ROBOT_PARTS: dict[tuple, dict] = {}     # the robot's share of a checker, per configuration of what stands still


def static_field(robot: PlannerRobot, config: PlannerConfig) -> StaticField:
    """The fixed boxes' field for this robot and these clearances (cached per process)."""
    key = (id(robot), config.body_clearance, config.table_clearance)
    if key not in _FIELDS:
        _FIELDS[key] = StaticField([(b, config.body_clearance) for b in robot.boxes]
                                   + [(table_box(), config.table_clearance)])
    return _FIELDS[key]


class _Family:
    """Pairs of one kind on two levels: body pairs, culled first by the bodies' bounding
    spheres, and under each the pairs of their sphere groups (CSR)."""

    def __init__(self, body_pairs: list[tuple[int, int]], group_pairs: list[list[tuple[int, int]]]):
        self.body_a = np.array([p[0] for p in body_pairs], dtype=int)
        self.body_b = np.array([p[1] for p in body_pairs], dtype=int)
        self.count = np.array([len(g) for g in group_pairs], dtype=int)
        self.start = np.concatenate([[0], np.cumsum(self.count)[:-1]]).astype(int)
        flat = [p for g in group_pairs for p in g]
        self.group_a = np.array([p[0] for p in flat], dtype=int)
        self.group_b = np.array([p[1] for p in flat], dtype=int)

    def __len__(self) -> int:
        return len(self.body_a)

    def expand(self, states: np.ndarray, body_pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(state, body pair) entries → (state, group pair) entries."""
        counts = self.count[body_pairs]
        total = int(counts.sum())
        within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        return np.repeat(states, counts), np.repeat(self.start[body_pairs], counts) + within


@dataclass
class _World:
    """One batch placed in world, coordinate-major: padded sphere slots (N, 3, ng, G), group
    centres (N, 3, ng), body centres (N, 3, B), and the real spheres alone (N, 3, M)."""

    spheres: np.ndarray
    groups: np.ndarray
    bodies: np.ndarray
    real: np.ndarray


class CollisionChecker:
    """Validity of configurations of the arm(s) in `sides`, the rest of the robot at `q_full`.

    A configuration is the concatenation of the moving arms' six joints in `d.SIDES` order
    (left first). Checks are pure (safe to share between threads)."""

    def __init__(self, robot: PlannerRobot, env: Environment, sides, q_full, config: PlannerConfig,
                 other_arm: bool = True):
        """other_arm: whether the arm that does not move is an obstacle where it stands (off
        for the one-arm IK of a two-arm goal, which checks both arms together afterwards)."""
        self.robot, self.env, self.config = robot, env, config
        self.sides = tuple(s for s in d.SIDES if s in set(sides))
        if not self.sides:
            raise ValueError("at least one arm must move")
        self.q_full = np.asarray(q_full, dtype=np.float64).copy()
        key = self._robot_key(other_arm)
        part = _ROBOT_PARTS.get(key)
        if part is None:
            self._build_robot_part(other_arm)
            part = {k: v for k, v in self.__dict__.items() if k not in ("robot", "env", "config", "q_full")}
            if len(_ROBOT_PARTS) > 64:
                _ROBOT_PARTS.clear()
            _ROBOT_PARTS[key] = part
        else:
            self.__dict__.update(part)
        # The environment's own boxes (the fixed ones are in the field).
        self.boxes = list(env.boxes)
        self._box_soa = _boxes_soa(self.boxes)
        body_pairs, group_pairs = [], []
        for a in range(self.body_count):
            for o in range(len(self.boxes)):
                body_pairs.append((a, o))
                group_pairs.append([(i, o) for i in np.flatnonzero(self.moving.body == a)])
        self._box = _Family(body_pairs, group_pairs)

    def _robot_key(self, other_arm: bool) -> tuple:
        """What the robot part depends on: the moving arms, their hands, the arm that stands
        still (where, with which hand), the clearances and margins."""
        c = self.config
        moving_hands = tuple(np.round(np.concatenate([self.q_full[d.hand_slice(s)] for s in self.sides]), 4))
        still = tuple(np.round(np.concatenate([[0.0]] + [np.r_[self.q_full[d.arm_slice(s)], self.q_full[d.hand_slice(s)]]
                                                         for s in d.SIDES if s not in self.sides]), 4)) if other_arm else ()
        return (id(self.robot), self.sides, other_arm, moving_hands, still, c.self_clearance, c.body_clearance,
                c.table_clearance, c.joint_limit_margin)

    def _build_robot_part(self, other_arm: bool) -> None:
        robot, config = self.robot, self.config
        self.dof = 6 * len(self.sides)
        self.arm_index = np.concatenate([np.r_[d.arm_slice(s)] for s in self.sides])
        self.lower = d.POSITION_LOWER[self.arm_index] + config.joint_limit_margin
        self.upper = d.POSITION_UPPER[self.arm_index] - config.joint_limit_margin
        # Moving spheres, side after side; body = side index * 6 + link.
        spheres = [robot.arm_spheres(s, self.q_full[d.hand_slice(s)]) for s in self.sides]
        self.max_radius = float(max(sp.radii.max() for sp in spheres))
        self.moving = _Groups.build(np.concatenate([sp.centres for sp in spheres]),
                                    np.concatenate([sp.radii for sp in spheres]),
                                    [label for sp in spheres for label in sp.labels],
                                    np.concatenate([sp.link + LINKS * i for i, sp in enumerate(spheres)]))
        self.body_count = LINKS * len(self.sides)
        self._body_mid, self._body_rho = self.moving.bounds(self.body_count)
        self._build_transform()
        # Static spheres: the arm that does not move, where it stands (world frame).
        static_sides = [s for s in d.SIDES if s not in self.sides] if other_arm else []
        self.static = None
        if static_sides:
            parts = [robot.world_spheres(s, self.q_full) for s in static_sides]
            links = [robot.arm_spheres(s, self.q_full[d.hand_slice(s)]).link for s in static_sides]
            self.static = _Groups.build(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                                        [label for p in parts for label in p[2]],
                                        np.concatenate([k + LINKS * i for i, k in enumerate(links)]))
            mids, self._static_rho = self.static.bounds(LINKS * len(static_sides))
            self._static_bodies = mids.T[None]                                    # (1, 3, B')
            self._static_groups = self.static.mids.T[None]                        # (1, 3, ng')
            self._static_spheres = self.static.centres.transpose(0, 2, 1)         # (ng', 3, G)
        self.field = static_field(robot, config)
        self._check_link_1()
        self._build_pairs()

    # --- set-up -------------------------------------------------------------------------------

    def _build_transform(self) -> None:
        """One matrix product places every point of the model: the link poses side by side
        (N·3, 4B) times a block-diagonal matrix of the local points in homogeneous
        coordinates (4B, P): sphere slots (group by group), group centres, body centres."""
        g, nb = self.moving, self.body_count
        self._ng = len(g.rhos)
        columns = [(p, g.body[i]) for i in range(self._ng) for p in g.centres[i]]
        columns += list(zip(g.mids, g.body)) + list(zip(self._body_mid, range(nb)))
        group_of, slot_of = np.nonzero(g.radii > 0)
        columns += [(g.centres[i, k], g.body[i]) for i, k in zip(group_of, slot_of)]
        self._real_group, self._real_slot = group_of, slot_of
        self._real_radii = g.radii[group_of, slot_of]
        block = np.zeros((4 * nb, len(columns)))
        for col, (point, body) in enumerate(columns):
            block[4 * body:4 * body + 3, col] = point
            block[4 * body + 3, col] = 1.0
        self._block = block
        self._slots = self._ng * GROUP_SIZE
        self._radii = g.radii                                                     # (ng, G)
        self._real = g.radii > 0

    def _check_link_1(self) -> None:
        """Link 1 turns about its own axis, on which all its spheres lie: it never moves
        relative to the fixed boxes, so it is checked against them here, once (its own arm
        base, which it turns inside, excepted), and left out of the field test."""
        g = self.moving
        self._field_real = g.body[self._real_group] % LINKS != 0
        for i, side in enumerate(self.sides):
            Q = np.zeros((2, self.dof))
            Q[1, 6 * i] = 1.0
            w = self.world(Q)
            link_1 = g.body == LINKS * i
            a, b = w.spheres[0][:, link_1], w.spheres[1][:, link_1]          # (3, n, G)
            if not np.allclose(a, b, atol=1e-9):
                raise RuntimeError(f"{side}_link_1's spheres are off its axis: the field test assumes they are not")
            real = self._real[link_1]
            margin, which = self.field.exact(a[0][real], a[1][real], a[2][real], exclude=f"{side}_arm_base")
            margin = margin - self._radii[link_1][real]
            if np.any(margin < 0):
                raise RuntimeError(f"{side}_link_1 is closer to {self.field.boxes[which[np.argmin(margin)]].name} "
                                   "than its clearance")

    def _body(self, body: int) -> tuple[str, int]:
        side, link = divmod(int(body), LINKS)
        return self.sides[side], link

    def _build_pairs(self) -> None:
        g = self.moving

        def groups_of(groups, body):
            return np.flatnonzero(groups.body == body)

        # Self: a link and its parent share a joint housing; every other pair is checked.
        body_pairs, group_pairs = [], []
        for a in range(self.body_count):
            for b in range(a + 1, self.body_count):
                (sa, ka), (sb, kb) = self._body(a), self._body(b)
                if sa == sb and kb - ka < 2:
                    continue
                body_pairs.append((a, b))
                group_pairs.append([(i, j) for i in groups_of(g, a) for j in groups_of(g, b)])
        self._self = _Family(body_pairs, group_pairs)
        # The arm that stands still: every pair.
        self._static = None
        if self.static is not None:
            body_pairs, group_pairs = [], []
            for a in range(self.body_count):
                for b in range(len(self._static_rho)):
                    if np.isfinite(self._static_rho[b]):
                        body_pairs.append((a, b))
                        group_pairs.append([(i, j) for i in groups_of(g, a) for j in groups_of(self.static, b)])
            self._static = _Family(body_pairs, group_pairs)

    @property
    def allowed_pairs(self) -> list[tuple[str, str]]:
        """The link pairs never checked (everything else is)."""
        out = []
        for side in self.sides:
            names = [f"{side}_link_{k}" for k in range(1, LINKS + 1)]
            out += list(zip(names, names[1:]))
            out.append((f"{side}_link_1", f"{side}_arm_base"))
        return out

    # --- checks ---------------------------------------------------------------------------------

    def within_limits(self, Q) -> np.ndarray:
        Q = np.atleast_2d(Q)
        return np.all((Q >= self.lower) & (Q <= self.upper), axis=1)

    def world(self, Q) -> _World:
        """The model placed at a batch of configurations (N, dof)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        n = len(Q)
        poses = np.concatenate([self.robot.link_poses(s, Q[:, 6 * i:6 * i + 6])
                                for i, s in enumerate(self.sides)], axis=1)       # (N, B, 3, 4)
        rows = poses.transpose(0, 2, 1, 3).reshape(n * 3, 4 * self.body_count)
        points = (rows @ self._block).reshape(n, 3, -1)                           # (N, 3, P)
        ng, slots, nb = self._ng, self._slots, self.body_count
        return _World(points[:, :, :slots].reshape(n, 3, ng, GROUP_SIZE), points[:, :, slots:slots + ng],
                      points[:, :, slots + ng:slots + ng + nb], points[:, :, slots + ng + nb:])

    def spheres_world(self, q) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(centres (M, 3), radii, labels) of the moving spheres at one configuration."""
        w = self.world(np.asarray(q, dtype=np.float64)[None])
        real = self._real
        centres = w.spheres[0].transpose(1, 2, 0)[real]
        labels = [label for row, keep in zip(self.moving.labels, real) for label, k in zip(row, keep) if k]
        return centres, self._radii[real], labels

    def check(self, Q, explain: bool = False) -> CheckResult:
        """Clearance margins of a batch of configurations (N, dof). Joint limits are not part
        of it (see `within_limits`)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        w = self.world(Q)
        margin = np.full(len(Q), np.inf)
        found = []
        for part in (self._field_part, self._boxes_part, self._self_part, self._static_part, self._points_part):
            result = part(w)
            if result is None:
                continue
            states, values, describe = result
            np.minimum.at(margin, states, values)
            if explain:
                found.append(result)
        worst = None
        if explain:
            worst = [""] * len(Q)
            best = np.full(len(Q), np.inf)
            for states, values, describe in found:
                for k in np.argsort(values):
                    if values[k] < best[states[k]]:
                        best[states[k]] = values[k]
                        worst[states[k]] = describe(k)
        return CheckResult(margin, worst)

    def _field_part(self, w: _World):
        r = w.real
        bound = self.field.bound(r[:, 0], r[:, 1], r[:, 2]) - self._real_radii        # (N, M)
        states, spheres = np.nonzero((bound < 0.0) & self._field_real)
        if not len(states):
            return None
        margin, which = self.field.exact(r[states, 0, spheres], r[states, 1, spheres], r[states, 2, spheres])
        values = margin - self._real_radii[spheres]
        labels, groups, slots = self.moving.labels, self._real_group, self._real_slot
        return states, values, lambda k: (f"{labels[groups[spheres[k]]][slots[spheres[k]]]} vs "
                                          f"{self.field.boxes[which[k]].name}")

    def _boxes_part(self, w: _World):
        fam = self._box
        if not len(fam):
            return None
        centres, rotations, halves = self._box_soa
        clearance = self.config.obstacle_clearance
        o = fam.body_b
        b = w.bodies[:, :, fam.body_a]                                               # (N, 3, P0)
        gap = _box_gap_soa(b[:, 0], b[:, 1], b[:, 2], centres[o], rotations[o], halves[o]) - self._body_rho[fam.body_a]
        states, pairs = np.nonzero(gap < clearance)
        if not len(states):
            return None
        states, gp = fam.expand(states, pairs)
        ga, ob = fam.group_a[gp], fam.group_b[gp]
        m = w.groups[states, :, ga]                                                   # (K, 3)
        gap = _box_gap_soa(m[:, 0], m[:, 1], m[:, 2], centres[ob], rotations[ob], halves[ob]) - self.moving.rhos[ga]
        keep = gap < clearance
        states, ga, ob = states[keep], ga[keep], ob[keep]
        if not len(states):
            return None
        s = w.spheres[states, :, ga]                                                  # (K, 3, G)
        dist = (_box_gap_soa(s[:, 0], s[:, 1], s[:, 2], centres[ob][:, None], rotations[ob][:, None],
                             halves[ob][:, None]) - self._radii[ga] - clearance)
        slot = np.argmin(dist, axis=1)
        values = dist[np.arange(len(states)), slot]
        labels = self.moving.labels
        return states, values, lambda k: f"{labels[ga[k]][slot[k]]} vs {self.boxes[ob[k]].name}"

    def _pairs_part(self, fam: _Family, w: _World, other: _Groups, other_rho, other_bodies, other_groups,
                    other_spheres):
        clearance = self.config.self_clearance
        a = w.bodies[:, :, fam.body_a]                                                # (N, 3, P0)
        b = other_bodies(w, fam.body_b)
        dx, dy, dz = a[:, 0] - b[:, 0], a[:, 1] - b[:, 1], a[:, 2] - b[:, 2]
        gap = np.sqrt(dx * dx + dy * dy + dz * dz) - self._body_rho[fam.body_a] - other_rho[fam.body_b]
        states, pairs = np.nonzero(gap < clearance)
        if not len(states):
            return None
        states, gp = fam.expand(states, pairs)
        ga, gb = fam.group_a[gp], fam.group_b[gp]
        ma, mb = w.groups[states, :, ga], other_groups(w, states, gb)                # (K, 3)
        diff = ma - mb
        gap = np.sqrt(diff[:, 0] ** 2 + diff[:, 1] ** 2 + diff[:, 2] ** 2) - self.moving.rhos[ga] - other.rhos[gb]
        keep = gap < clearance
        states, ga, gb = states[keep], ga[keep], gb[keep]
        if not len(states):
            return None
        sa, sb = w.spheres[states, :, ga], other_spheres(w, states, gb)              # (K, 3, G)
        dx = sa[:, 0, :, None] - sb[:, 0, None, :]
        dy = sa[:, 1, :, None] - sb[:, 1, None, :]
        dz = sa[:, 2, :, None] - sb[:, 2, None, :]
        dist = (np.sqrt(dx * dx + dy * dy + dz * dz) - self._radii[ga][:, :, None]
                - other.radii[gb][:, None, :] - clearance)
        flat = dist.reshape(len(states), -1)
        slot = np.argmin(flat, axis=1)
        values = flat[np.arange(len(states)), slot]
        ia, ib = np.divmod(slot, GROUP_SIZE)
        labels = self.moving.labels
        return states, values, lambda k: f"{labels[ga[k]][ia[k]]} vs {other.labels[gb[k]][ib[k]]}"

    def _self_part(self, w: _World):
        if not len(self._self):
            return None
        return self._pairs_part(self._self, w, self.moving, self._body_rho,
                                lambda w, b: w.bodies[:, :, b], lambda w, states, gb: w.groups[states, :, gb],
                                lambda w, states, gb: w.spheres[states, :, gb])

    def _static_part(self, w: _World):
        if self._static is None:
            return None
        return self._pairs_part(self._static, w, self.static, self._static_rho,
                                lambda w, b: self._static_bodies[:, :, b],
                                lambda w, states, gb: self._static_groups[0, :, gb],
                                lambda w, states, gb: self._static_spheres[gb])

    def _points_part(self, w: _World):
        parts = []
        for tree, radius, clearance, what in (
                (self.env.voxel_tree, self.env.voxel_radius, self.config.obstacle_clearance, "camera obstacle"),
                (self.env.object_tree, 0.0, self.config.object_clearance, self.env.object_name or "object")):
            if tree is None:
                continue
            bound = self.max_radius + radius + clearance
            lo, hi = tree.mins - bound, tree.maxes + bound
            b, rho = w.bodies, self._body_rho
            near = ((b[:, 0] + rho >= lo[0]) & (b[:, 0] - rho <= hi[0]) & (b[:, 1] + rho >= lo[1])
                    & (b[:, 1] - rho <= hi[1]) & (b[:, 2] + rho >= lo[2]) & (b[:, 2] - rho <= hi[2]))
            if not near.any():
                continue
            r = w.real
            inside = ((r[:, 0] >= lo[0]) & (r[:, 0] <= hi[0]) & (r[:, 1] >= lo[1]) & (r[:, 1] <= hi[1])
                      & (r[:, 2] >= lo[2]) & (r[:, 2] <= hi[2]))
            states, spheres = np.nonzero(inside)
            if not len(states):
                continue
            points = np.stack([r[states, 0, spheres], r[states, 1, spheres], r[states, 2, spheres]], -1)
            dist, index = tree.query(points, distance_upper_bound=bound)
            hit = np.isfinite(dist)
            if not np.any(hit):
                continue
            states, spheres, dist, index = states[hit], spheres[hit], dist[hit], index[hit]
            groups, slots = self._real_group[spheres], self._real_slot[spheres]
            values = dist - self._radii[groups, slots] - radius - clearance

            def describe(k, groups=groups, slots=slots, index=index, what=what, data=tree.data):
                p = data[index[k]]
                return (f"{self.moving.labels[groups[k]][slots[k]]} vs {what} at "
                        f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})")
            parts.append((states, values, describe))
        if not parts:
            return None
        if len(parts) == 1:
            return parts[0]
        offset = len(parts[0][0])
        return (np.concatenate([parts[0][0], parts[1][0]]), np.concatenate([parts[0][1], parts[1][1]]),
                lambda k: parts[0][2](k) if k < offset else parts[1][2](k - offset))

    # --- motions ------------------------------------------------------------------------------

    def steps_between(self, qa, qb) -> int:
        """How many equal steps keep every robot point's motion under `resolution`."""
        delta = np.abs(np.asarray(qb, dtype=np.float64) - np.asarray(qa, dtype=np.float64))
        travel = max(float(delta[6 * i:6 * i + 6] @ self.robot.levers[s]) for i, s in enumerate(self.sides))
        return max(1, math.ceil(travel / self.config.resolution))

    def motion_states(self, qa, qb, include_start: bool = False) -> np.ndarray:
        n = self.steps_between(qa, qb)
        t = np.arange(0 if include_start else 1, n + 1) / n
        qa, qb = np.asarray(qa, dtype=np.float64), np.asarray(qb, dtype=np.float64)
        return qa + t[:, None] * (qb - qa)

    def states_valid(self, Q, chunk: int = 128) -> bool:
        """All of a batch within the limits and collision-free (stops at the first bad chunk,
        checking the far end first: a blocked motion is usually blocked near its goal)."""
        Q = np.atleast_2d(Q)
        if not np.all(self.within_limits(Q)):
            return False
        starts = list(range(0, len(Q), chunk))
        for start in starts[::-1]:
            if not np.all(self.check(Q[start:start + chunk]).valid):
                return False
        return True

    def motion_valid(self, qa, qb, include_start: bool = False) -> bool:
        """The straight joint-space motion qa → qb, sampled at `resolution`, keeps every
        clearance (qa itself is assumed checked unless include_start). The end state is
        checked alone first: a sampling planner's rejected extensions mostly fail there."""
        Q = self.motion_states(qa, qb, include_start)
        if len(Q) > 8 and not self.states_valid(Q[-1:]):
            return False
        return self.states_valid(Q)

    def explain(self, q) -> str:
        """Why one configuration is invalid (or "" when it is valid)."""
        q = np.asarray(q, dtype=np.float64)
        problems = []
        if not self.within_limits(q)[0]:
            names = [n for s in self.sides for n in d.arm_joint_names(s)]
            bad = [f"{names[i]} = {q[i]:.3f} outside [{self.lower[i]:.3f}, {self.upper[i]:.3f}]"
                   for i in range(self.dof) if not self.lower[i] <= q[i] <= self.upper[i]]
            problems.append("joint limits: " + "; ".join(bad))
        result = self.check(q[None], explain=True)
        if not result.valid[0]:
            problems.append(f"in collision: {result.worst[0]} ({-result.margin[0] * 1000:.0f} mm inside the "
                            f"required clearance)")
        return "; ".join(problems)
