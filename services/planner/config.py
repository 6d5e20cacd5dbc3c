"""The planner's settings: defaults here, overridable per deployment through
``shared.config.load_config("planner", PlannerConfig)`` (the ``"planner"`` section of
``$OFA_CONFIG``, then ``OFA_PLANNER_<FIELD>`` environment variables).

Distances are metres. Clearances are kept between the robot's sphere model (which already
contains the URDF's collision primitives, robot_model.py) and each kind of obstacle; every
checked motion is sampled so that no point of the robot moves more than `resolution` between
two checked states, and every clearance is at least `resolution`, so a motion that passes holds
its clearance less `resolution` everywhere in between, not only at the samples.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PlannerConfig:
    # --- collision model
    cover_tolerance: float = 0.004      # spheres stick out of the URDF primitives by at most this
    resolution: float = 0.01            # most any robot point moves between checked states
    table_clearance: float = 0.01       # robot ↔ table top (a box from shared.workcell)
    obstacle_clearance: float = 0.015   # robot ↔ voxels from the camera (sensor noise, voxel size)
    object_clearance: float = 0.01      # robot ↔ the target object's model at its estimated pose
    body_clearance: float = 0.01        # robot ↔ torso, head, arm bases
    self_clearance: float = 0.01        # arm ↔ its own links and ↔ the other arm
    # --- camera obstacles
    voxel_size: float = 0.01            # m, the occupancy grid of the camera point cloud
    min_points_per_voxel: int = 2       # fewer is speckle
    min_points_near_voxel: int = 6      # … and in its 3x3x3 block of voxels (stray noise points)
    depth_noise_at_1m: float = 0.015    # m, the depth's noise (robust sigma) at 1 m; it grows with z²
                                        #   (ZED2: < 1 % of range; 1.5 % on untextured surfaces)
    depth_filter_radius: int = 2        # px of the subsampled image: the neighbourhood a pixel must agree with (0: no filter)
    depth_consistency_sigmas: float = 3.0   # neighbours agree within this many sigmas of inverse depth
    depth_min_support: int = 4          # agreeing neighbours a pixel needs (fewer: a flying pixel, speckle)
    depth_noise_correlated: float = 0.16    # share of its variance that averaging neighbours does not remove
                                        #   (correlated over the window: 0.16 leaves 43 % of sigma at 24 neighbours)
    robot_filter_margin: float = 0.03   # camera points this close to the robot's spheres are the robot
    table_fit: bool = True              # fit the table plane seen and put it on the nominal top
    table_fit_window: float = 0.03      # m: points this close to the nominal top are fitted; the largest correction
    table_fit_max_tilt: float = 0.035   # rad (2°): a steeper plane is not the table (no correction)
    table_filter_height: float = 0.012  # points this close above the table top are the table …
    table_filter_sigmas: float = 4.0    # … or this many sigmas of their vertical depth noise, if more (heavy tails: 4)
    object_filter_margin: float = 0.0125  # voxels this close to the target's model (across the ray) are the target …
    object_filter_sigmas: float = 3.0   # … or this many depth-noise sigmas plus that along the ray
    fill_down: bool = True              # a voxel over the table stands on it: fill down to the top
    max_frame_age_s: float = 5.0        # an older camera frame is stale
    require_camera: bool = True         # refuse to plan before the first camera frame
    # --- inverse kinematics
    ik_limit_margin: float = 0.03       # rad kept clear of every joint limit at the goal
    ik_random_seeds: int = 12           # random restarts per goal after the informed seeds
    ik_solutions: int = 3               # distinct collision-free solutions when the first has no straight path
    variants_per_candidate: int = 6     # best symmetric variants (by reach score) tried with IK
    good_clearance: float = 0.0         # m: the first variant with this much room at the goal is taken
    path_variants: int = 3              # valid variants the path search may fall back on
    # --- motion
    approach_back: float = 0.06         # m: the approach waypoint is this far back along -normal …
    approach_up: float = 0.06           # m … and this far up from the goal palm pose (and a lift
                                        #   waypoint this far above the start palm pose)
    rrt_time_limit_s: float = 2.5       # per attempt
    rrt_attempts: int = 2               # RRTConnect attempts (a fresh pair of trees each)
    rrt_range: float = 0.6              # rad, RRTConnect's extension step
    shortcut_rounds: int = 20           # random shortcut attempts after the greedy pass
    joint_limit_margin: float = 0.01    # rad kept clear of joint limits along the path
    # --- time parameterisation
    velocity_scale: float = 1.0         # of the RM65-B's published joint speeds
    acceleration_scale: float = 1.0     # of the chosen acceleration limits (description.py)
    toppra_gridpoints: int = 60          # (100: 2-3 % shorter trajectories, 1.5 ms more)
    sample_dt: float = 0.01             # s between trajectory samples on the bus
    seed: int = 0                       # random stream of the sampling planner and shortcuts
    # --- visualisation
    viz: bool = True                    # T_m axes and the planned palm path to Rerun
    viz_collision: bool = False         # also the robot's spheres and the voxels (or per request)

    def clearance(self, kind: str) -> float:
        return {"table": self.table_clearance, "obstacle": self.obstacle_clearance,
                "object": self.object_clearance, "body": self.body_clearance,
                "self": self.self_clearance}[kind]

    def __post_init__(self):
        for kind in ("table", "obstacle", "object", "body", "self"):
            if self.clearance(kind) < self.resolution:
                raise ValueError(f"{kind}_clearance must be at least resolution ({self.resolution} m): "
                                 f"otherwise a motion could touch between two checked states")
        if not 0 < self.velocity_scale <= 1 or not 0 < self.acceleration_scale <= 1:
            raise ValueError("velocity_scale and acceleration_scale must be in (0, 1]")
        if self.sample_dt <= 0 or self.resolution <= 0:
            raise ValueError("sample_dt and resolution must be positive")
