"""Model-based 6D pose from a depth segment: hypotheses, ICP refinement, render-and-compare.

In the spirit of FoundationPose's model-based mode, on a CPU budget:

1. **Hypotheses.** An object on the support plane rests on its bottom face, so its pose is
   the plane frame times (x, y, yaw). Yaws are sampled every `yaw_step_deg` over the range
   the symmetry leaves (a full turn; half a turn for the tray; one yaw for a body of
   revolution); for each, the translation puts the centroid of the model points that face the
   camera on the centroid of the segment.
2. **Refinement.** Point-to-plane ICP, scene points to model (so that occluded model parts
   pull nothing), over (x, y, yaw) for all hypotheses at once with shrinking inlier
   distances; correspondences come from the model's nearest-point grid.
3. **Render-and-compare.** Each refined hypothesis projects the model's camera-facing surface
   points into the depth image. A point whose depth agrees (within `match_tol`) is a match, a
   point where the camera sees *through* it (observed depth farther) is a violation, a point
   behind an observed surface is occluded (neutral: the hand or the object itself hides it),
   a point on a pixel without depth (a stereo hole) neutral too. With a noisy depth
   (`PoseParams.noise`) the tolerances grow to `noise_k` sigma. `fit` = matches / (non-occluded points), `coverage` = the
   segment's pixels that the model covers; score = fit x coverage. The wrong side of a mug
   handle puts handle points over free table (violations) and leaves the real handle's
   pixels uncovered, so it loses.
4. The best few are refined further on all segment points and re-scored; the winner is
   reported in its canonical symmetric equivalent (ObjectModel.canonical_rotation).

`track` refines a previous pose with 6-DoF point-to-plane ICP (no plane assumption: the
object may be in the hand) and scores it the same way. With a noisy depth its inlier distances
and render tolerances scale with the noise, its pairs are camera-facing, and a body of
revolution whose axis the points leave unconstrained is searched along it (`search_weak`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .models import ObjectModel


@dataclass(frozen=True)
class PoseParams:
    yaw_step_deg: float = 15.0
    coarse_points: int = 150        # scene points per hypothesis in the first ICP
    coarse_score_points: int = 2000 # model points per hypothesis in the first scoring
    coarse_thresholds: tuple = (0.03, 0.02, 0.015, 0.01, 0.008, 0.006)
    keep: int = 3                   # hypotheses carried into the fine stage
    fine_points: int = 1200
    fine_thresholds: tuple = (0.012, 0.008, 0.006, 0.005, 0.004, 0.004, 0.004, 0.004)
    track_thresholds: tuple = (0.03, 0.02, 0.012, 0.008, 0.006, 0.005, 0.004, 0.004)
    match_tol: float = 0.010        # m, render vs observed depth agreement
    violation_tol: float = 0.015    # m, observed farther than the model by more: violation
    damping: float = 1e-6
    seed: int = 0
    # depth noise at the object (m, one sigma; 0: exact depth): every distance tolerance above
    # is at least noise_k times this, so that a noisy stereo depth keeps its inliers
    noise: float = 0.0
    noise_k: float = 2.5
    # a best coarse score below this: nothing like the model is there; the fine stage is skipped
    min_score: float = 0.15
    visible_coarse_max: int = 4     # hypotheses up to which the coarse ICP pairs camera-facing points
    slide_radius: float = 0.15      # m: objects at least this large get the final slide search (`slide`)
    slide_step: float = 0.02        # m
    # tracking on a noisy depth: the search along a body of revolution's axis (`search_weak`)
    weak_ratio: float = 0.15        # eigenvalue below this x the largest: a weak direction
    weak_steps: int = 4             # grid steps each way
    weak_step: float = 0.004        # m, at least (and sigma, and weak_step_radius x radius)
    weak_step_radius: float = 0.05
    violation_weight: float = 3.0   # in that search a see-through point costs this many times its share


def scaled(thresholds, params: PoseParams) -> tuple:
    """ICP inlier distances no tighter than the depth noise allows (noise_k sigma)."""
    floor = params.noise_k * params.noise
    return tuple(max(t, floor) for t in thresholds)


@dataclass(frozen=True)
class View:
    """The observation pose estimation works on (one camera frame)."""

    depth: np.ndarray               # (h, w) float32 m, 0 = no return
    K: np.ndarray
    T_world_camera: np.ndarray

    @property
    def T_camera_world(self) -> np.ndarray:
        return np.linalg.inv(self.T_world_camera)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape


@dataclass
class Scores:
    score: np.ndarray               # (H,) fit x coverage
    fit: np.ndarray
    coverage: np.ndarray
    visible: np.ndarray             # (H,) non-occluded camera-facing model points
    violations: np.ndarray          # (H,) count
    depth_error: np.ndarray         # (H,) m, mean |render - observed| over matches


@dataclass
class PoseEstimate:
    T_world_object: np.ndarray      # 4x4, canonical among the symmetric equivalents
    score: float
    fit: float
    coverage: float
    visible: int
    depth_error: float
    inlier_rmse: float              # m, ICP point-to-plane residual over inliers
    hypotheses: int
    timing_ms: dict = field(default_factory=dict)


# --- planar (resting) ICP over many hypotheses ---------------------------------------------------

def _rot2(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)   # (H, 2, 2)


def planar_icp(model: ObjectModel, q: np.ndarray, states: np.ndarray, thresholds,
               camera: np.ndarray, damping: float = 1e-6,
               visible: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine (H, 3) states [x, y, yaw] (plane frame) so that scene points q (n, 3, plane
    frame) lie on the model. A pair counts only when its model normal faces the camera
    (`camera`: its centre in the plane frame): the camera cannot have seen a back face.

    `visible`: correspondences only among the model points that face the camera at each
    state (a KD-tree per state and iteration) instead of the nearest of all. With depth noise
    larger than half a wall (a cup's), a point of the outer wall that the noise put inside it
    is nearest to the inner wall, whose normal faces away: dropped, the remaining points all
    lie outside the wall and pull the model towards the camera, iteration after iteration.
    Returns states, inlier RMSE (H,) and inlier fraction (H,)."""
    states = np.array(states, dtype=np.float64)
    ray = q - camera
    H = len(states)
    rmse = np.full(H, np.inf)
    frac = np.zeros(H)
    n_points = len(q)
    qz = np.broadcast_to(q[None, :, 2], (H, n_points))
    # the camera-facing model points at each starting state (the fine stage moves by mm)
    fronts = _front_trees(model, states, camera) if visible else None
    for threshold in thresholds:
        c = np.cos(states[:, 2])[:, None]
        s = np.sin(states[:, 2])[:, None]
        rx = q[None, :, 0] - states[:, 0:1]                       # (H, n): q - t
        ry = q[None, :, 1] - states[:, 1:2]
        m = np.stack([c * rx + s * ry, -s * rx + c * ry, qz], axis=-1)   # R^T (q - t)
        if visible:
            idx = _visible_nearest(fronts, m, threshold)
        else:
            idx = model.nearest(m)
        ok = idx >= 0
        safe = np.where(ok, idx, 0)
        p = model.icp_points[safe]
        n = model.icp_normals[safe]
        d = m - p
        dist2 = (d * d).sum(axis=-1)
        r = (d * n).sum(axis=-1)
        nx = c * n[..., 0] - s * n[..., 1]                         # normals in the plane frame
        ny = s * n[..., 0] + c * n[..., 1]
        facing = nx * ray[None, :, 0] + ny * ray[None, :, 1] + n[..., 2] * ray[None, :, 2] < 0
        w = (ok & facing & (dist2 < threshold * threshold)).astype(np.float64)
        J = np.stack([nx, ny, -ry * nx + rx * ny], axis=-1)       # (H, n, 3)
        if model.yaw_period == 0.0:   # a body of revolution: its yaw is unobservable, hold it
            J[..., 2] = 0.0
        Jw = J * w[..., None]
        JtJ = Jw.transpose(0, 2, 1) @ J + damping * np.eye(3)
        Jtr = (Jw * r[..., None]).sum(axis=1)
        states += np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        count = w.sum(axis=1)
        rmse = np.sqrt((w * r * r).sum(axis=1) / np.maximum(count, 1))
        frac = count / n_points
    return states, rmse, frac


