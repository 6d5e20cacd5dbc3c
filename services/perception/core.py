"""The perception core: locate the named object in an RGB-D frame and estimate its 6D pose.

Plain Python (no bus): `Perception.locate(frame, words)` and `Perception.pose(frame, words)`
take a camera frame (anything with rgb, depth, K, T_world_camera; `shared.messages.CameraFrame`
on the bus) and the words naming the object (an instance "cup_tall", a kind "cup", looks and a
kind "red cup": `Catalog.resolve`), locate each instance the words fit (`locate_instance`, one
CAD model), merge detections of one physical object (the most confident instance names it) and
return the one `Detection` (its `object` is the instance), or raise

- `UnknownObject` (code `unknown_object`) for words the catalog does not know, listing the
  known kinds;
- `ObjectNotFound` (code `not_found`) when no segment is the object with enough confidence;
- `AmbiguousObject` (code `ambiguous`) when the words fit two or more objects in view: its
  `candidates` (instance, looks, position, confidence) tell the user what to say instead.

Method (see docs/perception.md): tabletop segmentation (segmentation.py) with the robot's own
points removed (robot.py), candidate segments gated by the model's size, then for each of the
best few a model-based pose fit (pose.py) whose render-and-compare score, the colour and the
height agreement give a calibrated confidence (a logistic model fitted on benchmark scenes,
`confidence.json`). The best candidate above `min_confidence` is the answer; its mask is the
segment points that lie on the fitted model.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.errors import OfaError, RequestError
from shared.objects.catalog import UnknownObjectError, load_catalog

from .models import ObjectModel, colour_distance, object_model
from .pose import PoseEstimate, PoseParams, View, estimate_resting, planar_icp, render_compare, track
from .segmentation import Scene, SegmentationParams, segment

CONFIDENCE_PATH = Path(__file__).with_name("confidence.json")


class UnknownObject(RequestError):
    code = "unknown_object"


class ObjectNotFound(OfaError):
    code = "not_found"


class AmbiguousObject(OfaError):
    code = "ambiguous"


@dataclass(frozen=True)
class PerceptionParams:
    segmentation: SegmentationParams = SegmentationParams()
    pose: PoseParams = PoseParams()
    max_candidates: int = 3         # segments that get a full pose fit
    min_confidence: float = 0.5     # below: "not found"
    accept_confidence: float = 0.9  # a candidate this sure ends the search
    group_margin: float = 0.015     # m beyond the footprint radius that a segment may reach
    mask_distance: float = 0.01     # m: segment points this close to the fitted model are its mask
    # a segment whose colour is farther than this from the model's under any white balance is
    # not the object (the objects' own segments measure < 0.01 on both sensors; a different
    # colour, 0.05-0.5)
    max_colour_distance: float = 0.05
    same_object_distance: float = 0.04  # m: detections of two instances this close are one object


@dataclass
class Detection:
    """The located object: mask, box, confidence and the pose fitted while identifying it."""

    object: str
    confidence: float
    pixels: np.ndarray              # (n,) flat pixel indices of the mask
    width: int
    height: int
    estimate: PoseEstimate
    features: dict
    timing_ms: dict = field(default_factory=dict)
    candidates: int = 0

    @property
    def T_world_object(self) -> np.ndarray:
        return self.estimate.T_world_object

    @property
    def box(self) -> tuple[int, int, int, int]:
        """(u_min, v_min, u_max, v_max), inclusive pixel coordinates."""
        v, u = np.divmod(self.pixels, self.width)
        return int(u.min()), int(v.min()), int(u.max()), int(v.max())

    def mask(self) -> np.ndarray:
        out = np.zeros(self.width * self.height, dtype=bool)
        out[self.pixels] = True
        return out.reshape(self.height, self.width)

    def mask_summary(self) -> dict:
        """JSON: area, box, centroid and the mask as COCO-style uncompressed RLE (column-major
        run lengths, starting with a run of zeros)."""
        v, u = np.divmod(self.pixels, self.width)
        column_major = np.sort(u * self.height + v)
        counts, position = [], 0
        starts = np.flatnonzero(np.diff(column_major, prepend=-2) != 1)
        for start, end in zip(starts, np.append(starts[1:], len(column_major))):
            first = int(column_major[start])
            counts += [first - position, int(end - start)]
            position = first + int(end - start)
        counts.append(self.width * self.height - position)
        return {"area": int(len(self.pixels)), "box_xyxy": list(self.box),
                "centroid_uv": [float(u.mean()), float(v.mean())],
                "rle": {"size": [self.height, self.width], "counts": counts}}


def _logistic(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(min(x, 50.0), -50.0)))


def load_confidence_model(path: Path = CONFIDENCE_PATH) -> dict:
    return json.loads(path.read_text())


def confidence_of(features: dict, model: dict) -> float:
    """The calibrated probability that a candidate is the requested object."""
    z = model["bias"] + sum(w * features[name] for name, w in model["weights"].items())
    return _logistic(z)


class Perception:
    """Locate and pose objects of the catalog. Safe to share across threads: it keeps no
    per-frame state beyond a one-frame segmentation cache guarded by identity."""

    def __init__(self, params: PerceptionParams = PerceptionParams(), robot_mask=None,
                 confidence_model: dict | None = None):
        self.params = params
        self.robot_mask = robot_mask              # RobotMask or None (then joints are ignored)
        self.confidence_model = confidence_model or load_confidence_model()
        self.catalog = load_catalog()
        self._cache: tuple | None = None
        self._palm_kinematics = None
        self._palm_lock = threading.Lock()              # pinocchio's Data is not thread-safe

    # --- names --------------------------------------------------------------------------------

    def model(self, name: str) -> ObjectModel:
        """The model of a catalog object (name or alias); UnknownObject lists the known ones."""
        try:
            obj = self.catalog.get(str(name))
        except UnknownObjectError as error:
            raise UnknownObject(str(error), known=self.catalog.names()) from None
        return object_model(obj.name)

    def resolve(self, words: str) -> list[str]:
        """The instances the words fit (`Catalog.resolve`); UnknownObject lists the kinds."""
        try:
            return [o.name for o in self.catalog.resolve(str(words))]
        except UnknownObjectError as error:
            raise UnknownObject(str(error), known=self.catalog.kinds()) from None

    def warm_up(self, names=None) -> None:
        """Build the models (nearest-point grids) ahead of the first query."""
        for name in names or self.catalog.names("task"):
            object_model(name)

    # --- segmentation -------------------------------------------------------------------------

    def segment(self, frame, joints=None) -> Scene:
        key = (id(frame.depth), getattr(frame, "seq", None),
               None if joints is None else np.asarray(joints, dtype=np.float64).tobytes())
        cached = self._cache
        if cached is not None and cached[0] == key:
            return cached[1]
        mask = None
        if self.robot_mask is not None and joints is not None:
            mask = self.robot_mask.for_configuration(joints)
        scene = segment(np.asarray(frame.depth), np.asarray(frame.K), np.asarray(frame.T_world_camera),
                        mask, self.params.segmentation)
        self._cache = (key, scene)
        return scene

    # --- locate and pose ----------------------------------------------------------------------

    def locate(self, frame, words: str, joints=None, instance: bool = False) -> Detection:
        """The object the words name: each instance they fit is located with its model, and
        detections of one physical object (centres closer than `same_object_distance`) count
        once, as the most confident instance. One object: its detection; none: ObjectNotFound;
        more: AmbiguousObject listing them. `instance`: the words are one instance's name
        ("cup" is then that instance, not the kind)."""
        names = [self.model(words).name] if instance else self.resolve(words)
        if len(names) == 1:
            return self.locate_instance(frame, names[0], joints)
        t0 = time.perf_counter()
        found: list[Detection] = []
        misses = {}
        for name in names:
            try:
                found.append(self.locate_instance(frame, name, joints))
            except ObjectNotFound as error:
                misses[name] = error.details.get("best_confidence")
        objects: list[Detection] = []
        for detection in sorted(found, key=lambda d: -d.confidence):
            centre = detection.T_world_object[:2, 3]
            if all(np.linalg.norm(centre - o.T_world_object[:2, 3]) >= self.params.same_object_distance
                   for o in objects):
                objects.append(detection)
        if not objects:
            raise ObjectNotFound(f"no {words} is in view (looked for {', '.join(names)})", object=str(words),
                                 instances=names)
        if len(objects) > 1:
            candidates = [{"object": d.object, "looks": list(self.catalog.get(d.object).looks),
                           "position": [round(float(x), 3) for x in d.T_world_object[:3, 3]],
                           "confidence": round(float(d.confidence), 3)} for d in objects]
            listed = "; ".join(f"{c['object']} ({', '.join(c['looks'])}) at {c['position']}" for c in candidates)
            raise AmbiguousObject(f"{len(objects)} objects in view fit {words!r}: {listed}; say which "
                                  f"(e.g. the {' '.join(candidates[0]['looks'][:1])} one)",
                                  object=str(words), candidates=candidates)
        best = objects[0]
        best.timing_ms = {**best.timing_ms, "instances": (time.perf_counter() - t0) * 1e3}
        return best

    def locate_instance(self, frame, name: str, joints=None) -> Detection:
        """One catalog instance's mask, box, confidence (and the pose fitted on the way)."""
        model = self.model(name)
        t0 = time.perf_counter()
        scene = self.segment(frame, joints)
        timing = {f"segment_{k}": v for k, v in scene.timing_ms.items()}
        timing["segment"] = (time.perf_counter() - t0) * 1e3
        t1 = time.perf_counter()
        view = View(np.asarray(frame.depth), np.asarray(frame.K), np.asarray(frame.T_world_camera))
        candidates = self._candidates(model, scene, np.asarray(frame.rgb))
        best: Detection | None = None
        fitted = 0
        covered = np.zeros(scene.width * scene.height, dtype=bool)
        for seed in candidates:
            if fitted >= self.params.max_candidates:
                break
            if covered[seed.pixels].mean() > 0.5:   # a fragment of a group already fitted
                continue
            detection, group = self._fit(model, scene, view, frame, seed)
            fitted += 1
            if detection is None:
                continue
            if detection.confidence >= self.params.min_confidence:
                covered[group] = True
            if best is None or detection.confidence > best.confidence:
                best = detection
            if best.confidence >= self.params.accept_confidence:
                break
        timing["identify"] = (time.perf_counter() - t1) * 1e3
        timing["total"] = (time.perf_counter() - t0) * 1e3
        if best is None or best.confidence < self.params.min_confidence:
            details = {"object": model.name, "segments": len(scene.segments), "candidates": fitted}
            if best is not None:
                details["best_confidence"] = round(best.confidence, 4)
            raise ObjectNotFound(f"{model.name} is not in view: "
                                 + ("no segment on the table has its size" if best is None else
                                    f"the best candidate has confidence {best.confidence:.2f} "
                                    f"< {self.params.min_confidence}"), **details)
        best.timing_ms = {**timing, **{f"pose_{k}": v for k, v in best.estimate.timing_ms.items()}}
        best.candidates = fitted
        return best

    def locate_with_backend(self, frame, name: str, backend, joints=None) -> Detection:
        """Locate with a learned backend (backends.py): its mask proposals replace the
        geometric segments as seeds; the CAD-model fit and the confidence are the same."""
        from .segmentation import Segment

        model = self.model(name)
        t0 = time.perf_counter()
        scene = self.segment(frame, joints)
        proposals = backend.propose(np.asarray(frame.rgb), model.name, self.params.max_candidates)
        timing = {"segment": scene.timing_ms, "backend": (time.perf_counter() - t0) * 1e3}
        view = View(np.asarray(frame.depth), np.asarray(frame.K), np.asarray(frame.T_world_camera))
        best = None
        for proposal in proposals:
            pixels = np.flatnonzero(np.asarray(proposal.mask).reshape(-1) & scene.candidate)
            if len(pixels) < self.params.segmentation.min_points:
                continue
            local = scene.plane.to_plane(scene.points[pixels])
            seed = Segment(-1, pixels, scene.points[pixels], local[:, :2], local[:, 2])
            detection, _ = self._fit(model, scene, view, frame, seed)
            if detection is not None:
                detection.features["backend_score"] = proposal.score
                if best is None or detection.confidence > best.confidence:
                    best = detection
        if best is None or best.confidence < self.params.min_confidence:
            raise ObjectNotFound(f"{model.name} is not in view ({backend.name} backend: "
                                 f"{len(proposals)} proposals, none fits the model)", object=model.name)
        best.timing_ms = {"backend": timing["backend"], "total": (time.perf_counter() - t0) * 1e3}
        best.candidates = len(proposals)
        return best

    def pose(self, frame, words: str, joints=None, instance: bool = False) -> Detection:
        """The requested object's 6D pose (world): locate, whose identification already fits
        and refines the pose."""
        return self.locate(frame, words, joints, instance)

    def track(self, frame, name: str, T_last, joints=None, min_score: float = 0.5,
              joints_last=None) -> Detection:
        """Refine the last pose (4x4, world) at camera rate: 6-DoF ICP on the points near it,
        no plane assumption. When the object is not near its last pose any more, it is looked
        for in each hand: a grasped object travels with the palm, so the search starts from the
        last pose moved rigidly with each palm since then (`joints_last`, the joints when it was
        seen), then from the last pose put in front of each palm. Only then comes the full
        search on the table (`pose`), which fails for an object that is no longer on it.

        A noisy (stereo) depth is cleaned as the segmentation cleans it, but only in the window
        around each start (`_track_window`), and the fit's tolerances scale with its noise."""
        from .segmentation import measure_noise

        model = self.model(name)
        t0 = time.perf_counter()
        T_last = np.asarray(T_last, dtype=np.float64)
        raw_noise = measure_noise(np.asarray(frame.depth))    # a of the raw depth, whole frame
        for T_start in self._track_starts(model, T_last, joints, joints_last):
            detection = self._track_from(model, frame, T_start, joints, min_score, t0, raw_noise)
            if detection is not None:
                return detection
        detection = self.pose(frame, name, joints, instance=True)
        detection.timing_ms["track_lost"] = (time.perf_counter() - t0) * 1e3
        return detection

    def _track_starts(self, model: ObjectModel, T_last: np.ndarray, joints, joints_last=None) -> list[np.ndarray]:
        """The last pose; then, per palm, the last pose carried rigidly by the palm's motion
        since it was seen (a grasp keeps the object where the fingers hold it, e.g. pinched
        between finger tips); then the last pose put in front of each palm (a grasp that
        began after the last sighting)."""
        starts = [T_last]
        if joints is None:
            return starts
        palms = self._palm_poses(joints)
        if joints_last is not None:
            palms_then = self._palm_poses(joints_last)
            for side, palm in palms.items():
                starts.append(palm @ np.linalg.inv(palms_then[side]) @ T_last)
        centre = T_last[:3, :3] @ np.array([0.0, 0.0, model.height / 2]) + T_last[:3, 3]
        for palm in palms.values():
            held = palm[:3, 3] + palm[:3, 2] * (model.radius + 0.01)  # in front of the palm
            T = T_last.copy()
            T[:3, 3] += held - centre
            starts.append(T)
        return starts

    def _palm_poses(self, joints) -> dict[str, np.ndarray]:
        from shared.robot import description as d
        from shared.robot.kinematics import RobotKinematics

        with self._palm_lock:
            if self._palm_kinematics is None:
                self._palm_kinematics = RobotKinematics()  # its own pinocchio Data (the mask has one)
            return self._palm_kinematics.frame_poses(np.asarray(joints, dtype=np.float64),
                                                     [d.palm_frame(s) for s in d.SIDES])

    def _track_window(self, frame, centre: np.ndarray, reach: float, raw_noise: float):
        """(view, pixels, points, a) for the ball of radius `reach` about `centre` (world): the
        image window it projects into (all of the image when the camera is inside it), its
        pixels with depth (flat indices) and their world points, and the depth noise a of
        sigma = a z² (0: exact depth). A noisy depth (`raw_noise`, the raw frame's a, at least
        the segmentation's noise floor) is cleaned in the window only (`clean_depth`: the
        bilateral smoothing, flying pixels and isolated returns dropped); the view's depth is
        that window's, with no return elsewhere (neutral in render-and-compare)."""
        from .segmentation import clean_depth, measure_noise, pixel_points

        seg = self.params.segmentation
        depth = np.asarray(frame.depth)
        K, T_wc = np.asarray(frame.K), np.asarray(frame.T_world_camera)
        h, w = depth.shape
        c = (centre - T_wc[:3, 3]) @ T_wc[:3, :3]                    # in the camera
        pad = seg.smooth_px // 2 + 2                                 # the filters' reach
        if c[2] - reach <= 0.05:
            u0, v0, u1, v1 = 0, 0, w, h
        else:
            r = reach / (c[2] - reach)                                # tan of the ball's half angle, at least
            u, v = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
            ru, rv = K[0, 0] * r * (1 + abs(c[0] / c[2])) + pad, K[1, 1] * r * (1 + abs(c[1] / c[2])) + pad
            u0, u1 = int(max(math.floor(u - ru), 0)), int(min(math.ceil(u + ru) + 1, w))
            v0, v1 = int(max(math.floor(v - rv), 0)), int(min(math.ceil(v + rv) + 1, h))
            if u0 >= u1 or v0 >= v1:
                return None, np.zeros(0, np.int64), np.zeros((0, 3)), 0.0
        noise = 0.0
        if raw_noise >= seg.noise_floor:
            window, _ = clean_depth(depth[v0:v1, u0:u1], seg, noise=raw_noise)
            noise = measure_noise(window)
            if noise <= 0.0:          # too few pixels to measure: about what smoothing leaves
                noise = 0.5 * raw_noise
            noise = max(noise, seg.noise_floor)
            cleaned = np.zeros((h, w), dtype=np.float32)
            cleaned[v0:v1, u0:u1] = window
            depth = cleaned
        rows = np.arange(v0, v1)[:, None] * w + np.arange(u0, u1)[None, :]
        pixels = rows.reshape(-1)
        pixels = pixels[depth.reshape(-1)[pixels] > 0]
        return View(depth, K, T_wc), pixels, pixel_points(depth, K, T_wc, pixels), noise

    def _track_from(self, model, frame, T_start, joints, min_score, t0, raw_noise) -> Detection | None:
        reach = model.diameter / 2 + 0.03
        centre = T_start[:3, :3] @ np.array([0.0, 0.0, model.height / 2]) + T_start[:3, 3]
        view, pixels, points, noise = self._track_window(frame, centre, reach, raw_noise)
        near = np.linalg.norm(points - centre, axis=1) < reach
        pixels, points = pixels[near], points[near]
        if len(pixels) < self.params.segmentation.min_points:
            return None
        ranges = view.depth.reshape(-1)[pixels].astype(np.float64)
        sigma = float(noise * np.median(ranges) ** 2)
        if self.robot_mask is not None and joints is not None:
            keep = ~self.robot_mask.contains(joints, points)
            pixels, points = pixels[keep], points[keep]
        # drop the support surface under a resting object: points below its bottom face (and
        # within the depth noise of it)
        local_z = (points - T_start[:3, 3]) @ T_start[:3, 2]
        keep = local_z > max(self.params.segmentation.min_height, self.params.segmentation.noise_k * sigma)
        pixels, points = pixels[keep], points[keep]
        if len(pixels) < self.params.segmentation.min_points:
            return None
        pose_params = dataclasses.replace(self.params.pose, noise=sigma)
        estimate = track(model, view, T_start, points, pixels, pose_params)
        if estimate.score < min_score:
            return None
        on_model = self._on_model(model, estimate.T_world_object, points)
        mask = pixels[on_model] if on_model.any() else pixels
        features = {"score": estimate.score, "mode": "track", "noise_mm": sigma * 1e3}
        return Detection(model.name, estimate.score, mask, frame.depth.shape[1], frame.depth.shape[0], estimate,
                         features, {"track": (time.perf_counter() - t0) * 1e3})

    # --- internals ----------------------------------------------------------------------------

    def _candidates(self, model: ObjectModel, scene: Scene, rgb: np.ndarray) -> list:
        """Segments that could be (part of) the object, most likely first: size gates, then
        ranked by colour and height agreement (the confidence model's weights)."""
        H, r = model.height, model.radius
        weights = self.confidence_model["weights"]
        colours = rgb.reshape(-1, 3)
        out = []
        for seg in scene.segments:
            extent = np.ptp(seg.plane_xy, axis=0).max() if seg.size > 1 else 0.0
            if seg.top > 1.3 * H + 0.015 or extent > 2 * r + 0.03:
                continue
            if seg.bottom > 0.5 * H + 0.02:      # floats above the table: not resting on it
                continue
            colour = colour_distance(np.median(colours[seg.pixels].astype(np.float64), axis=0), model.chroma)
            if colour > self.params.max_colour_distance:
                continue
            prior = (weights["colour_distance"] * colour
                     + weights["height_error"] * abs(math.log(max(seg.top, 1e-3) / H))
                     + weights["log_points"] * math.log(seg.size))
            out.append((-prior, seg))
        out.sort(key=lambda item: item[0])
        return [seg for _, seg in out]

    def _group(self, model: ObjectModel, scene: Scene, centre_xy: np.ndarray, margin: float,
               yaw: float | None = None):
        """Candidate pixels on the object's footprint, not above the model: within a circle of
        the footprint radius (+margin) about a centre, or, once a pose is known (`yaw`), within
        the model's own outline at that pose grown by `margin` (so that a neighbour beside a
        long object stays out)."""
        index = np.flatnonzero(scene.candidate)
        local = scene.plane.to_plane(scene.points[index])
        keep = local[:, 2] < model.height + margin
        rel = local[:, :2] - centre_xy
        if yaw is None:
            keep &= np.linalg.norm(rel, axis=1) < model.radius + margin
        else:
            c, s = math.cos(yaw), math.sin(yaw)
            outline = model.obj.footprint @ np.array([[c, s], [-s, c]])      # rotated by yaw
            edges = np.roll(outline, -1, axis=0) - outline
            normals = np.column_stack([edges[:, 1], -edges[:, 0]])            # outward (CCW)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            offsets = (outline * normals).sum(axis=1)
            keep &= ((rel @ normals.T) <= offsets + margin).all(axis=1)
        return index[keep]

    def _on_model(self, model: ObjectModel, T: np.ndarray, points: np.ndarray) -> np.ndarray:
        m = (points - T[:3, 3]) @ T[:3, :3]
        idx = model.nearest(m)
        ok = idx >= 0
        d = np.linalg.norm(m - model.icp_points[np.where(ok, idx, 0)], axis=1)
        return ok & (d < self.params.mask_distance)

    def _fit(self, model: ObjectModel, scene: Scene, view: View, frame, seg):
        """(Detection or None, the group's pixels or None) for one seed segment."""
        params = self.params
        plane = scene.plane
        seed_centre = seg.plane_xy.mean(axis=0)
        pixels = self._group(model, scene, seed_centre, model.radius + params.group_margin)
        if len(pixels) < params.segmentation.min_points:
            return None, None
        # the cleaned depth the scene's points come from, and the depth noise at this range
        if scene.depth is not None:
            view = View(scene.depth, view.K, view.T_world_camera)
        sigma = float(scene.sigma(np.median(view.depth.reshape(-1)[pixels])))
        pose_params = dataclasses.replace(params.pose, noise=sigma)
        estimate = estimate_resting(model, view, plane.frame, scene.points[pixels], pixels, pose_params)
        if estimate.score < params.pose.min_score:   # nothing like the model here: no regrouping
            return None, pixels
        # regroup around the fitted origin (fragments cut apart by an occluder join here) and
        # refine once more on the regrouped points; a seed far from the object's centre (a
        # fragment of a large object) moves the group, and then the search runs again on it
        first_group = pixels
        for _ in range(2):
            t0 = time.perf_counter()
            T_plane = np.linalg.inv(plane.frame) @ estimate.T_world_object
            regrouped = self._group(model, scene, T_plane[:2, 3], params.group_margin,
                                    math.atan2(T_plane[1, 0], T_plane[0, 0]))
            if len(regrouped) < params.segmentation.min_points:
                return None, first_group
            if len(np.setdiff1d(regrouped, pixels, assume_unique=True)) < 0.2 * len(regrouped):
                pixels = regrouped
                break
            pixels = regrouped
            first_group = np.union1d(first_group, pixels)
            estimate = estimate_resting(model, view, plane.frame, scene.points[pixels], pixels, pose_params)
        q = plane.to_plane(scene.points[pixels])
        camera = plane.to_plane(view.T_world_camera[None, :3, 3])[0]
        state = np.array([[T_plane[0, 3], T_plane[1, 3], math.atan2(T_plane[1, 0], T_plane[0, 0])]])
        rng = np.random.default_rng(params.pose.seed)
        sample = q if len(q) <= params.pose.fine_points else q[rng.choice(len(q), params.pose.fine_points, replace=False)]
        from .pose import scaled, slide, states_to_world

        if sigma > 0:   # a tray may sit centimetres off along an axis: score shifted copies
            state = slide(model, view, plane.frame, state, pixels, pose_params)
        state, rmse, _ = planar_icp(model, sample, state, scaled(params.pose.fine_thresholds[-3:], pose_params),
                                    camera, params.pose.damping, visible=sigma > 0)
        T = states_to_world(plane.frame, state)[0]
        scores = render_compare(model, T[None], view, pixels, pose_params)
        T[:3, :3] = model.canonical_rotation(T[:3, :3])
        estimate = PoseEstimate(T, float(scores.score[0]), float(scores.fit[0]), float(scores.coverage[0]),
                                int(scores.visible[0]), float(scores.depth_error[0]), float(rmse[0]),
                                estimate.hypotheses,
                                {**estimate.timing_ms, "regroup": (time.perf_counter() - t0) * 1e3})
        on_model = self._on_model(model, T, scene.points[pixels])
        mask = pixels[on_model]
        if len(mask) < params.segmentation.min_points // 2:
            return None, np.union1d(first_group, pixels)
        rgb = np.asarray(frame.rgb).reshape(-1, 3)[mask].astype(np.float64) / 255.0
        colour = colour_distance(np.median(rgb, axis=0), model.chroma)   # under any white balance
        heights = plane.height(scene.points[mask])
        # the top face's height: its 98th percentile less what the depth noise adds to it
        top = float(np.percentile(heights, 98)) - sigma
        features = {
            "score": estimate.score, "fit": estimate.fit, "coverage": estimate.coverage,
            "colour_distance": colour,
            "height_error": abs(math.log(max(top, 1e-3) / model.height)),
            # the ICP residual beyond what the depth noise explains (a noisy depth's right fit
            # has a residual of about sigma; a wrong model's exceeds it)
            "misfit_mm": math.sqrt(max(estimate.inlier_rmse ** 2 - sigma ** 2, 0.0)) * 1e3,
            "log_points": math.log(len(mask)),
        }
        confidence = confidence_of(features, self.confidence_model)
        return (Detection(model.name, confidence, mask, scene.width, scene.height, estimate, features),
                np.union1d(first_group, pixels))
