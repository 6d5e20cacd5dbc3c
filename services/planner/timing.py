"""From a collision-free joint path to a time-optimal trajectory, checked.

1. **Smoothing.** The shortcut path is a polyline: exact to follow only by stopping at every
   corner. A cubic spline (clamped: zero velocity at both ends) through the waypoints, with
   two extra points along each segment near its ends, rounds the corners a little while
   staying close to the checked polyline. A straight path (two waypoints) stays exactly on its
   segment.
2. **Time parameterisation.** toppra (TOPP-RA, piecewise-constant acceleration in the path
   parameter) finds the fastest timing along the spline under the RM65-B joint speed limits
   and the chosen acceleration limits (shared/robot/description.py), scaled by the config.
3. **Checks.** The trajectory is sampled every `sample_dt`; velocities and accelerations at
   four points per toppra grid interval must be within the limits (toppra gets 99 % and 97 %
   of them: it holds them at its grid points only), and the spline itself (on which the
   samples the robot service interpolates lie) must pass the collision checker at states no
   more than its resolution apart in robot-point motion (for a straight path the segment itself was checked so). When the
   rounded corners do not pass, a spline with more points per segment (closer to the
   polyline) is tried; the polyline itself with a stop at every corner (time-optimal
   trapezoids per segment, exactly the checked path) is taken when it is faster or nothing
   else passes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import toppra
import toppra.algorithm as algo
import toppra.constraint as constraint

from services.planner.collision import CollisionChecker

toppra.setup_logging("WARNING")
logging.getLogger("toppra").setLevel(logging.WARNING)

CHECKS_PER_INTERVAL = 4         # limit checks per toppra grid interval (it enforces them at the grid points)
LIMIT_TOLERANCE = 1e-6          # relative
# toppra holds the limits at its grid points; between them the joint acceleration may exceed
# them by ~1-2 % where the path bends. It is given these fractions of the limits, and the
# result is checked against the full limits between the grid points.
TOPPRA_VELOCITY_SHARE = 0.99
TOPPRA_ACCELERATION_SHARE = 0.97


@dataclass(frozen=True)
class Trajectory:
    time: np.ndarray          # (N,) s from 0
    position: np.ndarray      # (N, dof)
    velocity: np.ndarray      # (N, dof)
    method: str               # "spline" | "spline-dense" | "stop-at-corners"
    max_velocity_ratio: float
    max_acceleration_ratio: float

    @property
    def duration(self) -> float:
        return float(self.time[-1])


class TimingError(RuntimeError):
    pass


def _spline_waypoints(path: list[np.ndarray], inserts: int) -> np.ndarray:
    """The waypoints plus `inserts` points on each segment, spaced toward its ends (where the
    corners are) so the spline turns within a short stretch around each corner."""
    if inserts == 0 or len(path) == 2:
        return np.array(path)
    fractions = np.linspace(0.0, 1.0, inserts + 2)[1:-1]
    fractions = 0.5 - 0.5 * np.cos(np.pi * fractions)          # denser near 0 and 1
    points = [path[0]]
    for a, b in zip(path, path[1:]):
        points += [a + f * (b - a) for f in fractions] + [b]
    return np.array(points)


_CONSTRAINTS: dict[tuple, list] = {}


def _constraints(vlim: np.ndarray, alim: np.ndarray) -> list:
    """toppra's joint velocity and acceleration constraints (cached: building them is slow)."""
    key = (tuple(np.round(vlim, 9)), tuple(np.round(alim, 9)))
    if key not in _CONSTRAINTS:
        if len(_CONSTRAINTS) > 64:
            _CONSTRAINTS.clear()
        _CONSTRAINTS[key] = [
            constraint.JointVelocityConstraint(np.stack([-vlim, vlim], axis=1)),
            constraint.JointAccelerationConstraint(np.stack([-alim, alim], axis=1),
                                                   discretization_scheme=constraint.DiscretizationType.Interpolation)]
    return _CONSTRAINTS[key]


