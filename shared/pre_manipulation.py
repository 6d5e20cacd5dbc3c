"""Pre-manipulation poses (paper §3.3, Eq. 1): where each hand goes before the policy takes over.

    T_m = [R_o ⊕ ΔR | t_o + Δt]

`T_o` is the object's 6D pose (its mesh frame in world, shared/objects/catalog.py). The offsets
ΔR, Δt are static per object *category* and live as data in
`shared/objects/pre_manipulation.json`: each candidate gives the palm pose at the grasp in the
object frame (`position`, palm `normal` = palm z, `fingers` = palm x) and a `standoff`; the
pre-manipulation pose is that palm pose moved `standoff` back along -normal (or by an explicit
`retreat` vector, e.g. back and a little up where the grasp is low), so the final
approach, the grasp and the lift stay the learned policy's job. With ΔT = [ΔR | Δt_o] the offset
in the object frame, Eq. 1 is ``T_m = T_o · ΔT``: ``R_m = R_o ΔR`` (⊕ is the update on SO(3)
applied in the object frame) and ``t_m = t_o + R_o Δt_o`` (the paper's Δt is the offset
expressed in world, ``Δt = R_o Δt_o``, so that the hand keeps its place relative to the object
wherever the object stands).

Symmetry: an object's pose is only defined up to its symmetry rotations S (catalog
`Symmetry.rotations()`): every ``T_o · S_k · ΔT`` is an equally valid pre-manipulation pose of
the same grasp. Instead of inheriting whatever yaw the pose estimate happened to return, the
variant the arm reaches best is chosen: by default with the cheap, deterministic geometric
`reach_cost` below (no IK: the demonstrator, the policy and the planner all agree on it); the
planner passes its own IK-based scorer where it ranks candidates.

Hands: offsets are written for one hand; the other hand uses the mirror image through the
object's xz plane, which is the same grasp done by the mirrored hand (the left hand is the
mirror image of the right, shared/robot). A bimanual candidate (the tray) moves both hands.

    from shared.pre_manipulation import pre_manipulation_poses
    best = pre_manipulation_poses(T_object, "cylinder", symmetry=cup.symmetry)[0]
    best.poses["right"]          # 4x4 palm pose T_m in world
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from shared.robot import description as d

OFFSETS_PATH = Path(__file__).parent / "objects" / "pre_manipulation.json"
# After T_m the hand approaches, grasps and lifts along straight palm paths. The arm must follow
# them smoothly: IK seeded along the way, in steps this long (m), no arm joint turning more than
# this (rad) per step. Near the RM65-B's wrist singularity (joint 5 ≈ 0) a small palm motion
# swings joints 4 and 6 far and fast; the arm lags and flings the object. Planner and
# demonstrator both apply it.
MANIPULATION_STEP = 0.01
MANIPULATION_JOINT_STEP = 0.15
_MIRROR = np.diag([1.0, -1.0, 1.0])   # the object's xz plane


class PreManipulationError(ValueError):
    """A category without offsets, hands it cannot serve, or a malformed object pose."""


# --- data ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandOffset:
    """The palm pose at the grasp in the object frame, and how far T_m stands back from it."""

    position: np.ndarray    # (3,) palm origin, object frame, m
    rotation: np.ndarray    # (3, 3) palm axes (columns x = fingers, y = z × x, z = normal)
    standoff: float         # m, back along -normal
    retreat: np.ndarray | None = None   # (3,) object frame: T_m = grasp + retreat (default -standoff·normal)

    @property
    def offset(self) -> np.ndarray:
        """Where T_m's origin is relative to the grasp's, in the object frame."""
        return -self.standoff * self.rotation[:, 2] if self.retreat is None else self.retreat

    @property
    def grasp(self) -> np.ndarray:
        """ΔT of the grasp itself (4x4, object frame)."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.position
        return T

    @property
    def delta(self) -> np.ndarray:
        """ΔT of the pre-manipulation pose (4x4, object frame): the grasp moved back."""
        T = self.grasp
        T[:3, 3] = self.position + self.offset
        return T

    def mirrored(self) -> "HandOffset":
        """The same grasp by the other hand: mirror through the object's xz plane. The mirror of
        the fingers and the normal stay palm x and z; y = z × x follows (it flips, as the left
        hand's y points toward the index where the right hand's points toward the little
        finger)."""
        x = _MIRROR @ self.rotation[:, 0]
        z = _MIRROR @ self.rotation[:, 2]
        retreat = None if self.retreat is None else _MIRROR @ self.retreat
        return HandOffset(_MIRROR @ self.position, _axes(x, z), self.standoff, retreat)


