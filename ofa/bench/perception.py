"""``ofa bench perception``: the perception core against the sim's ground truth.

Scenes of every task and split (``shared.objects.scenes.make_scene``) are loaded into a
PyBullet world with the robot standing at its initial pose (its arms and hands in view, as
live), settled for a moment, and rendered from the left head camera. For each scene the
perception core is asked to locate and pose the task's object; ground truth is the mesh-frame
pose the sim reports. Two more queries per scene must answer "not found": the same object
with it removed from the table, and another task's object that is not in the scene.

Each sensor runs the same scenes, side by side: "zed2" (twin revision 3: stereo depth with
holes, flying pixels and noise growing with range², RGB exposure, white balance and noise) and
"ideal" (a perfect render), both with the head camera's per-scene calibration error (or none,
``--exact-calibration``).

Metrics: ADD, ADD-S, symmetry-aware ADD (the minimum of ADD over the catalog's symmetry
rotations), success at 0.1 x diameter, translation and rotation error (rotation: the
smallest over the symmetry rotations), locate precision/recall, and latency per stage. Pose
errors are against the truth and against the truth seen through the nominal camera (the camera
pose the frame carries; the calibration error between the two is no perception's to remove).
"""

from __future__ import annotations

import json
import math
import platform
import statistics
import time
from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy.spatial import cKDTree

from services.sim.world import SimWorld
from shared.config import CAMERA_HZ, PHYSICS_HZ
from shared.geometry import rotation_angle, transform_from_pose
from shared.messages import CameraFrame
from shared.objects.catalog import load_catalog
from shared.objects.scenes import SPLITS, make_scene, task_spec, tasks
from shared.robot.description import initial_configuration

SETTLE_STEPS = PHYSICS_HZ // 4   # 0.25 s of physics: objects come to rest as they would on a real table


@dataclass
class Capture:
    """One rendered view with its ground truth."""

    frame: CameraFrame
    joints: np.ndarray              # the robot's canonical joint vector
    truth: dict                     # object name -> 4x4 mesh-frame pose in world
    task: str
    split: str
    seed: int
    target: str
    # object name -> the pose as the nominal camera sees it: where the object would be if the
    # camera were where the frame says (T_nominal inv(T_true) T). A perception that reads the
    # frame's T_world_camera cannot do better than this; truth - truth_nominal is the head
    # camera's calibration error at the object.
    truth_nominal: dict | None = None


class SimRig:
    """The sim service's own world (``services.sim.world.SimWorld``: the floor, the robot at its
    initial pose, the scene, the same renderer and head-camera sensor), so the benchmark sees
    what the service sees.

    ``sensor`` "zed2" (twin revision 3: stereo depth with holes, flying pixels and noise ∝ z²,
    RGB exposure, white balance and noise) or "ideal" (a perfect render); ``calibration``
    "drawn" (the head camera's true pose off the nominal one by a per-scene error) or "exact".
    The default, ideal and exact, is the twin of revisions 1-2."""

    def __init__(self, width: int = 640, height: int = 360, sensor: str = "ideal", calibration: str = "exact"):
        self.sensor, self.calibration = sensor, calibration
        self.world = SimWorld(camera_size=(width, height), sensor=sensor, calibration=calibration)
        self.q = initial_configuration()
        self._seq = 0

    def close(self):
        self.world.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def capture(self, task: str, split: str = "in", seed: int = 0, *, without: tuple = (),
                placement: dict | None = None, settle: int = SETTLE_STEPS) -> Capture:
        """Load the scene (leaving out the objects named in `without`), settle, render."""
        scene = make_scene(task, split, seed, placement)
        self.world.reset(scene, self.q)
        for name in without:
            p.removeBody(self.world.bodies.pop(name), physicsClientId=self.world.client)
        self.world.step(settle)
        truth = {name: transform_from_pose(pose["position"], pose["quaternion_xyzw"])
                 for name, pose in self.world.object_poses().items()}
        self._seq += 1
        image = self.world.render_camera("left", seq=self._seq)
        nominal, true = self.world.camera_poses("left")
        seen = nominal @ np.linalg.inv(true)
        truth_nominal = {name: seen @ T for name, T in truth.items()}
        frame = CameraFrame(camera="left", seq=self._seq, stamp=self._seq / CAMERA_HZ, rgb=image.rgb,
                            depth=image.depth, K=image.K.copy(), T_world_camera=image.T_world_camera.copy())
        return Capture(frame, self.world.joint_state()[0], truth, task, split, seed, scene.target.name,
                       truth_nominal)