def _front_trees(model: ObjectModel, states: np.ndarray, camera: np.ndarray) -> list:
    """Per state: (indices of the ICP points whose normal faces the camera, their KD-tree)."""
    from scipy.spatial import cKDTree

    out = []
    pts, nrm = model.icp_points, model.icp_normals
    for x, y, yaw in states:
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        cam_model = R.T @ (camera - np.array([x, y, 0.0]))       # the camera in the model frame
        front = np.flatnonzero(((pts - cam_model) * nrm).sum(axis=1) < 0)
        out.append((front, cKDTree(pts[front]) if len(front) else None))
    return out


def _visible_nearest(fronts: list, m: np.ndarray, limit: float) -> np.ndarray:
    """(H, n) index of the nearest camera-facing ICP point to each model-frame point m (H, n, 3)
    of each state; -1 beyond 2 x limit."""
    out = np.full(m.shape[:2], -1, dtype=np.int64)
    for h, (front, tree) in enumerate(fronts):
        if tree is None:
            continue
        dist, local = tree.query(m[h], distance_upper_bound=2 * limit)
        hit = np.isfinite(dist)
        out[h, hit] = front[local[hit]]
    return out


def states_to_world(plane_frame: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(H, 4, 4) world poses of plane-frame states [x, y, yaw]."""
    H = len(states)
    T = np.tile(np.eye(4), (H, 1, 1))
    T[:, :2, :2] = _rot2(states[:, 2])
    T[:, 0, 3], T[:, 1, 3] = states[:, 0], states[:, 1]
    return plane_frame[None] @ T


# --- 6-DoF ICP (tracking) -------------------------------------------------------------------------

def _se3_exp(delta: np.ndarray) -> np.ndarray:
    v, w = delta[:3], delta[3:]
    angle = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if angle < 1e-9:
        R = np.eye(3) + K
    else:
        R = np.eye(3) + math.sin(angle) / angle * K + (1 - math.cos(angle)) / angle**2 * (K @ K)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, v
    return T


def icp_6dof(model: ObjectModel, q_world: np.ndarray, T: np.ndarray, thresholds,
             camera: np.ndarray, damping: float = 1e-6,
             visible: bool = False) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Point-to-plane ICP of world points onto the model from pose T (model in world); pairs
    with a model normal facing away from the camera (world centre `camera`) are ignored.
    Returns the pose, the inlier RMSE, the inlier fraction and the last iteration's normal
    matrix JᵀJ (6 x 6, translation then rotation, in the model frame: what the points constrain).

    `visible`: correspondences only among the model points that face the camera at the current
    pose (a KD-tree over them, rebuilt each iteration), as `planar_icp` does for a noisy depth:
    a point of a thin wall that the noise put behind it is paired with the wall's outer face,
    not dropped for the inner one. A body of revolution's spin about its axis is held
    (unobservable; its reported rotation is the canonical one anyway)."""
    T = np.array(T, dtype=np.float64)
    rmse, frac, JtJ = math.inf, 0.0, np.zeros((6, 6))
    for threshold in thresholds:
        m = (q_world - T[:3, 3]) @ T[:3, :3]
        if visible:
            idx = _visible_nearest(_front_trees_6dof(model, T, camera), m[None], threshold)[0]
        else:
            idx = model.nearest(m)
        ok = idx >= 0
        p = model.icp_points[np.where(ok, idx, 0)]
        n = model.icp_normals[np.where(ok, idx, 0)]
        d = m - p
        facing = ((q_world - camera) * (n @ T[:3, :3].T)).sum(axis=1) < 0
        w = ok & facing & (np.linalg.norm(d, axis=1) < threshold)
        if w.sum() < 6:
            return T, math.inf, 0.0, np.zeros((6, 6))
        r = (d * n).sum(axis=1)[w]
        J = np.hstack([n[w], np.cross(m[w], n[w])])
        if model.yaw_period == 0.0:
            J[:, 5] = 0.0
        JtJ = J.T @ J
        delta = np.linalg.solve(JtJ + damping * np.eye(6), J.T @ r)
        T = T @ _se3_exp(delta)
        rmse, frac = float(np.sqrt((r * r).mean())), float(w.mean())
    return T, rmse, frac, JtJ


def _front_trees_6dof(model: ObjectModel, T: np.ndarray, camera: np.ndarray) -> list:
    """[(indices of the ICP points facing the camera at pose T, their KD-tree)]."""
    from scipy.spatial import cKDTree

    cam_model = (camera - T[:3, 3]) @ T[:3, :3]
    front = np.flatnonzero(((model.icp_points - cam_model) * model.icp_normals).sum(axis=1) < 0)
    return [(front, cKDTree(model.icp_points[front]) if len(front) else None)]


# --- render and compare ----------------------------------------------------------------------------

def render_compare(model: ObjectModel, poses: np.ndarray, view: View, segment_pixels: np.ndarray,
                   params: PoseParams = PoseParams(), points: int | None = None) -> Scores:
    """Score (H, 4, 4) world poses of the model against the observed depth (see module doc);
    `points` uses only the first that many scoring points (they are a uniform sample in any
    prefix), for a coarse pass."""
    h, w = view.shape
    T = view.T_camera_world[None] @ poses                              # (H, 4, 4) object in camera
    model_points = model.points[:points]
    model_normals = model.normals[:points]
    Rt = T[:, :3, :3].transpose(0, 2, 1)
    P = model_points @ Rt + T[:, None, :3, 3]                          # (H, n, 3), matmul: BLAS
    N = model_normals @ Rt
    z = P[..., 2]
    front = ((N * P).sum(axis=-1) < 0) & (z > 1e-3)
    zs = np.where(front, z, 1.0)
    u = np.rint(P[..., 0] / zs * view.K[0, 0] + view.K[0, 2]).astype(np.int64)
    v = np.rint(P[..., 1] / zs * view.K[1, 1] + view.K[1, 2]).astype(np.int64)
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = np.where(inside, v * w + u, 0)
    observed = view.depth.reshape(-1)[flat].astype(np.float64)
    gap = observed - z                                                  # > 0: we see behind it
    match_tol = max(params.match_tol, params.noise_k * params.noise)
    violation_tol = max(params.violation_tol, (params.noise_k + 1.0) * params.noise)
    # no return (0): a stereo hole (occlusion, no texture, a removed depth edge) says nothing
    hole = observed <= 0
    violation = inside & ~hole & (gap > violation_tol)
    occluded = inside & ~hole & (gap < -match_tol)
    considered = inside & ~occluded & ~hole
    closeness = np.clip(1.0 - (gap / match_tol) ** 2, 0.0, 1.0) * (considered & ~violation)
    visible = considered.sum(axis=1)
    fit = closeness.sum(axis=1) / np.maximum(visible, 1)
    matched = closeness > 0
    depth_error = np.abs(gap * matched).sum(axis=1) / np.maximum(matched.sum(axis=1), 1)
    # coverage on a grid of k x k-pixel cells, k such that the model's scoring points put ~2 in
    # each (2 px for most objects at the head camera; a large tray's points are sparser)
    k = model.coverage_cell(float(np.median(T[:, 2, 3])), float(view.K[0, 0]))
    cw, ch = (w + k - 1) // k, (h + k - 1) // k
    cells = np.where(inside, (v // k) * cw + (u // k), -1)
    H = len(poses)
    hit = np.zeros((H, ch * cw + 1), dtype=bool)
    hit[np.repeat(np.arange(H), cells.shape[1]), cells.reshape(-1)] = True  # -1 -> last column
    hit[:, -1] = False
    sv, su = np.divmod(np.asarray(segment_pixels), w)
    seg_cells = np.unique((sv // k) * cw + (su // k))
    coverage = hit[:, seg_cells].mean(axis=1) if len(seg_cells) else np.zeros(H)
    return Scores(fit * coverage, fit, coverage, visible, violation.sum(axis=1), depth_error)


# --- the estimators -----------------------------------------------------------------------------

def _subsample(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= count:
        return points
    return points[rng.choice(len(points), count, replace=False)]


def _yaws(model: ObjectModel, step_deg: float) -> np.ndarray:
    if model.yaw_period == 0.0:
        return np.zeros(1)
    step = math.radians(step_deg)
    return np.arange(0.0, model.yaw_period - 1e-9, step)


def initial_states(model: ObjectModel, q: np.ndarray, camera_plane: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """(H, 3) [x, y, yaw]: the camera-facing model centroid on the segment centroid."""
    centre = q.mean(axis=0)
    view_dir = centre - camera_plane
    view_dir /= np.linalg.norm(view_dir)
    R = _rot2(yaws)                                                     # (H, 2, 2)
    sample = slice(0, 1000)
    pts = model.points[sample, :2] @ R.transpose(0, 2, 1)
    nrm = model.normals[sample, :2] @ R.transpose(0, 2, 1)
    facing = (nrm @ view_dir[:2] + model.normals[None, sample, 2] * view_dir[2]) < 0  # (H, N)
    counts = np.maximum(facing.sum(axis=1), 1)
    visible_centre = (pts * facing[..., None]).sum(axis=1) / counts[:, None]
    states = np.column_stack([centre[0] - visible_centre[:, 0], centre[1] - visible_centre[:, 1], yaws])
    return _with_offsets(model, q, states)


def _with_offsets(model: ObjectModel, q: np.ndarray, states: np.ndarray, step: float = 0.025,
                  limit: float = 0.12) -> np.ndarray:
    """More translation seeds where the segment is much smaller than the model (part of a
    large object hidden, e.g. a tray under a hand): the centroid guess can then be off by
    more than ICP's basin, so seeds are spread over the unseen length along each model axis."""
    size = np.ptp(model.points[:, :2], axis=0)
    out = []
    for x, y, yaw in states:
        c, s = math.cos(yaw), math.sin(yaw)
        local = q[:, :2] @ np.array([[c, -s], [s, c]])            # segment in the model's axes
        slack = np.clip(size - np.ptp(local, axis=0), 0.0, limit)
        axes = [np.arange(-d, d + 1e-9, step) if d >= step else np.zeros(1) for d in slack]
        for dx in axes[0]:
            for dy in axes[1]:
                out.append((x + c * dx - s * dy, y + s * dx + c * dy, yaw))
    return np.array(out)


def estimate_resting(model: ObjectModel, view: View, plane_frame: np.ndarray, points_world: np.ndarray,
                     pixels: np.ndarray, params: PoseParams = PoseParams()) -> PoseEstimate:
    """Pose of `model` resting on the plane (frame z = plane normal) from its segment."""
    import time

    timing = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng(params.seed)
    R_p, t_p = plane_frame[:3, :3], plane_frame[:3, 3]
    q = (points_world - t_p) @ R_p
    camera_plane = (view.T_world_camera[:3, 3] - t_p) @ R_p
    yaws = _yaws(model, params.yaw_step_deg)
    states = initial_states(model, q, camera_plane, yaws)
    hypotheses = len(states)
    # a large object seen in part (a tray under a hand) starts far from its true centre:
    # wide first correspondences let its far walls pull it into place
    coarse = tuple(max(t, f * model.radius) for t, f in
                   zip(params.coarse_thresholds, (0.45, 0.35, 0.25, 0.15, 0.0, 0.0, 0.0)))
    coarse = scaled(coarse + params.coarse_thresholds[len(coarse):], params)
    # camera-facing pairs in the coarse stage only where few hypotheses must all converge (a
    # body of revolution has one); many yaws are their own safeguard, and a KD-tree each costs
    states, _, _ = planar_icp(model, _subsample(q, params.coarse_points, rng), states,
                              coarse, camera_plane, params.damping,
                              visible=params.noise > 0 and len(states) <= params.visible_coarse_max)
    timing["hypotheses"] = (time.perf_counter() - t0) * 1e3

    t1 = time.perf_counter()
    scores = render_compare(model, states_to_world(plane_frame, states), view, pixels, params,
                            params.coarse_score_points)
    order = np.argsort(-scores.score)[: params.keep]
    timing["score"] = (time.perf_counter() - t1) * 1e3
    if scores.score[order[0]] < params.min_score:
        best = int(order[0])
        T = states_to_world(plane_frame, states[best:best + 1])[0]
        return PoseEstimate(T, float(scores.score[best]), float(scores.fit[best]), float(scores.coverage[best]),
                            int(scores.visible[best]), float(scores.depth_error[best]), math.inf, hypotheses, timing)

    t2 = time.perf_counter()
    fine_q = _subsample(q, params.fine_points, rng)
    states, rmse, _ = planar_icp(model, fine_q, states[order], scaled(params.fine_thresholds, params),
                                 camera_plane, params.damping, visible=params.noise > 0)
    poses = states_to_world(plane_frame, states)
    scores = render_compare(model, poses, view, pixels, params)
    best = int(np.argmax(scores.score))
    timing["refine"] = (time.perf_counter() - t2) * 1e3
    T = poses[best].copy()
    T[:3, :3] = model.canonical_rotation(T[:3, :3])
    return PoseEstimate(T, float(scores.score[best]), float(scores.fit[best]),
                        float(scores.coverage[best]), int(scores.visible[best]),
                        float(scores.depth_error[best]), float(rmse[best]), hypotheses, timing)


def slide(model: ObjectModel, view: View, plane_frame: np.ndarray, state: np.ndarray, pixels: np.ndarray,
          params: PoseParams = PoseParams()) -> np.ndarray:
    """A large flat object (a tray: its rim is most of what a noisy depth shows above the table)
    can settle a few centimetres along one of its axes, where ICP at noise-wide tolerances does
    not reach the real rim. The (1, 3) state shifted on a 5 x 5 grid of slide_step along the
    model's axes is scored by render-and-compare; the best is returned (the state itself unless
    a shift scores better)."""
    if model.radius < params.slide_radius:
        return state
    x, y, yaw = state[0]
    c, s = math.cos(yaw), math.sin(yaw)
    steps = [k * params.slide_step for k in (-2, -1, 0, 1, 2)]
    shifts = [(dx, dy) for dx in steps for dy in steps]                 # (0, 0) included
    states = np.array([[x + c * dx - s * dy, y + s * dx + c * dy, yaw] for dx, dy in shifts])
    scores = render_compare(model, states_to_world(plane_frame, states), view, pixels, params,
                            params.coarse_score_points)
    return states[int(np.argmax(scores.score))][None]


def weak_directions(JtJ: np.ndarray, ratio: float) -> np.ndarray:
    """(k, 3) unit translations (model frame) that the ICP's points constrain least: the
    eigenvectors of the translation's information with the rotation marginalised out (the
    Schur complement of JᵀJ) whose eigenvalue is below `ratio` x the largest (at most two)."""
    A_tt, A_tr, A_rr = JtJ[:3, :3], JtJ[:3, 3:], JtJ[3:, 3:]
    scale = max(float(np.trace(JtJ)), 1e-12)
    S = A_tt - A_tr @ np.linalg.solve(A_rr + 1e-6 * scale * np.eye(3), A_tr.T)
    values, vectors = np.linalg.eigh(S)
    weak = values < ratio * max(values[-1], 1e-12)
    weak[2] = False                                   # the strongest is never weak
    return vectors[:, weak].T


def search_weak(model: ObjectModel, view: View, T: np.ndarray, JtJ: np.ndarray, pixels: np.ndarray,
                params: PoseParams = PoseParams()) -> np.ndarray:
    """A noisy depth can leave a body of revolution's translation along its axis nearly
    unconstrained: only a cup's rim says where it is along it, and the noise scattered about
    the rim's edge pulls the model along the axis (1.6 cm on a frame of the twin's stereo
    depth). When the axis is among the ICP's weak directions (`weak_directions`), shifts of T
    along it (a grid of `weak_steps` each way, steps of max(`weak_step`, sigma,
    `weak_step_radius` x the footprint radius)) are scored by render-and-compare, each point
    that sees through the model (a violation) costing `violation_weight` times its share of
    the score: a model shifted past the rim puts its points over what lies behind the rim.
    The best is returned (T itself unless a shift scores better). Other objects are left as
    the ICP put them (on the scanner the search moved a right pose by 5-10 mm)."""
    if model.yaw_period != 0.0:
        return T
    axis = np.array([0.0, 0.0, 1.0])
    if not any(abs(d @ axis) > 0.9 for d in weak_directions(JtJ, params.weak_ratio)):
        return T
    step = max(params.weak_step, params.noise, params.weak_step_radius * model.radius)
    shifts = np.arange(-params.weak_steps, params.weak_steps + 1) * step        # along the axis
    poses = np.repeat(T[None], len(shifts), axis=0)
    poses[:, :3, 3] += shifts[:, None] * T[:3, 2]
    scores = render_compare(model, poses, view, pixels, params, params.coarse_score_points)
    criterion = scores.score - params.violation_weight * scores.violations / np.maximum(scores.visible, 1)
    return poses[int(np.argmax(criterion))]


def track(model: ObjectModel, view: View, T_last: np.ndarray, points_world: np.ndarray,
          pixels: np.ndarray, params: PoseParams = PoseParams()) -> PoseEstimate:
    """Refine the previous pose T_last with 6-DoF ICP on nearby points, then score it. With a
    noisy depth (`params.noise`) the inlier distances are at least `noise_k` sigma, the pairs
    are camera-facing (`icp_6dof`'s `visible`) and render-and-compare's tolerances scale."""
    import time

    t0 = time.perf_counter()
    rng = np.random.default_rng(params.seed)
    T, rmse, _, JtJ = icp_6dof(model, _subsample(points_world, params.fine_points, rng), T_last,
                               scaled(params.track_thresholds, params), view.T_world_camera[:3, 3], params.damping,
                               visible=params.noise > 0)
    if params.noise > 0 and np.isfinite(rmse):
        T = search_weak(model, view, T, JtJ, pixels, params)
    scores = render_compare(model, T[None], view, pixels, params)
    T = T.copy()
    T[:3, :3] = model.canonical_rotation(T[:3, :3])
    return PoseEstimate(T, float(scores.score[0]), float(scores.fit[0]), float(scores.coverage[0]),
                        int(scores.visible[0]), float(scores.depth_error[0]), rmse, 1,
                        {"track": (time.perf_counter() - t0) * 1e3})
