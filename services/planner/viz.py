"""What the planner shows in Rerun (through shared.viz: queued, never blocking the planner).

- `planner/pre_manipulation/<side>`: the chosen T_m as axes (x fingers red, y green, z palm
  normal blue), 5 cm long, with the candidate's name;
- `planner/path/<side>`: the palm's path along the planned trajectory;
- on request (`"visualize"` in the plan request, or `viz_collision` in the config):
  `planner/collision/spheres` (the moving arms' spheres at the goal), `planner/collision/voxels`
  (the camera voxels) and `planner/collision/object` (the target's model points).
"""

from __future__ import annotations

import numpy as np

from shared import viz

AXIS = 0.05                     # m
COLOURS = np.array([[230, 60, 60], [60, 200, 60], [60, 110, 235]], dtype=np.uint8)


def log_pre_manipulation(poses: dict, name: str, t: float | None = None) -> None:
    if not viz.enabled():
        return
    import rerun as rr

    for side, T in poses.items():
        T = np.asarray(T)
        origins = np.repeat(T[None, :3, 3], 3, axis=0)
        viz.log_data(f"planner/pre_manipulation/{side}",
                     rr.Arrows3D(origins=origins, vectors=(T[:3, :3] * AXIS).T, colors=COLOURS,
                                 labels=[f"T_m {name}", "", ""]), sim_time=t)


def log_path(palm_path: dict, t: float | None = None) -> None:
    if not viz.enabled():
        return
    import rerun as rr

    for side, points in palm_path.items():
        viz.log_data(f"planner/path/{side}", rr.LineStrips3D([np.asarray(points)], colors=[[250, 200, 40]],
                                                             radii=0.003), sim_time=t)


def log_collision(spheres, voxels: np.ndarray | None, voxel_size: float, object_points: np.ndarray | None,
                  t: float | None = None) -> None:
    if not viz.enabled():
        return
    import rerun as rr

    if spheres is not None:
        centres, radii, _ = spheres
        viz.log_data("planner/collision/spheres", rr.Points3D(centres, radii=radii, colors=[[120, 170, 255]]),
                     sim_time=t)
    if voxels is not None and len(voxels):
        viz.log_data("planner/collision/voxels",
                     rr.Boxes3D(centers=voxels, half_sizes=np.full_like(voxels, voxel_size / 2),
                                colors=[[255, 120, 60]]), sim_time=t)
    if object_points is not None and len(object_points):
        viz.log_data("planner/collision/object", rr.Points3D(object_points, radii=0.002, colors=[[80, 220, 120]]),
                     sim_time=t)