# --- metrics ------------------------------------------------------------------------------------

def pose_errors(name: str, T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray | None = None) -> dict:
    """ADD, ADD-S, symmetry-aware ADD (m), translation (m) and rotation (deg) errors."""
    obj = load_catalog().get(name)
    if points is None:
        points = obj.sample_points(1000, seed=7)
    est = points @ T_est[:3, :3].T + T_est[:3, 3]
    true = points @ T_true[:3, :3].T + T_true[:3, 3]
    add = float(np.linalg.norm(est - true, axis=1).mean())
    add_s = float(cKDTree(est).query(true)[0].mean())
    rotations = obj.symmetry.rotations()
    add_sym, rot_err = math.inf, math.inf
    for S in rotations:
        R = T_true[:3, :3] @ S
        sym_true = points @ R.T + T_true[:3, 3]
        add_sym = min(add_sym, float(np.linalg.norm(est - sym_true, axis=1).mean()))
        rot_err = min(rot_err, math.degrees(rotation_angle(T_est[:3, :3], R)))
    if obj.symmetry.type == "continuous":  # only the axis is defined
        axis = np.asarray(obj.symmetry.axis)
        cos = float(np.clip((T_est[:3, :3] @ axis) @ (T_true[:3, :3] @ axis), -1, 1))
        rot_err = math.degrees(math.acos(cos))
    return {"add": add, "add_s": add_s, "add_sym": add_sym,
            "translation": float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])),
            "rotation_deg": rot_err, "diameter": obj.diameter}


# --- the benchmark --------------------------------------------------------------------------------

def _stats(values) -> dict:
    values = sorted(v for v in values if v is not None)
    if not values:
        return {"median": None, "p95": None, "mean": None}
    return {"median": statistics.median(values), "p95": values[int(0.95 * (len(values) - 1))],
            "mean": statistics.fmean(values)}


def _pose_query(perception):
    """pose(frame, name, joints) of one catalog instance: by name (instance=True) where the
    perception core resolves words to several instances, else its one-name call."""
    import inspect

    if "instance" in inspect.signature(perception.pose).parameters:
        return lambda frame, name, joints: perception.pose(frame, name, joints, instance=True)
    return perception.pose


