"""The robot as the planner sees it: batched arm forward kinematics and a sphere model.

Everything comes from the project's URDF through pinocchio (one source of truth): the joint
placements of each RM65-B arm for a batched forward kinematics in numpy (many configurations
per call: an edge of a motion is checked in one call), and the URDF's collision primitives
covered by spheres, in the spirit of cuRobo (the paper's planner): every cylinder by a row of
spheres along its axis, every box by a grid, every sphere by itself, each sphere large enough
that the union of the spheres contains the primitive (it sticks out by at most `cover_tolerance`
beyond a cylinder's side, a little more on a box's faces). Collision-free spheres therefore
mean a collision-free robot.

While an arm moves, its hand's fingers keep their angles: the hand's spheres are computed once
per hand configuration in the flange frame and ride on link 6. The torso, head and arm bases
never move and are boxes (the arm bases' cylinders as their bounding boxes).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import coal
import numpy as np
import pinocchio as pin

from shared.robot import description as d
from shared.robot.urdf import URDF_PATH

LINKS = 6                  # bodies per arm: link_1 … link_6 (the hand rides on link 6)


@dataclass(frozen=True)
class Box:
    """An oriented box: centre and axes in world (rotation columns), half extents."""

    name: str
    centre: np.ndarray       # (3,)
    rotation: np.ndarray     # (3, 3)
    half: np.ndarray         # (3,)

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.half))


@dataclass(frozen=True)
class ArmSpheres:
    """The spheres of one arm, in the frames of its six links (hand spheres in link 6's)."""

    side: str
    centres: np.ndarray      # (M, 3) in their link's frame
    radii: np.ndarray        # (M,)
    link: np.ndarray         # (M,) 0…5 for link_1 … link_6
    labels: tuple[str, ...]  # (M,) the URDF link each sphere covers

    def link_slices(self) -> list[slice]:
        """Spheres are stored link by link: the slice of each link."""
        bounds = np.searchsorted(self.link, np.arange(LINKS + 1))
        return [slice(int(bounds[k]), int(bounds[k + 1])) for k in range(LINKS)]

    @cached_property
    def bounding(self) -> tuple[np.ndarray, np.ndarray]:
        """Per link: (centre (6, 3) in the link frame, radius (6,)) enclosing its spheres."""
        centres, radii = np.zeros((LINKS, 3)), np.zeros(LINKS)
        for k, sl in enumerate(self.link_slices()):
            c, r = self.centres[sl], self.radii[sl]
            if len(c) == 0:
                continue
            mid = (c.min(axis=0) + c.max(axis=0)) / 2
            centres[k] = mid
            radii[k] = float(np.max(np.linalg.norm(c - mid, axis=1) + r))
        return centres, radii


def cover_cylinder(radius: float, half_length: float, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Spheres along z that contain a cylinder (axis z, centred at the origin). n spheres at the
    middles of n equal sections of half length h/n need R = sqrt(r² + (h/n)²); n is the
    smallest with R <= r + tolerance."""
    reach = math.sqrt((radius + tolerance) ** 2 - radius**2)
    n = max(1, math.ceil(half_length / reach - 1e-9))
    z = -half_length + (np.arange(n) + 0.5) * (2 * half_length / n)
    centres = np.column_stack([np.zeros(n), np.zeros(n), z])
    return centres, np.full(n, math.hypot(radius, half_length / n))


def cover_box(half: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Spheres on a grid of cells that contain a box (centred, axis-aligned): one sphere per
    cell, at its centre, with the cell's half diagonal as radius. The thinnest axis gets one
    cell; the others are cut until the radius is within `tolerance` of the half thickness."""
    half = np.asarray(half, dtype=np.float64)
    thin = int(np.argmin(half))
    budget = (half[thin] + tolerance) ** 2 - half[thin] ** 2
    counts = np.ones(3, dtype=int)
    others = [i for i in range(3) if i != thin]
    while sum((half[i] / counts[i]) ** 2 for i in others) > budget:
        widest = max(others, key=lambda i: half[i] / counts[i])
        counts[widest] += 1
    cell = half / counts
    axes = [-half[i] + (np.arange(counts[i]) + 0.5) * 2 * cell[i] for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid, np.full(len(grid), float(np.linalg.norm(cell)))


def cover_geometry(geometry, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (centres in the geometry's own frame, radii) containing a coal primitive."""
    if isinstance(geometry, coal.Cylinder):
        return cover_cylinder(geometry.radius, geometry.halfLength, tolerance)
    if isinstance(geometry, coal.Box):
        return cover_box(np.asarray(geometry.halfSide), 1.5 * tolerance)
    if isinstance(geometry, coal.Sphere):
        return np.zeros((1, 3)), np.array([geometry.radius])
    raise TypeError(f"no sphere cover for {type(geometry).__name__}")


class PlannerRobot:
    """Pinocchio model + collision primitives of the platform, prepared for batched checks.

    Thread-safe: the pinocchio Data used to place the hands is guarded by a lock; the batched
    FK is pure numpy on constant arrays."""

    def __init__(self, cover_tolerance: float = 0.004, urdf_path=URDF_PATH):
        self.cover_tolerance = cover_tolerance
        self.model, self.collision_model, _ = pin.buildModelsFromUrdf(
            str(urdf_path), [str(urdf_path.parent)], mimic=True)
        self.data = self.model.createData()
        self._lock = threading.Lock()
        self._hand_cache: dict[tuple, ArmSpheres] = {}
        self._q_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q
                                  for n in d.CANONICAL_JOINT_NAMES])
        self.joint_ids = {side: [self.model.getJointId(n) for n in d.arm_joint_names(side)]
                          for side in d.SIDES}
        for side, ids in self.joint_ids.items():
            for jid in ids:
                if self.model.joints[jid].shortname() != "JointModelRZ":
                    raise RuntimeError(f"{self.model.names[jid]} is not a revolute joint about z")
            if ids[0] >= self.model.njoints or self.model.parents[ids[0]] != 0:
                raise RuntimeError(f"{side}_joint_1 must hang from the fixed base")
            for parent, child in zip(ids, ids[1:]):
                if self.model.parents[child] != parent:
                    raise RuntimeError(f"{self.model.names[child]} does not follow {self.model.names[parent]}")
        # Constant joint placements (parent joint frame → joint frame at q = 0), per side.
        self.placements = {side: np.stack([self.model.jointPlacements[j].homogeneous for j in ids])
                           for side, ids in self.joint_ids.items()}
        self.boxes = self._static_boxes()
        self.levers = {side: self._levers(side) for side in d.SIDES}

    # --- configurations ----------------------------------------------------------------

    def to_pinocchio(self, q) -> np.ndarray:
        q_pin = np.zeros(self.model.nq)
        q_pin[self._q_index] = q
        return q_pin

    # --- batched forward kinematics ------------------------------------------------------

    def link_poses(self, side: str, q_arm) -> np.ndarray:
        """World poses of link_1 … link_6 for a batch of arm configurations, as the top three
        rows of the homogeneous transforms: (N, 6) → (N, 6, 3, 4)."""
        q_arm = np.asarray(q_arm, dtype=np.float64)
        n = q_arm.shape[0]
        c, s = np.cos(q_arm), np.sin(q_arm)
        placements = self.placements[side]
        out = np.empty((n, LINKS, 3, 4))
        T = np.repeat(placements[0][None, :3], n, axis=0)
        for k in range(LINKS):
            if k:
                T = (T.reshape(n * 3, 4) @ placements[k]).reshape(n, 3, 4)
            # T @ Rz(q): only the first two columns change.
            col0, col1 = T[:, :, 0].copy(), T[:, :, 1]
            ck, sk = c[:, k, None], s[:, k, None]
            T[:, :, 0] = col0 * ck + col1 * sk
            T[:, :, 1] = col1 * ck - col0 * sk
            out[:, k] = T
        return out

    # --- spheres -------------------------------------------------------------------------

    def arm_spheres(self, side: str, hand) -> ArmSpheres:
        """The sphere model of one arm with its hand at actuator angles `hand` (6, rad)."""
        hand = np.asarray(hand, dtype=np.float64)
        key = (side, *np.round(hand, 4))
        with self._lock:
            if key not in self._hand_cache:
                self._hand_cache[key] = self._build_arm_spheres(side, hand)
            return self._hand_cache[key]

    def _build_arm_spheres(self, side: str, hand: np.ndarray) -> ArmSpheres:
        q = d.initial_configuration()
        q[d.hand_slice(side)] = hand
        q_pin = self.to_pinocchio(q)
        pin.forwardKinematics(self.model, self.data, q_pin)
        ids = self.joint_ids[side]
        link6 = self.data.oMi[ids[-1]]
        chunks: list[tuple[int, np.ndarray, np.ndarray, str]] = []
        for obj in self.collision_model.geometryObjects:
            joint = obj.parentJoint
            if joint in ids:
                link = ids.index(joint)
                placement = obj.placement
            elif joint != 0 and self._moves_with(joint, ids[-1]):
                link = LINKS - 1
                placement = link6.actInv(self.data.oMi[joint] * obj.placement)   # flange frame
            else:
                continue
            centres, radii = cover_geometry(obj.geometry, self.cover_tolerance)
            centres = centres @ placement.rotation.T + placement.translation
            label = self.model.frames[obj.parentFrame].name
            chunks.append((link, centres, radii, label))
        chunks.sort(key=lambda c: c[0])
        return ArmSpheres(
            side,
            np.concatenate([c[1] for c in chunks]),
            np.concatenate([c[2] for c in chunks]),
            np.concatenate([np.full(len(c[2]), c[0]) for c in chunks]),
            tuple(label for c in chunks for label in [c[3]] * len(c[2])))

    def _moves_with(self, joint: int, ancestor: int) -> bool:
        while joint != 0:
            if joint == ancestor:
                return True
            joint = self.model.parents[joint]
        return False

    def world_spheres(self, side: str, q) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
        """(centres (M, 3) world, radii, labels) of one arm at the canonical configuration q."""
        q = np.asarray(q, dtype=np.float64)
        spheres = self.arm_spheres(side, q[d.hand_slice(side)])
        poses = self.link_poses(side, q[d.arm_slice(side)][None])[0]
        T = poses[spheres.link]
        centres = np.einsum("mij,mj->mi", T[:, :3, :3], spheres.centres) + T[:, :3, 3]
        return centres, spheres.radii, spheres.labels

    # --- the fixed body --------------------------------------------------------------------

    def _static_boxes(self) -> list[Box]:
        """The geometry on the fixed base (torso, head, camera, arm bases) as oriented boxes."""
        boxes = []
        for obj in self.collision_model.geometryObjects:
            if obj.parentJoint != 0:
                continue
            g = obj.geometry
            if isinstance(g, coal.Box):
                half = np.asarray(g.halfSide, dtype=np.float64)
            elif isinstance(g, coal.Cylinder):
                half = np.array([g.radius, g.radius, g.halfLength])
            elif isinstance(g, coal.Sphere):
                half = np.full(3, g.radius)
            else:
                raise TypeError(f"unexpected fixed geometry {obj.name}: {type(g).__name__}")
            M = obj.placement
            boxes.append(Box(self.model.frames[obj.parentFrame].name, np.array(M.translation),
                             np.array(M.rotation), half))
        return boxes

    def _levers(self, side: str) -> np.ndarray:
        """For each arm joint, a bound on how far any point of the arm (and hand, in any finger
        configuration) can be from its axis: a point moves at most lever · |Δq| when the joint
        turns by Δq. Bound: the chain's joint-to-joint distances beyond it plus the farthest
        hand sphere surface from the flange (fingers open: the longest)."""
        spheres = self.arm_spheres(side, np.zeros(6))
        # own[j]: the farthest sphere surface of link j from its own origin (link 6: the hand).
        own = [float(np.max(np.linalg.norm(spheres.centres[spheres.link == j], axis=1)
                            + spheres.radii[spheres.link == j], initial=0.0)) for j in range(LINKS)]
        steps = [float(np.linalg.norm(P[:3, 3])) for P in self.placements[side][1:]]  # joint j → j+1
        return np.array([max(sum(steps[k:j]) + own[j] for j in range(k, LINKS)) for k in range(LINKS)])
