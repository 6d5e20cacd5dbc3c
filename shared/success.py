"""Task success, in one place: used by the demonstrator, evaluation and the supervisor's verify.

A task succeeds when its object has been lifted at least ``lift_height`` above where it rested
— its lowest point, so an object that tipped over is not "lifted" because its frame rose —
and stayed there for ``hold_time`` seconds without a break (and, for the tray, within
``max_tilt_deg`` of level the whole time). The criteria are data (``shared/objects/tasks.json``);
the object poses come from the sim's ground truth in evaluation and from perception on the
real robot — the detector does not care which.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import quat_to_matrix
from shared.objects.scenes import SuccessCriteria, task_spec


@dataclass
class SuccessStatus:
    success: bool
    lifted: bool            # above the lift height now
    height: float           # m above the resting height
    held_for: float         # s continuously lifted (and level)
    tilt_deg: float
    peak_height: float = 0.0    # m, the highest it has been (success latches: the object may have fallen since)
    longest_hold: float = 0.0   # s, the longest unbroken hold so far

    def to_json(self) -> dict:
        return {"success": self.success, "lifted": self.lifted, "height": round(self.height, 4),
                "held_for": round(self.held_for, 3), "tilt_deg": round(self.tilt_deg, 2),
                "peak_height": round(self.peak_height, 4), "longest_hold": round(self.longest_hold, 3)}


def tilt_deg(quat_xyzw) -> float:
    """Angle between the object's z axis and the world's vertical."""
    z = quat_to_matrix(quat_xyzw)[:, 2]
    return float(np.degrees(np.arccos(np.clip(z[2], -1.0, 1.0))))


UPRIGHT = (0.0, 0.0, 0.0, 1.0)  # xyzw: the object frame aligned with the world


class SuccessDetector:
    """Feed it ``(t, position, quaternion)`` samples in time order; it says when the task succeeded."""

    def __init__(self, criteria: SuccessCriteria, rest_position, rest_quat_xyzw=UPRIGHT,
                 hull: np.ndarray | None = None):
        """``hull``: the object's convex-hull vertices in its frame (None: a point at the origin)."""
        self.criteria = criteria
        self.hull = np.zeros((1, 3)) if hull is None else np.asarray(hull, dtype=np.float64).reshape(-1, 3)
        self.rest_height = self.lowest_point(rest_position, rest_quat_xyzw)
        self.lifted_since: float | None = None
        self.succeeded = False
        self.last = SuccessStatus(False, False, 0.0, 0.0, 0.0)

    @classmethod
    def for_task(cls, task: str, rest_position, rest_quat_xyzw=UPRIGHT, obj: str | None = None) -> "SuccessDetector":
        """``obj``: the instance on the table (``scene.target.name``; None: the kind's default)."""
        from shared.objects.catalog import load_catalog

        spec = task_spec(task)
        return cls(spec.success, rest_position, rest_quat_xyzw, load_catalog().get(obj or spec.object).hull_points)

    def lowest_point(self, position, quat_xyzw) -> float:
        """World height of the object's lowest point at this pose."""
        z_row = quat_to_matrix(quat_xyzw)[2]
        return float((self.hull @ z_row).min() + float(position[2]))

    def update(self, t: float, position, quat_xyzw) -> SuccessStatus:
        height = self.lowest_point(position, quat_xyzw) - self.rest_height
        tilt = tilt_deg(quat_xyzw)
        level = self.criteria.max_tilt_deg is None or tilt <= self.criteria.max_tilt_deg
        lifted = height >= self.criteria.lift_height and level
        if not lifted:
            self.lifted_since = None
        elif self.lifted_since is None:
            self.lifted_since = t
        held = 0.0 if self.lifted_since is None else t - self.lifted_since
        if held >= self.criteria.hold_time - 1e-9:
            self.succeeded = True
        self.last = SuccessStatus(self.succeeded, lifted, height, held, tilt,
                                  max(self.last.peak_height, height), max(self.last.longest_hold, held))
        return self.last