def run_queries(scenes: int, seed: int, perception=None, width: int = 640, height: int = 360,
                progress=None, sensor: str = "zed2", calibration: str = "drawn",
                task_names=None, splits=None) -> list[dict]:
    """One record per query: every task x split x seed with the object present, the same
    scene with the object removed, and another kind's object. Pose errors against the truth
    and (``nominal_*``) against the truth seen through the nominal camera."""
    from services.perception.core import ObjectNotFound, Perception
    from services.perception.robot import RobotMask

    perception = perception or Perception(robot_mask=RobotMask())
    perception.warm_up()
    pose = _pose_query(perception)
    records = []
    with SimRig(width, height, sensor=sensor, calibration=calibration) as rig:
        for task in task_names or tasks():
            for split in splits or SPLITS:
                for s in range(seed, seed + scenes):
                    for query in ("present", "removed", "other"):
                        cap = rig.capture(task, split, s)
                        wanted = cap.target
                        if query == "removed":
                            cap = rig.capture(task, split, s, without=(cap.target,))
                        elif query == "other":   # another task's object, never in this scene
                            names = [t.object for t in tasks().values()]
                            here = [t.object for t in tasks().values()].index(task_spec(task).object)
                            wanted = names[(here + 1 + s) % len(names)]
                            if wanted == task_spec(task).object:
                                wanted = names[(here + 1) % len(names)]
                        record = {"task": task, "split": split, "seed": s, "object": wanted,
                                  "present": query == "present", "query": query, "sensor": sensor}
                        removed = query != "present"
                        t0, c0 = time.perf_counter(), time.process_time()
                        try:
                            det = pose(cap.frame, wanted, cap.joints)
                        except ObjectNotFound as error:
                            record.update(found=False, latency_ms=(time.perf_counter() - t0) * 1e3,
                                          cpu_ms=(time.process_time() - c0) * 1e3,
                                          best_confidence=error.details.get("best_confidence"))
                        else:
                            record.update(found=True, latency_ms=(time.perf_counter() - t0) * 1e3,
                                          cpu_ms=(time.process_time() - c0) * 1e3,
                                          confidence=det.confidence, features=det.features,
                                          timing_ms=det.timing_ms, candidates=det.candidates)
                            if not removed:
                                record.update(pose_errors(cap.target, det.T_world_object,
                                                          cap.truth[cap.target]))
                                nominal = pose_errors(cap.target, det.T_world_object,
                                                      cap.truth_nominal[cap.target])
                                record.update({f"nominal_{k}": nominal[k]
                                               for k in ("add", "add_s", "add_sym", "translation", "rotation_deg")})
                        if query == "present":   # the calibration error at the object
                            T, Tn = cap.truth[cap.target], cap.truth_nominal[cap.target]
                            record["calibration_mm"] = float(np.linalg.norm(T[:3, 3] - Tn[:3, 3]) * 1e3)
                        records.append(record)
                        if progress:
                            progress(record)
    return records


def summarise(records: list[dict]) -> dict:
    present = [r for r in records if r["present"]]
    absent = [r for r in records if not r["present"]]
    found = [r for r in present if r["found"]]
    # a detection is right when it is on the object (centre within half a diameter)
    correct = [r for r in found if r["translation"] < 0.5 * r["diameter"]]
    false_positives = [r for r in absent if r["found"]]
    detections = len(found) + len(false_positives)

    def rate(rows, key):
        return sum(1 for r in rows if r.get("found") and r[key] < 0.1 * r["diameter"]) / max(len(rows), 1)

    per_object = {}
    for name in sorted({r["object"] for r in present}):
        rows = [r for r in present if r["object"] == name]
        ok = [r for r in rows if r["found"]]
        per_object[name] = {
            "scenes": len(rows), "found": len(ok),
            "add_s_ok": rate(rows, "add_s"), "add_sym_ok": rate(rows, "add_sym"), "add_ok": rate(rows, "add"),
            "translation_mm": _stats([r["translation"] * 1e3 for r in ok]),
            "rotation_deg": _stats([r["rotation_deg"] for r in ok]),
            "latency_ms": _stats([r["latency_ms"] for r in rows]),
        }
    stages = sorted({k for r in found for k in r["timing_ms"]})
    per_split = {}
    for split in sorted({r["split"] for r in present}):
        rows = [r for r in present if r["split"] == split]
        per_split[split] = {"scenes": len(rows), "found": sum(1 for r in rows if r["found"]),
                            "add_s_ok": rate(rows, "add_s"), "nominal_add_s_ok": rate(rows, "nominal_add_s"),
                            "translation_mm": _stats([r["translation"] * 1e3 for r in rows if r["found"]]),
                            "nominal_translation_mm": _stats([r["nominal_translation"] * 1e3
                                                              for r in rows if r["found"]])}
    return {
        "queries": len(records), "present": len(present), "absent": len(absent),
        "add_s_ok": rate(present, "add_s"), "add_sym_ok": rate(present, "add_sym"),
        "add_ok": rate(present, "add"),
        "nominal_add_s_ok": rate(present, "nominal_add_s"),
        "translation_mm": _stats([r["translation"] * 1e3 for r in found]),
        "nominal_translation_mm": _stats([r["nominal_translation"] * 1e3 for r in found]),
        "calibration_mm": _stats([r.get("calibration_mm") for r in present]),
        "rotation_deg": _stats([r["rotation_deg"] for r in found]),
        "nominal_rotation_deg": _stats([r["nominal_rotation_deg"] for r in found]),
        "per_split": per_split,
        "locate": {"precision": len(correct) / max(detections, 1),
                   "recall": len(correct) / max(len(present), 1),
                   "false_positives": len(false_positives), "misses": len(present) - len(found)},
        "latency_ms": _stats([r["latency_ms"] for r in present]),
        "cpu_ms": _stats([r["cpu_ms"] for r in present]),
        "latency_absent_ms": _stats([r["latency_ms"] for r in absent]),
        "stages_ms": {k: _stats([r["timing_ms"].get(k) for r in found]) for k in stages},
        "per_object": per_object,
    }


