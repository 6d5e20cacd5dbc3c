"""The perception node: the core (core.py) on the bus.

- subscribes to the head camera (`camera(<config.camera>)`, binary CameraFrame) and keeps the
  latest frame, and to `robot/state` for the joint positions that place the robot's own body
  (its points are removed before segmentation);
- queryables `perception/locate` and `perception/pose`: JSON `{"object": "red cup"}` in (words:
  an instance, a kind, looks and a kind; `"instance": true` when they are one instance's name);
  `{"object", "position", "quaternion_xyzw", "frame": "world", "score", "confidence",
  "timing_ms", "mask", "box_xyxy", "camera", "frame_seq", "stamp"}` out (locate's mask carries
  the RLE); "object" in the reply is the instance found. `{"object": ..., "track": true}` on
  pose refines the last pose of that instance instead of searching again (falls back to a search
  when the track is lost);
- publishes every result on `perception/detection`;
- Rerun: the image with the mask and box, the segmented points and the CAD model at the pose.

Errors (reply_err JSON): `bad_request` (no "object"), `unknown_object` (with the known kinds),
`no_frame` (no camera frame received yet), `not_found` (the object is not in view), `ambiguous`
(the words fit two or more objects in view: `candidates` lists each one's instance, looks and
position, so that the user can say which).

Run: `python -m services.perception.node` (config section "perception", env OFA_PERCEPTION_*).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from shared import viz
from shared.bus import Request
from shared.config import load_config
from shared.errors import OfaError
from shared.geometry import matrix_to_quat
from shared.messages import CameraFrame, RobotState
from shared.requests import Field, parse_body
from shared.service import Service, main_for

from .core import Detection, Perception
from .robot import RobotMask


@dataclass
class PerceptionConfig:
    camera: str = "left"
    robot_filter: bool = True       # remove the robot's own points (needs robot/state)
    max_frame_age_s: float = 0.0    # > 0: refuse frames older than this (sim or wall stamp)
    visualise: bool = True


class NoFrame(OfaError):
    code = "no_frame"


class PerceptionNode(Service):
    name = "perception"

    def __init__(self, bus, config: PerceptionConfig | None = None):
        super().__init__(bus, config or load_config("perception", PerceptionConfig))
        self._lock = threading.Lock()
        self._frame: CameraFrame | None = None
        self._frame_received = 0.0
        self._joints: np.ndarray | None = None
        self._last: dict[str, tuple] = {}      # object -> (its last pose, the joints then, the frame's stamp)
        self.frames = 0
        self.queries = 0

    # --- lifecycle ------------------------------------------------------------------------------

    def setup(self) -> None:
        robot_mask = RobotMask() if self.config.robot_filter else None
        self.core = Perception(robot_mask=robot_mask)
        self.core.warm_up()
        if self.config.visualise:
            viz.init(self.name)
        self.detections = self.bus.publisher(self.keys.perception_detection, drop_when_congested=True)
        self.bus.subscribe(self.keys.camera(self.config.camera), self._on_frame, decode=CameraFrame, keep_last=1)
        self.bus.subscribe(self.keys.robot_state, self._on_robot_state, decode=RobotState, keep_last=1)
        self.bus.queryable(self.keys.perception_locate, self._on_locate)
        self.bus.queryable(self.keys.perception_pose, self._on_pose)

    def health_details(self) -> dict:
        with self._lock:
            seq = None if self._frame is None else int(self._frame.seq)
            joints = self._joints is not None
        return {"frames": self.frames, "last_frame_seq": seq, "robot_state": joints,
                "queries": self.queries, "viz_dropped": viz.dropped()}

    # --- inputs ---------------------------------------------------------------------------------

    def _on_frame(self, frame: CameraFrame, _key: str) -> None:
        with self._lock:
            self._frame = frame
            self._frame_received = time.monotonic()
            self.frames += 1

    def _on_robot_state(self, state: RobotState, _key: str) -> None:
        with self._lock:
            self._joints = np.array(state.position, dtype=np.float64)

    def _inputs(self) -> tuple[CameraFrame, np.ndarray | None]:
        with self._lock:
            frame, received, joints = self._frame, self._frame_received, self._joints
        if frame is None:
            raise NoFrame(f"no camera frame received yet on {self.keys.camera(self.config.camera)}",
                          key=self.keys.camera(self.config.camera))
        age = time.monotonic() - received
        if self.config.max_frame_age_s > 0 and age > self.config.max_frame_age_s:
            raise NoFrame(f"the last camera frame is {age:.1f} s old (limit {self.config.max_frame_age_s} s)",
                          age_s=round(age, 3))
        return frame, joints

    @staticmethod
    def _parse(request: Request, kind: str) -> dict:
        """``{"object": "red cup"}`` (``"instance": true``: the object is one instance's name; for
        ``pose``, ``"track": true`` to refine the last pose)."""
        fields = {"object": Field(str, required=True, check=lambda name: bool(name.strip()),
                                  expect='words naming a catalog object, e.g. {"object": "red cup"}'),
                  "instance": Field(bool, default=False)}
        if kind == "pose":
            fields["track"] = Field(bool, default=False)
        return parse_body(request.value, fields, f"perception/{kind}")

    # --- queries --------------------------------------------------------------------------------

    def _on_locate(self, request: Request) -> dict:
        return self._answer(request, "locate")

    def _on_pose(self, request: Request) -> dict:
        return self._answer(request, "pose")

    def _answer(self, request: Request, kind: str) -> dict:
        self.queries += 1
        body = self._parse(request, kind)
        words, instance = body["object"], bool(body["instance"])
        # UnknownObject before anything else
        names = [self.core.model(words).name] if instance else self.core.resolve(words)
        frame, joints = self._inputs()
        t0 = time.perf_counter()
        last = self._last.get(names[0]) if len(names) == 1 else None
        # a frame older than the last pose's: the sim was reset, and that pose is of another scene
        want_track = bool(body.get("track")) and last is not None and frame.stamp >= last[2]
        if want_track:
            T_last, joints_then, _ = last
            detection = self.core.track(frame, names[0], T_last, joints, joints_last=joints_then)
        elif kind == "locate":
            detection = self.core.locate(frame, words, joints, instance)
        else:
            detection = self.core.pose(frame, words, joints, instance)
        self._last[detection.object] = (detection.T_world_object, joints, float(frame.stamp))
        result = self._result(detection, frame, kind, rle=kind == "locate")
        if kind == "pose":
            result["tracked"] = want_track
        result["timing_ms"]["query"] = (time.perf_counter() - t0) * 1e3
        result["timing_ms"] = {k: round(float(v), 3) for k, v in result["timing_ms"].items()}
        self.detections.put({**result, "kind": kind})
        if self.config.visualise:
            self._visualise(detection, frame)
        return result

    @staticmethod
    def _result(detection: Detection, frame: CameraFrame, kind: str, rle: bool) -> dict:
        T = detection.T_world_object
        mask = detection.mask_summary()
        if not rle:
            mask.pop("rle")
        return {
            "object": detection.object,
            "position": [float(x) for x in T[:3, 3]],
            "quaternion_xyzw": [float(x) for x in matrix_to_quat(T[:3, :3])],
            "frame": "world",
            "score": float(detection.estimate.score),
            "confidence": float(detection.confidence),
            "box_xyxy": mask["box_xyxy"],
            "mask": mask,
            "camera": str(frame.camera),
            "frame_seq": int(frame.seq),
            "stamp": float(frame.stamp),
            "timing_ms": dict(detection.timing_ms),
        }

    # --- Rerun ----------------------------------------------------------------------------------

    def _visualise(self, detection: Detection, frame: CameraFrame) -> None:
        if not viz.enabled():
            return
        import rerun as rr

        from .models import object_model

        t = float(frame.stamp)
        base = f"perception/{frame.camera}"
        viz.log_data(f"{base}/image", rr.Image(np.asarray(frame.rgb)), sim_time=t)
        viz.log_data(f"{base}/image/mask", rr.SegmentationImage(detection.mask().astype(np.uint8)), sim_time=t)
        u0, v0, u1, v1 = detection.box
        viz.log_data(f"{base}/image/box", rr.Boxes2D(mins=[[u0, v0]], sizes=[[u1 - u0 + 1, v1 - v0 + 1]],
                                                     labels=[f"{detection.object} {detection.confidence:.2f}"]),
                     sim_time=t)
        v, u = np.divmod(detection.pixels, detection.width)
        z = np.asarray(frame.depth).reshape(-1)[detection.pixels].astype(np.float64)
        K, T_wc = np.asarray(frame.K), np.asarray(frame.T_world_camera)
        camera_points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
        points = camera_points @ T_wc[:3, :3].T + T_wc[:3, 3]
        viz.log_data(f"perception/points/{detection.object}", rr.Points3D(points, radii=0.002), sim_time=t)
        model = object_model(detection.object)
        T = detection.T_world_object
        vertices = model.obj.mesh.vertices @ T[:3, :3].T + T[:3, 3]
        viz.log_data(f"perception/model/{detection.object}",
                     rr.Mesh3D(vertex_positions=vertices, triangle_indices=model.obj.mesh.faces,
                               albedo_factor=list(model.obj.rgba)), sim_time=t)


def main() -> None:
    main_for(PerceptionNode)


if __name__ == "__main__":
    main()