@dataclass(frozen=True)
class Turns:
    """Extra variants of a grasp: turned about the object-frame vertical through `pivot`."""

    pivot: np.ndarray            # (3,) object frame, m
    angles: tuple[float, ...]    # rad, 0 first
    fallback: bool = False       # turned variants only where no straight one is reachable

    def transform(self, angle: float) -> np.ndarray:
        """4x4 in the object frame: the turn by `angle` about the vertical through the pivot."""
        c, s = math.cos(angle), math.sin(angle)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.pivot - T[:3, :3] @ self.pivot
        return T

    def mirrored(self) -> "Turns":
        return Turns(_MIRROR @ self.pivot, tuple(-a for a in self.angles), self.fallback)


NO_TURNS = Turns(np.zeros(3), (0.0,))


@dataclass(frozen=True)
class CandidateSpec:
    """One way to take objects of a category: the offset of each hand it moves."""

    category: str
    name: str
    about: str
    hands: Mapping[str, HandOffset]
    turns: Turns = NO_TURNS          # of the hand the data names
    mirrored_hand: str | None = None  # a bimanual candidate's other hand: it turns mirrored

    @property
    def sides(self) -> tuple[str, ...]:
        return tuple(side for side in d.SIDES if side in self.hands)

    def hand_turns(self, side: str) -> Turns:
        """One hand's turns: a bimanual candidate's mirrored hand turns the other way about its
        own (mirrored) pivot, so that the two hands turn alike, as a person's do."""
        return self.turns.mirrored() if side == self.mirrored_hand else self.turns


def _axes(fingers, normal) -> np.ndarray:
    x = np.asarray(fingers, dtype=np.float64)
    z = np.asarray(normal, dtype=np.float64)
    return np.column_stack([x, np.cross(z, x), z])


