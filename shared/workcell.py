"""The fixed work cell around the platform: the table and the area the hands work in.

One source of truth for the geometry that the robot description (arm mounts), the scenes
(object placement rectangles), the planner (collision world) and perception (support plane
prior) all depend on. World frame: the platform base on the floor, x forward, z up.
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class Table:
    top_z: float = 0.75          # table top height above the floor (m)
    x_min: float = 0.25          # near edge, in front of the torso
    x_max: float = 1.05
    y_min: float = -0.60
    y_max: float = 0.60
    thickness: float = 0.04


@dataclass(frozen=True)
class WorkArea:
    """Where objects may be placed on the table and both hands can reach them (m, world)."""

    x_min: float = 0.35
    x_max: float = 0.65
    y_min: float = -0.35
    y_max: float = 0.35


TABLE = Table()
WORK_AREA = WorkArea()