def _fmt(value, digits=1, scale=1.0):
    return "–" if value is None else f"{value * scale:.{digits}f}"


# The goals on the twin's sensor (revision 3: zed2, drawn calibration), every task and split.
GOALS = {"add_s_ok": 0.95, "translation_median_mm": 5.0, "precision": 0.99, "recall": 0.99,
         "latency_median_ms": 150.0, "latency_p95_ms": 400.0}


def _rows(s: dict) -> dict:
    """The headline figures of one sensor's summary (name -> value)."""
    return {
        "ADD-S < 0.1d (%)": 100 * s["add_s_ok"],
        "ADD-S < 0.1d vs nominal-camera truth (%)": 100 * s["nominal_add_s_ok"],
        "symmetry-aware ADD < 0.1d (%)": 100 * s["add_sym_ok"],
        "plain ADD < 0.1d (%)": 100 * s["add_ok"],
        "translation error median (mm)": s["translation_mm"]["median"],
        "translation error mean / p95 (mm)": (s["translation_mm"]["mean"], s["translation_mm"]["p95"]),
        "translation error vs nominal-camera truth median (mm)": s["nominal_translation_mm"]["median"],
        "translation error vs nominal-camera truth mean / p95 (mm)": (s["nominal_translation_mm"]["mean"],
                                                                      s["nominal_translation_mm"]["p95"]),
        "calibration error at the object median / p95 (mm)": (s["calibration_mm"]["median"], s["calibration_mm"]["p95"]),
        "rotation error median / p95 (°)": (s["rotation_deg"]["median"], s["rotation_deg"]["p95"]),
        "locate precision": s["locate"]["precision"],
        "locate recall": s["locate"]["recall"],
        "false positives / absent queries": (s["locate"]["false_positives"], s["absent"]),
        "misses / present queries": (s["locate"]["misses"], s["present"]),
        "locate + pose latency median (ms)": s["latency_ms"]["median"],
        "locate + pose latency p95 (ms)": s["latency_ms"]["p95"],
        "not-found latency median (ms)": s["latency_absent_ms"]["median"],
        # the process's CPU time per query: what the latency is on an idle machine when the
        # shared one is loaded (OpenCV and BLAS threads may count twice)
        "locate + pose CPU time median / p95 (ms)": (s["cpu_ms"]["median"], s["cpu_ms"]["p95"]),
    }


_GOAL_TEXT = {"ADD-S < 0.1d (%)": "≥ 95 %", "translation error median (mm)": "≤ 5 mm",
              "locate precision": "≥ 0.99", "locate recall": "≥ 0.99",
              "locate + pose latency median (ms)": "≤ 150 ms", "locate + pose latency p95 (ms)": "≤ 400 ms"}


def _cell(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, tuple):
        return " / ".join(_cell(v) for v in value)
    if isinstance(value, int):
        return str(value)
    return f"{value:.3f}" if abs(value) <= 1.0 else f"{value:.2f}"