def _toppra(points: np.ndarray, vlim: np.ndarray, alim: np.ndarray, gridpoints: int):
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if chord[-1] <= 1e-9:
        return None, None
    ss = chord / chord[-1]
    keep = np.concatenate([[True], np.diff(ss) > 1e-9])
    path = toppra.SplineInterpolator(ss[keep], points[keep], bc_type="clamped")
    grid = np.linspace(0.0, 1.0, max(gridpoints, 10 * (len(points) - 1)) + 1)
    instance = algo.TOPPRA(_constraints(vlim, alim), path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    trajectory = instance.compute_trajectory(0.0, 0.0)
    if trajectory is not None:
        trajectory.geometric_path = path
    return trajectory, grid


def _sample(trajectory, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    duration = float(trajectory.duration)
    count = max(2, int(np.ceil(duration / dt)) + 1)
    times = np.linspace(0.0, duration, count)
    return times, np.asarray(trajectory(times)), np.asarray(trajectory(times, 1))


def _ratios(trajectory, vlim, alim, times, velocity, intervals: int) -> tuple[float, float]:
    """The largest |velocity| / limit and |acceleration| / limit, between the grid points too."""
    fine = np.linspace(0.0, float(trajectory.duration), CHECKS_PER_INTERVAL * intervals + 1)
    acceleration = np.asarray(trajectory(fine, 2))
    v_fine = np.asarray(trajectory(fine, 1))
    v = max(float(np.max(np.abs(velocity) / vlim)), float(np.max(np.abs(v_fine) / vlim)))
    return v, float(np.max(np.abs(acceleration) / alim))


def stop_at_corners(path: list[np.ndarray], vlim: np.ndarray, alim: np.ndarray, dt: float) -> Trajectory:
    """The polyline itself, each segment a time-optimal rest-to-rest trapezoid (all joints in
    step along the straight segment): exact, slower."""
    times, positions, velocities, t0 = [0.0], [path[0]], [np.zeros_like(path[0])], 0.0
    for a, b in zip(path, path[1:]):
        delta = b - a
        moving = np.abs(delta) > 1e-12
        if not moving.any():
            continue
        v = float(np.min(vlim[moving] / np.abs(delta[moving])))      # path speed limit (1/s)
        acc = float(np.min(alim[moving] / np.abs(delta[moving])))    # path acceleration limit
        t_ramp = v / acc
        if acc * t_ramp**2 >= 1.0:     # triangle: never reaches v
            t_ramp = float(np.sqrt(1.0 / acc))
            v = acc * t_ramp
            t_total = 2 * t_ramp
        else:
            t_total = 2 * t_ramp + (1.0 - acc * t_ramp**2) / v
        n = max(2, int(np.ceil(t_total / dt)) + 1)
        for t in np.linspace(0.0, t_total, n)[1:]:
            if t < t_ramp:
                s, ds = 0.5 * acc * t**2, acc * t
            elif t > t_total - t_ramp:
                r = t_total - t
                s, ds = 1.0 - 0.5 * acc * r**2, acc * r
            else:
                s, ds = 0.5 * acc * t_ramp**2 + v * (t - t_ramp), v
            times.append(t0 + t)
            positions.append(a + s * delta)
            velocities.append(ds * delta)
        t0 += t_total
    position, velocity = np.array(positions), np.array(velocities)
    return Trajectory(np.array(times), position, velocity, "stop-at-corners",
                      float(np.max(np.abs(velocity) / vlim)), 1.0)


def chord_states(checker: CollisionChecker, positions: np.ndarray) -> np.ndarray:
    """The states that check the straight motions between consecutive samples at the
    checker's resolution (the first sample, then each chord's steps up to its end)."""
    positions = np.asarray(positions, dtype=np.float64)
    delta = np.abs(np.diff(positions, axis=0))
    travel = np.max(np.stack([delta[:, 6 * i:6 * i + 6] @ checker.robot.levers[s]
                              for i, s in enumerate(checker.sides)]), axis=0)
    steps = np.maximum(1, np.ceil(travel / checker.config.resolution).astype(int))
    chord = np.repeat(np.arange(len(steps)), steps)
    within = np.arange(int(steps.sum())) - np.repeat(np.cumsum(steps) - steps, steps) + 1
    t = (within / steps[chord])[:, None]
    return np.concatenate([positions[:1], positions[chord] + t * (positions[chord + 1] - positions[chord])])


def curve_states(checker: CollisionChecker, path, fine: int = 2000) -> np.ndarray:
    """Configurations along a geometric path (a function of s in [0, 1]) no farther apart
    than the checker's resolution in robot-point motion (measured on a fine grid of s)."""
    s = np.linspace(0.0, 1.0, fine + 1)
    Q = np.asarray(path(s))
    delta = np.abs(np.diff(Q, axis=0))
    travel = np.max(np.stack([delta[:, 6 * i:6 * i + 6] @ checker.robot.levers[side]
                              for i, side in enumerate(checker.sides)]), axis=0)
    cumulative = np.concatenate([[0.0], np.cumsum(travel)])
    marks = np.arange(0.0, cumulative[-1], checker.config.resolution * 0.999)
    index = np.unique(np.concatenate([np.searchsorted(cumulative, marks), [fine]]))
    return Q[index]


def chords_valid(checker: CollisionChecker, positions: np.ndarray) -> bool:
    """The motion through consecutive samples (straight between them), at the checker's
    resolution, in batches."""
    return checker.states_valid(chord_states(checker, positions), chunk=256)


def parameterize(path: list[np.ndarray], checker: CollisionChecker, vlim: np.ndarray, alim: np.ndarray,
                 dt: float, gridpoints: int, check: bool = True) -> Trajectory:
    """The fastest checked trajectory along a collision-free path (see the module docstring)."""
    path = [np.asarray(p, dtype=np.float64) for p in path]
    if len(path) < 2 or all(np.allclose(p, path[0]) for p in path[1:]):
        q = path[0][None]
        return Trajectory(np.zeros(1), q, np.zeros_like(q), "stay", 0.0, 0.0)
    straight = len(path) == 2
    found = []
    for inserts in ((2,) if straight else (2, 6)):
        points = _spline_waypoints(path, inserts)
        scale, trajectory = 1.0, None
        for _ in range(3):          # shave the limits further if the check between grid points fails
            trajectory, grid = _toppra(points, vlim * TOPPRA_VELOCITY_SHARE * scale,
                                       alim * TOPPRA_ACCELERATION_SHARE * scale, gridpoints)
            if trajectory is None:
                break
            times, position, velocity = _sample(trajectory, dt)
            v_ratio, a_ratio = _ratios(trajectory, vlim, alim, times, velocity, len(grid) - 1)
            if v_ratio <= 1 + LIMIT_TOLERANCE and a_ratio <= 1 + LIMIT_TOLERANCE:
                break
            scale *= 0.98 / max(v_ratio, a_ratio, 1.0)
            trajectory = None
        if trajectory is None:
            continue
        position[0], position[-1] = path[0], path[-1]
        velocity[0], velocity[-1] = 0.0, 0.0
        # A straight path's spline (clamped, two points) stays on the segment that was checked
        # at the checker's resolution: nothing new to check. Otherwise the rounded corners are,
        # along the curve, every `resolution` of robot-point motion (the 10 ms samples the
        # robot interpolates lie on it).
        if straight or not check or checker.states_valid(curve_states(checker, trajectory.geometric_path), chunk=256):
            found.append(Trajectory(times, position, velocity, "spline" if inserts == 2 else "spline-close",
                                    v_ratio, a_ratio))
            break
    if found and straight:
        return found[0]             # a straight spline is the segment's own time-optimal motion
    corners = stop_at_corners(path, vlim, alim, dt)
    if found and found[0].duration <= corners.duration:
        return found[0]
    # Its samples lie on the polyline's segments, each checked at resolution when the path
    # was made: nothing new to check (its sampling is tested).
    return corners
