"""The planner's JSON requests → goals, validated (every bad input is a RequestError saying
what is wrong). Control-plane JSON only: nothing here is unpickled or evaluated.

Object (for both queryables; take "object", "position" and "quaternion_xyzw" of a
perception/pose reply):

    {"object": "cup",                          # catalog name or alias (optional with "category")
     "position": [x, y, z], "quaternion_xyzw": [x, y, z, w],    # the object's pose in world
     "category": "cylinder",                   # optional when "object" names a catalog object
     "task": "grasp_cup",                      # optional: the task's hands (and object)
     "hands": ["right"],                       # optional: overrides the task's
     "candidate": "side",                      # optional: only this candidate
     "start": [24 joint values]}               # optional: else the latest robot state

Explicit goals for `planner/plan` instead of an object:

    {"palm": {"right": {"position": [...], "quaternion_xyzw": [...]}}}     # or "wrist"
    {"joints": {"right": [6 values], "left": [6 values]}}

A palm, wrist or joint goal near an object should name it too ("object", "position",
"quaternion_xyzw" as above): its model then replaces its voxels, which would otherwise be
obstacles right where the hand is going.

Options: "visualize": {"spheres": true, "voxels": true} logs the collision model to Rerun.

A field neither queryable knows is refused by name (a typo must not plan to a default).
"""

from __future__ import annotations

import numpy as np

from services.planner.core import JointGoal, ObjectGoal, PoseGoal
from shared import pre_manipulation as pm
from shared.errors import RequestError
from shared.geometry import quat_to_matrix
from shared.objects.catalog import UnknownObjectError, load_catalog
from shared.objects.scenes import task_spec
from shared.requests import check_fields
from shared.robot import description as d

GOAL_KINDS = ("palm", "wrist", "joints")
OBJECT_FIELDS = ("object", "position", "quaternion_xyzw", "category", "task", "hands", "candidate", "start")
PRE_MANIPULATION_FIELDS = OBJECT_FIELDS
PLAN_FIELDS = OBJECT_FIELDS + GOAL_KINDS + ("visualize",)


def _numbers(value, count: int, what: str) -> np.ndarray:
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__") or len(value) != count:
        raise RequestError(f"{what} must be a list of {count} numbers, got {value!r}")
    try:
        out = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise RequestError(f"{what} must be a list of {count} numbers, got {value!r}") from None
    if not np.all(np.isfinite(out)):
        raise RequestError(f"{what} must be {count} finite numbers (no NaN or infinity), got {value!r}")
    return out


def pose_matrix(data, what: str) -> np.ndarray:
    """{"position": [3], "quaternion_xyzw": [4]} → 4x4; the quaternion must be near unit length."""
    if not isinstance(data, dict) or "position" not in data:
        raise RequestError(f"{what} must be {{\"position\": [x, y, z], \"quaternion_xyzw\": [x, y, z, w]}}")
    position = _numbers(data["position"], 3, f"{what}.position")
    quat = _numbers(data.get("quaternion_xyzw", [0, 0, 0, 1]), 4, f"{what}.quaternion_xyzw")
    norm = float(np.linalg.norm(quat))
    if not 0.9 < norm < 1.1:
        raise RequestError(f"{what}.quaternion_xyzw has length {norm:.3f}: it must be a unit quaternion")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat / norm)
    T[:3, 3] = position
    return T


def start_configuration(data: dict) -> np.ndarray | None:
    if "start" not in data:
        return None
    return _numbers(data["start"], d.CANONICAL_DOF, "start")


def _hands(value, what: str = "hands") -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)) or not value or not all(h in d.SIDES for h in value):
        raise RequestError(f"{what} must be a non-empty list of {list(d.SIDES)}, got {value!r}")
    return tuple(value)


def object_goal(data: dict) -> ObjectGoal:
    """The object part of a request → ObjectGoal (category, symmetry and hands resolved)."""
    if not isinstance(data, dict):
        raise RequestError("the request must be a JSON object")
    catalog = load_catalog()
    name, hands = None, None
    if "task" in data:
        try:
            spec = task_spec(str(data["task"]))
        except ValueError as error:
            raise RequestError(str(error), code="bad_request") from None
        # the kind's default instance stands in for the object unless "object" names the one on
        # the table (every instance of a kind has its category, so the same offsets)
        name, hands = spec.object, spec.hands
    if data.get("object") is not None:
        if not isinstance(data["object"], str):
            raise RequestError('"object" must be a catalog object name (the pose goes in "position" and '
                               '"quaternion_xyzw")')
        try:
            name = catalog.get(data["object"]).name
        except UnknownObjectError as error:
            raise RequestError(str(error), code="unknown_object") from None
        if "task" in data and catalog.get(name).kind != spec.kind:
            raise RequestError(f"object {name!r} is not a {spec.kind}, the kind of task {spec.name}",
                               code="bad_request")
    category = data.get("category")
    if category is None:
        if name is None:
            raise RequestError('the request needs "object" (a catalog name), "task" or "category"')
        category = catalog.get(name).category
    if not isinstance(category, str) or category not in pm.categories():
        raise RequestError(f"unknown category {category!r}; categories with pre-manipulation offsets: "
                           f"{', '.join(pm.categories())}", code="unknown_category")
    if "hands" in data:
        hands = _hands(data["hands"])
    T = pose_matrix({k: data[k] for k in ("position", "quaternion_xyzw") if k in data}, "the object pose")
    candidate = data.get("candidate")
    if candidate is not None and not isinstance(candidate, str):
        raise RequestError('"candidate" must be a candidate name, e.g. "side"')
    try:
        pm.candidate_specs(category, hands)
    except pm.PreManipulationError as error:
        raise RequestError(str(error)) from None
    return ObjectGoal(T, category, name, hands, candidate)


def plan_goal(data: dict):
    """A `planner/plan` request → ObjectGoal, PoseGoal or JointGoal."""
    if not isinstance(data, dict) or not data:
        raise RequestError("the plan request must be a JSON object with an object pose, \"palm\", "
                           "\"wrist\" or \"joints\"")
    kinds = [k for k in GOAL_KINDS if k in data]
    if len(kinds) > 1:
        raise RequestError(f"give one goal, not {kinds}")
    if not kinds:
        return object_goal(data)
    kind = kinds[0]
    value = data[kind]
    if not isinstance(value, dict) or not value or not set(value) <= set(d.SIDES):
        raise RequestError(f'"{kind}" must map "left" and/or "right" to a goal, got {value!r}')
    target = None
    if data.get("object") is not None and "position" in data:
        # The target too: its model, not its voxels, in the world (as for an object goal).
        target = object_goal({k: data[k] for k in ("object", "position", "quaternion_xyzw", "category") if k in data})
    named = {} if target is None else {"name": target.name, "T_object": target.T_object}
    if kind == "joints":
        return JointGoal({side: _numbers(v, 6, f"joints.{side}") for side, v in value.items()}, **named)
    return PoseGoal({side: pose_matrix(v, f"{kind}.{side}") for side, v in value.items()}, frame=kind, **named)


def visualize_options(data: dict) -> dict:
    value = data.get("visualize", {}) if isinstance(data, dict) else {}
    if value is True:
        return {"spheres": True, "voxels": True}
    if not isinstance(value, dict):
        raise RequestError('"visualize" must be true or {"spheres": bool, "voxels": bool}')
    return {"spheres": bool(value.get("spheres", False)), "voxels": bool(value.get("voxels", False))}