def _ratio(a, b) -> str:
    if isinstance(a, tuple) or isinstance(b, tuple) or a is None or b is None:
        return ""
    return f"×{b / a:.2f}" if a else ""


def report(summaries: dict, meta: dict) -> str:
    """Markdown: the headline figures of each sensor side by side with their ratio (second /
    first), then per split, per object and per stage for each sensor."""
    sensors = list(summaries)
    two = len(sensors) == 2
    lines = [
        f"# Perception benchmark: {meta['scenes']} scene(s) per task and split, seed {meta['seed']}, "
        f"{meta['width']}x{meta['height']}, sensors {', '.join(sensors)}, calibration {meta['calibration']}",
        "",
        f"Machine: {meta['machine']}, load average {meta['load']}. Robot at its initial pose in view; "
        "each scene queried with the object present, removed, and for another kind's object. "
        "\"Nominal-camera truth\" is the object's pose seen through the camera pose the frame carries "
        "(T_nominal inv(T_true) T_object): the best any perception reading the frame can do; the truth "
        "differs from it by the head camera's calibration error.",
        "",
    ]
    rows = {name: _rows(s) for name, s in summaries.items()}
    lines += ["| metric | " + " | ".join(sensors) + (" | ratio" if two else "") + " | goal |",
              "|---" * (len(sensors) + (3 if two else 2)) + "|"]
    for metric in rows[sensors[0]]:
        values = [rows[name][metric] for name in sensors]
        ratio = f" | {_ratio(values[0], values[1])}" if two else ""
        lines.append(f"| {metric} | " + " | ".join(_cell(v) for v in values) + f"{ratio} | {_GOAL_TEXT.get(metric, '')} |")
    for name, s in summaries.items():
        lines += ["", f"## {name}", "",
                  "| split | scenes | found | ADD-S ok | ADD-S ok (nominal) | transl. median (mm) | transl. median, nominal (mm) |",
                  "|---|---|---|---|---|---|---|"]
        for split, o in s["per_split"].items():
            lines.append(f"| {split} | {o['scenes']} | {o['found']} | {_fmt(o['add_s_ok'], 0, 100)} % | "
                         f"{_fmt(o['nominal_add_s_ok'], 0, 100)} % | {_fmt(o['translation_mm']['median'], 2)} | "
                         f"{_fmt(o['nominal_translation_mm']['median'], 2)} |")
        lines += ["", "| object | scenes | found | ADD-S ok | sym. ADD ok | ADD ok | transl. median (mm) | "
                      "rot. median (°) | latency median (ms) |", "|---|---|---|---|---|---|---|---|---|"]
        for obj, o in s["per_object"].items():
            lines.append(f"| {obj} | {o['scenes']} | {o['found']} | {_fmt(o['add_s_ok'], 0, 100)} % | "
                         f"{_fmt(o['add_sym_ok'], 0, 100)} % | {_fmt(o['add_ok'], 0, 100)} % | "
                         f"{_fmt(o['translation_mm']['median'], 2)} | {_fmt(o['rotation_deg']['median'], 2)} | "
                         f"{_fmt(o['latency_ms']['median'])} |")
        lines += ["", "| stage | median (ms) | p95 (ms) |", "|---|---|---|"]
        for stage, st in s["stages_ms"].items():
            lines.append(f"| {stage} | {_fmt(st['median'])} | {_fmt(st['p95'])} |")
    return "\n".join(lines) + "\n"