def _unit(values, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or not math.isclose(np.linalg.norm(v), 1.0, abs_tol=1e-9):
        raise ValueError(f"{what} must be a unit 3-vector, got {values!r}")
    return v


def _offset_from_json(data: dict, default_standoff: float, where: str) -> HandOffset:
    position = np.asarray(data["position"], dtype=np.float64)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise ValueError(f"{where}: position must be 3 finite numbers")
    fingers = _unit(data["fingers"], f"{where}: fingers")
    normal = _unit(data["normal"], f"{where}: normal")
    if abs(fingers @ normal) > 1e-9:
        raise ValueError(f"{where}: fingers and normal must be at right angles")
    standoff = float(data.get("standoff", default_standoff))
    if not 0.0 <= standoff <= 0.3:
        raise ValueError(f"{where}: standoff {standoff} m is outside 0 … 0.3 m")
    retreat = None
    if "retreat" in data:
        retreat = np.asarray(data["retreat"], dtype=np.float64)
        if retreat.shape != (3,) or not np.all(np.isfinite(retreat)) or retreat @ normal >= 0:
            raise ValueError(f"{where}: retreat must be 3 finite numbers leading away from the palm's side")
        standoff = float(-retreat @ normal)
    return HandOffset(position, _axes(fingers, normal), standoff, retreat)


def _turns_from_json(data: dict | None, where: str) -> Turns:
    if data is None:
        return NO_TURNS
    pivot = np.asarray(data["pivot"], dtype=np.float64)
    low, high = (float(v) for v in data["deg"])
    step = float(data["step_deg"])
    if pivot.shape != (3,) or not np.all(np.isfinite(pivot)) or not (low <= 0.0 <= high) or step <= 0:
        raise ValueError(f"{where}: turns need a pivot, deg [low <= 0 <= high] and step_deg > 0")
    degrees = sorted(set(np.arange(0.0, high + 1e-9, step)) | set(-np.arange(0.0, -low + 1e-9, step)),
                     key=lambda a: (abs(a), a))
    fallback = data.get("fallback", False)
    if not isinstance(fallback, bool):
        raise ValueError(f"{where}: turns' fallback must be true or false")
    return Turns(pivot, tuple(math.radians(a) for a in degrees), fallback)


def _candidate_specs_from_json(category: str, data: dict, default_standoff: float) -> list[CandidateSpec]:
    out = []
    for item in data["candidates"]:
        where = f"pre-manipulation candidate {category}/{item['name']}"
        hand = d.check_side(item["hand"])
        other = "left" if hand == "right" else "right"
        offset = _offset_from_json(item, default_standoff, where)
        turns = _turns_from_json(item.get("turns"), where)
        about = item.get("about", "")
        if item.get("bimanual", False):
            out.append(CandidateSpec(category, item["name"], about, {hand: offset, other: offset.mirrored()},
                                     turns, other))
            continue
        out.append(CandidateSpec(category, item["name"], about, {hand: offset}, turns))
        if item.get("mirror", False):
            out.append(CandidateSpec(category, item["name"], about, {other: offset.mirrored()},
                                     turns.mirrored()))
    return out


@functools.cache
def _load(path: Path = OFFSETS_PATH) -> dict[str, tuple[CandidateSpec, ...]]:
    data = json.loads(path.read_text())
    default_standoff = float(data["default_standoff"])
    return {category: tuple(_candidate_specs_from_json(category, spec, default_standoff))
            for category, spec in data["categories"].items()}


@functools.cache
def manipulation_lift(category: str | None = None, path: Path = OFFSETS_PATH) -> np.ndarray:
    """The lift that follows every grasp (world vector, m): the category's own `lift` where it
    states one, else the default. Part of what "reachable" means."""
    data = json.loads(path.read_text())
    spec = data["categories"].get(category, {}) if category is not None else {}
    lift = np.asarray(spec.get("lift", data["manipulation_lift"]), dtype=np.float64)
    if lift.shape != (3,) or not np.all(np.isfinite(lift)):
        raise PreManipulationError(f"{path}: the manipulation lift of {category or 'the default'} "
                                   "must be 3 finite numbers")
    lift.setflags(write=False)
    return lift


def manipulation_poses(T_grasp: np.ndarray, category: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The grasp and the lifted grasp: the palm poses the manipulation from T_m passes through."""
    lifted = np.array(T_grasp, dtype=np.float64)
    lifted[:3, 3] += manipulation_lift(category)
    return np.array(T_grasp, dtype=np.float64), lifted


def categories() -> list[str]:
    """Categories that have pre-manipulation offsets."""
    return list(_load())


@functools.cache
def hand_shape(category: str, path: Path = OFFSETS_PATH) -> np.ndarray | None:
    """(6,) the finger positions at T_m where the category states a `hand_shape` (None: the
    hand arrives open). Part of the pre-manipulation pose: the demonstrator takes it on the way
    down, and the live policy takes it at T_m before its first step."""
    data = json.loads(path.read_text())
    shape = data["categories"].get(category, {}).get("hand_shape")
    if shape is None:
        return None
    shape = checked_hand_shape(shape, f"{path}: the hand shape of {category}")
    shape.setflags(write=False)
    return shape


def checked_hand_shape(values, what: str = "a hand shape") -> np.ndarray:
    """(6,) finger positions, or PreManipulationError saying why ``values`` are not such."""
    try:
        shape = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        shape = np.full(0, np.nan)
    hand = d.hand_slice("right")
    if (shape.shape != (6,) or not np.all(np.isfinite(shape))
            or np.any(shape < d.POSITION_LOWER[hand]) or np.any(shape > d.POSITION_UPPER[hand])):
        raise PreManipulationError(f"{what} must be 6 finger positions within the fingers' joint limits")
    return shape


@functools.cache
def comfortable_margin(category: str, path: Path = OFFSETS_PATH) -> float:
    """Rad: where the category states one, a candidate whose grasp and lift pass nearer a joint
    limit or the wrist singularity than this yields to a later one that keeps it (0: the data's
    order alone decides)."""
    data = json.loads(path.read_text())
    margin = float(data["categories"].get(category, {}).get("comfortable_margin", 0.0))
    if not (math.isfinite(margin) and margin >= 0.0):
        raise PreManipulationError(f"{path}: the comfortable margin of {category} must be a number >= 0")
    return margin


def candidate_specs(category: str, hands: Iterable[str] | None = None) -> list[CandidateSpec]:
    """The candidates of `category` that move exactly `hands` (default: the category's first
    candidate's hands, i.e. the right hand for single-hand categories, both for the tray)."""
    specs = _load()
    if category not in specs:
        raise PreManipulationError(f"no pre-manipulation offsets for category {category!r}; "
                                   f"categories: {', '.join(specs)}")
    wanted = None if hands is None else tuple(d.check_side(s) for s in d.SIDES if s in set(hands))
    if wanted == ():
        raise PreManipulationError("hands must name at least one of left, right")
    if wanted is None:
        wanted = specs[category][0].sides
    chosen = [c for c in specs[category] if c.sides == wanted]
    if not chosen:
        served = sorted({"+".join(c.sides) for c in specs[category]})
        raise PreManipulationError(f"category {category!r} has no candidate for hands "
                                   f"{'+'.join(wanted)}; it serves: {', '.join(served)}")
    return chosen


# --- Eq. 1 ---------------------------------------------------------------------------------


def pre_manipulation_pose(T_object, delta) -> np.ndarray:
    """Eq. 1: ``T_m = [R_o ΔR | t_o + R_o Δt_o]`` = T_o · ΔT (4x4 in, 4x4 out)."""
    return _eq1(_checked_pose(T_object), np.asarray(delta, dtype=np.float64))


def _eq1(T_object: np.ndarray, delta: np.ndarray) -> np.ndarray:
    R_o, t_o = T_object[:3, :3], T_object[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R_o @ delta[:3, :3]
    T[:3, 3] = t_o + R_o @ delta[:3, 3]
    return T


def _checked_pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PreManipulationError("the object pose must be a finite 4x4 transform")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise PreManipulationError("the object pose's rotation is not a rotation matrix")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise PreManipulationError("the object pose's last row must be 0 0 0 1")
    return T


# --- reach (cheap, deterministic, no IK) ---------------------------------------------------


@functools.cache
def _arm_geometry() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per side: the shoulder (j2 axis on the j1 axis: fixed in world) and the wrist centre
    (J4 ∩ J5 = link_5's origin) in the palm frame (fixed: the hand is rigid on the flange and
    J6 turns about an axis through that point)."""
    from shared.geometry import invert_transform
    from shared.robot.kinematics import robot_kinematics

    kin = robot_kinematics()
    q = d.initial_configuration()
    out = {}
    for side in d.SIDES:
        poses = kin.frame_poses(q, (d.palm_frame(side), d.arm_link_name(side, 1), d.arm_link_name(side, 5)))
        wrist_centre = (invert_transform(poses[d.palm_frame(side)]) @ poses[d.arm_link_name(side, 5)])[:3, 3]
        out[side] = (poses[d.arm_link_name(side, 1)][:3, 3], wrist_centre)
    return out


# RM65-B: shoulder to wrist centre is 0.20 m (elbow at its 135° limit) … 0.466 m (straight).
# A wrist centre in the middle of that shell leaves the elbow room; near its ends the arm is
# folded or stretched and the hand's orientation is hard to hold.
_REACH_COMFORT = (0.26, 0.40)     # m, no cost between
_REACH_LIMITS = (0.20, 0.455)     # m, unreachable outside (a little inside the straight arm)
UNREACHABLE = 100.0               # reach_cost of a pose outside the arm's shell


def reach_cost(side: str, T_palm) -> float:
    """How hard a palm pose is for the arm of `side`, from geometry alone (0 = easy, ≥ 100 =
    out of reach): the wrist centre's distance from the shoulder against the arm's comfortable
    shell, plus how far the fingers point back toward the body (the arm reaches out along the
    fingers; a palm whose fingers point at the shoulder needs the arm folded around it)."""
    return float(reach_costs(side, np.asarray(T_palm, dtype=np.float64)[None])[0])


def reach_costs(side: str, T_palms: np.ndarray) -> np.ndarray:
    """`reach_cost` of a batch of palm poses (K, 4, 4) → (K,)."""
    shoulder, wrist_in_palm = _arm_geometry()[d.check_side(side)]
    T = np.asarray(T_palms, dtype=np.float64)
    wrist = T[:, :3, :3] @ wrist_in_palm + T[:, :3, 3]
    reach = np.linalg.norm(wrist - shoulder, axis=1)
    low, high = _REACH_COMFORT
    cost = np.where((reach < _REACH_LIMITS[0]) | (reach > _REACH_LIMITS[1]), UNREACHABLE, 0.0)
    cost = cost + (np.maximum(0.0, np.maximum(low - reach, reach - high)) / 0.05) ** 2
    out_h = T[:, :2, 3] - shoulder[:2]
    fingers_h = T[:, :2, 0]
    norms = np.linalg.norm(out_h, axis=1) * np.linalg.norm(fingers_h, axis=1)
    cos = np.where(norms > 1e-12, np.einsum("ki,ki->k", out_h, fingers_h) / np.maximum(norms, 1e-12), 1.0)
    return cost + (1.0 - cos)       # 0 pointing straight out, 2 pointing back at the shoulder


# --- candidates ----------------------------------------------------------------------------


@dataclass(frozen=True)
class PreManipulation:
    """One pre-manipulation pose (one or two hands) for a placed object."""

    category: str
    name: str                       # the candidate's name in the data
    sides: tuple[str, ...]
    poses: dict[str, np.ndarray]    # side → T_m, palm pose 4x4 in world
    grasps: dict[str, np.ndarray]   # side → the palm pose at the grasp (T_m + standoff)
    variant: int                    # which symmetry rotation of the object frame was used
    symmetry_angle: float           # rad, that rotation's angle about the symmetry axis
    cost: float                     # the scorer's cost (lower is better)
    standoff: dict[str, float] = field(default_factory=dict)
    turn: float = 0.0               # rad, the candidate's own turn (see Turns), 0 if none

    @property
    def reachable(self) -> bool:
        """Whether the scorer found it within reach (cost below UNREACHABLE)."""
        return self.cost < UNREACHABLE

    @property
    def hand_shape(self) -> np.ndarray | None:
        """(6,) each moving hand's finger positions at T_m (None: open); see :func:`hand_shape`."""
        return hand_shape(self.category)

    def to_json(self) -> dict:
        from shared.geometry import pose_from_transform

        def pose(T):
            p, q = pose_from_transform(T)
            return {"position": p.tolist(), "quaternion_xyzw": q.tolist()}

        return {"category": self.category, "name": self.name, "hands": list(self.sides),
                "poses": {s: pose(T) for s, T in self.poses.items()},
                "grasps": {s: pose(T) for s, T in self.grasps.items()},
                "variant": self.variant, "symmetry_angle": self.symmetry_angle,
                "turn": self.turn, "cost": self.cost, "standoff": dict(self.standoff),
                "hand_shape": None if self.hand_shape is None else self.hand_shape.tolist()}


    @classmethod
    def from_json(cls, data: dict) -> "PreManipulation":
        """The inverse of ``to_json`` (e.g. a candidate in a ``planner/pre_manipulation`` reply)."""
        from shared.geometry import transform_from_pose

        def matrices(block: dict) -> dict:
            return {side: transform_from_pose(p["position"], p["quaternion_xyzw"]) for side, p in block.items()}

        sides = tuple(s for s in d.SIDES if s in data["hands"])
        return cls(data["category"], data["name"], sides, matrices(data["poses"]), matrices(data["grasps"]),
                   int(data.get("variant", 0)), float(data.get("symmetry_angle", 0.0)), float(data.get("cost", 0.0)),
                   {s: float(v) for s, v in data.get("standoff", {}).items()}, float(data.get("turn", 0.0)))


Scorer = Callable[[str, np.ndarray], float]


def _variant_angles(symmetry, count: int) -> np.ndarray:
    if symmetry is None or symmetry.type == "none":
        return np.zeros(1)
    steps = {"discrete": symmetry.order, "continuous": count}[symmetry.type]
    return 2.0 * np.pi * np.arange(steps) / steps


def pre_manipulation_variants(T_object, spec: CandidateSpec, symmetry=None, *,
                              scorer: Scorer = reach_cost, continuous_steps: int = 36) -> list[PreManipulation]:
    """Every variant (symmetry rotation × the candidate's turns) of one candidate for the placed
    object, best (lowest cost, summed over the hands) first, the reachable straight ones before
    turned ones where the turns are a fallback; ties keep the variant nearest the object's own
    frame."""
    T_object = _checked_pose(T_object)
    rotations = (np.eye(3)[None] if symmetry is None else symmetry.rotations(continuous_steps))
    angles = _variant_angles(symmetry, continuous_steps)
    turns = spec.turns.angles
    T_sym = np.repeat(T_object[None], len(rotations), axis=0)
    T_sym[:, :3, :3] = T_object[:3, :3] @ rotations

    def frames(side: str) -> np.ndarray:
        """Each variant's frame for one hand (K = symmetries × turns): T_o · S_k · Turn_j."""
        hand_turns = spec.hand_turns(side)
        T_turn = np.array([hand_turns.transform(a) for a in hand_turns.angles])
        return np.einsum("kij,tjl->ktil", T_sym, T_turn).reshape(-1, 4, 4)

    T_var = {side: frames(side) for side in spec.hands}   # then · ΔT
    poses = {side: T_var[side] @ off.delta for side, off in spec.hands.items()}
    grasps = {side: T_var[side] @ off.grasp for side, off in spec.hands.items()}
    cost = sum(scorer_batch(scorer, side, P) for side, P in poses.items())
    k_index = np.repeat(np.arange(len(rotations)), len(turns))
    t_index = np.tile(np.arange(len(turns)), len(rotations))
    nearness = np.minimum(angles[k_index], 2 * np.pi - angles[k_index]) + np.abs(np.array(turns)[t_index])
    # fallback turns: every reachable straight variant comes before the turned ones
    turned = (np.array(turns)[t_index] != 0.0) & spec.turns.fallback
    order = np.lexsort((nearness, np.round(cost, 9), turned, cost >= UNREACHABLE))
    standoff = {side: off.standoff for side, off in spec.hands.items()}
    return [PreManipulation(spec.category, spec.name, spec.sides, {s: poses[s][i] for s in spec.sides},
                            {s: grasps[s][i] for s in spec.sides}, int(k_index[i]), float(angles[k_index[i]]),
                            float(cost[i]), dict(standoff), float(turns[t_index[i]])) for i in order]


def scorer_batch(scorer: Scorer, side: str, poses: np.ndarray) -> np.ndarray:
    """A scorer over a batch of palm poses (the default one is vectorised)."""
    if scorer is reach_cost:
        return reach_costs(side, poses)
    return np.array([scorer(side, T) for T in poses], dtype=np.float64)


def pre_manipulation_poses(T_object, category: str, symmetry=None, hands: Iterable[str] | None = None, *,
                           scorer: Scorer = reach_cost, continuous_steps: int = 36) -> list[PreManipulation]:
    """The best symmetric variant of each candidate of `category` for `hands`, in the data's
    order of preference (the first candidate is the category's grasp; later ones are
    alternatives for when it is out of reach, so that demonstrations of one task keep one
    grasp). A variant whose cost is `UNREACHABLE` or more is out of reach for the scorer.

    `symmetry` is the object's catalog `Symmetry` (None: no symmetry); `scorer(side, T_palm)`
    ranks variants (default: `reach_cost`). Raises PreManipulationError for an unknown category,
    hands the category cannot serve, or a malformed pose."""
    return [pre_manipulation_variants(T_object, spec, symmetry, scorer=scorer,
                                      continuous_steps=continuous_steps)[0]
            for spec in candidate_specs(category, hands)]


def for_object(name: str, T_object, hands: Iterable[str] | None = None, **kwargs) -> list[PreManipulation]:
    """`pre_manipulation_poses` for a catalog object by name (category and symmetry from the
    catalog)."""
    from shared.objects.catalog import load_catalog

    obj = load_catalog().get(name)
    return pre_manipulation_poses(T_object, obj.category, obj.symmetry, hands, **kwargs)