def bench_perception(scenes: int = 3, seed: int = 0, width: int = 640, height: int = 360,
                     sensors=("ideal", "zed2"), calibration: str = "drawn", task_names=None,
                     splits=None, progress=None, perception_params=None) -> dict:
    """Run the benchmark on each sensor (the same scenes and calibration error): `scenes`
    seeds (seed, seed+1, ...) of every task and split, each queried with its object present,
    removed and another kind's object. Returns the summary per sensor, the per-query records
    and a markdown report (`"report"`)."""
    import os

    t0 = time.perf_counter()
    records, summaries = [], {}
    perception = None
    if perception_params is not None:
        from services.perception.core import Perception
        from services.perception.robot import RobotMask

        perception = Perception(perception_params, robot_mask=RobotMask())
    for sensor in sensors:
        rows = run_queries(scenes, seed, perception, width=width, height=height, sensor=sensor,
                           calibration=calibration, task_names=task_names, splits=splits, progress=progress)
        records += rows
        summaries[sensor] = summarise(rows)
    meta = {"scenes": scenes, "seed": seed, "width": width, "height": height, "calibration": calibration,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "load": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
            "wall_s": time.perf_counter() - t0}
    text = report(summaries, meta) + f"\nWall time {meta['wall_s']:.0f} s.\n"
    return {"summary": summaries, "meta": meta, "records": records, "report": text}


def calibrate(records: list[dict], path=None) -> dict:
    """Refit the confidence model (logistic regression on the identification features) from
    benchmark records: positives are detections on the object, negatives detections of a
    removed object or off the object. Writes services/perception/confidence.json. The records
    should come from a run that reports every best candidate (``min_confidence`` 0, as
    ``--calibrate`` runs): otherwise the absent queries that the old model already rejected
    give no negatives."""
    from scipy.optimize import minimize

    from services.perception.core import CONFIDENCE_PATH

    rows = [r for r in records if r.get("found")]
    names = ["score", "colour_distance", "height_error", "misfit_mm", "log_points"]
    X = np.array([[r["features"][n] for n in names] for r in rows])
    y = np.array([1.0 if r["present"] and r["translation"] < 0.5 * r["diameter"] else 0.0 for r in rows])
    mean, std = X.mean(axis=0), X.std(axis=0) + 1e-9
    Z = (X - mean) / std

    def loss(w):
        z = Z @ w[1:] + w[0]
        return np.sum(np.logaddexp(0, z) - y * z) + 0.5 * np.sum(w[1:] ** 2)

    w = minimize(loss, np.zeros(len(names) + 1), method="BFGS").x
    weights = {n: float(w[i + 1] / std[i]) for i, n in enumerate(names)}
    bias = float(w[0] - sum(w[i + 1] * mean[i] / std[i] for i in range(len(names))))
    model = {"about": json.loads((path or CONFIDENCE_PATH).read_text())["about"],
             "bias": bias, "weights": weights, "fitted_on": {"positives": int(y.sum()), "negatives": int(len(y) - y.sum())}}
    (path or CONFIDENCE_PATH).write_text(json.dumps(model, indent=2) + "\n")
    return model


def main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m ofa.bench.perception", description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sensors", default="ideal,zed2",
                        help="comma-separated head-camera sensors, side by side (default ideal,zed2)")
    parser.add_argument("--exact-calibration", action="store_true",
                        help="no head-camera calibration error (default: drawn per scene)")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (default all)")
    parser.add_argument("--splits", default=None, help="comma-separated splits (default all)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--calibrate", action="store_true",
                        help="refit services/perception/confidence.json from these scenes (every sensor's)")
    args = parser.parse_args(argv)
    params = None
    if args.calibrate:   # every query's best candidate, however unlikely: the negatives
        import dataclasses

        from services.perception.core import PerceptionParams

        params = dataclasses.replace(PerceptionParams(), min_confidence=0.0)
    result = bench_perception(args.scenes, args.seed, sensors=tuple(args.sensors.split(",")),
                              calibration="exact" if args.exact_calibration else "drawn",
                              task_names=args.tasks.split(",") if args.tasks else None,
                              splits=args.splits.split(",") if args.splits else None,
                              perception_params=params)
    if args.calibrate:
        print(json.dumps(calibrate(result["records"]), indent=2))
        print("(figures of a run that accepts every candidate: rerun without --calibrate)")
        return 0
    print(json.dumps(result, indent=2, default=float) if args.json else result["report"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
