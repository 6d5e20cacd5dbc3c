"""Tracking during a grasp (docs/perception.md, "Tracking"): ``python -m ofa.bench.tracking``.

The scripted demonstrator (``ofa.rollout.run_expert_episode``, T_m from the planner on
perception's estimate, as ``ofa collect`` runs it) grasps and lifts the task's object in the
twin. As the supervisor's VERIFY stage does, the object's pose is taken once at rest
(``Perception.pose``, the POSE stage) and then tracked every ``--period`` seconds of sim time
while the hand manipulates (``Perception.track`` from the last answer, with the joints of
that sighting, as the perception node keeps them). Each tracked pose is compared with the
truth and with the truth seen through the nominal camera (what the frame's camera pose allows
at best; the two differ by the head camera's drawn calibration error), and the task's success
detector is fed once with the tracked poses and once with the true ones at the same instants:
their verdicts agreeing is what ``ofa eval`` reports as ``verify_agreement``.

A sample counts as lost when track raised (``not_found``) or is more than ``--lost`` m off
the nominal-camera truth. Per sample: track's wall and CPU time (the process's, so the figure
is about what an idle core gives on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

DEFAULT_TASKS = ("grasp_cup", "hold_scanner", "catch_loopy", "lift_tray")


def measure_episode(task: str, seed: int, sensor: str, period_s: float = 0.33, split: str = "in",
                    lost_m: float = 0.02, perception=None, planner=None) -> dict:
    from ofa.bench.perception import pose_errors
    from ofa.rollout import run_expert_episode
    from services.perception.core import Perception
    from services.perception.robot import RobotMask
    from services.planner.core import Planner
    from services.sim.world import SimWorld
    from shared.errors import OfaError
    from shared.geometry import transform_from_pose
    from shared.messages import CameraFrame
    from shared.objects.scenes import make_scene
    from shared.success import SuccessDetector

    perception = perception or Perception(robot_mask=RobotMask())
    planner = planner or Planner()
    name = make_scene(task, split, seed).target.name
    world = SimWorld(sensor=sensor, calibration="drawn")
    state = {"last": None, "next": -1.0, "rest": None}
    samples = []

    def look():
        image = world.render_camera("left")
        frame = CameraFrame("left", 0, world.time, image.rgb, image.depth, image.K, image.T_world_camera)
        joints = world.joint_state()[0]
        gt = world.object_poses()[name]
        T_true = transform_from_pose(gt["position"], gt["quaternion_xyzw"])
        nominal, true = world.camera_poses("left")
        return frame, joints, T_true, nominal @ np.linalg.inv(true) @ T_true

    def on_step(k, step, robot):
        if state["last"] is None:        # the POSE stage, the object at rest
            frame, joints, T_true, _ = look()
            detection = perception.pose(frame, name, joints, instance=True)
            state["last"] = (detection.T_world_object, joints)
            state["rest"] = T_true
            return
        if step.segment == "arrive" or world.time < state["next"]:
            return
        state["next"] = world.time + period_s
        frame, joints, T_true, T_nominal = look()
        T_last, joints_last = state["last"]
        record = {"t": world.time, "segment": step.segment, "true_z": float(T_true[2, 3]),
                  "true": T_true, "estimate": None}
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            detection = perception.track(frame, name, T_last, joints, joints_last=joints_last)
        except OfaError as error:
            record.update(error=error.code)
        else:
            state["last"] = (detection.T_world_object, joints)
            T = detection.T_world_object
            truth = pose_errors(name, T, T_true)
            seen = pose_errors(name, T, T_nominal)
            record.update(estimate=T, translation=truth["translation"], nominal=seen["translation"],
                          add_s=seen["add_s"], diameter=truth["diameter"], dz=float(T[2, 3] - T_nominal[2, 3]),
                          fallback="track_lost" in detection.timing_ms, score=float(detection.estimate.score))
        record.update(wall_ms=(time.perf_counter() - w0) * 1e3, cpu_ms=(time.process_time() - c0) * 1e3)
        samples.append(record)

    try:
        result = run_expert_episode(world, task, seed, split, planner=planner, perception=perception, on_step=on_step)
    finally:
        world.close()
    rest = state["rest"]
    from shared.geometry import matrix_to_quat

    def verdict(poses):
        detector = SuccessDetector.for_task(task, rest[:3, 3].tolist(), matrix_to_quat(rest[:3, :3]).tolist(), name)
        status = None
        for t, T in poses:
            status = detector.update(t, T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist())
        return bool(status.success) if status is not None else False, (status.peak_height if status else 0.0)

    seen_ok, seen_peak = verdict([(s["t"], s["estimate"]) for s in samples if s["estimate"] is not None])
    true_ok, true_peak = verdict([(s["t"], s["true"]) for s in samples])
    tracked = [s for s in samples if s["estimate"] is not None]
    lost = [s for s in samples if s["estimate"] is None or s["nominal"] > lost_m]
    lifted = [s for s in tracked if s["true_z"] - rest[2, 3] > 0.02]
    return {
        "task": task, "seed": seed, "sensor": sensor, "object": name, "expert_success": bool(result["success"]),
        "samples": len(samples), "errors": sum(1 for s in samples if s["estimate"] is None),
        "lost": len(lost), "fallbacks": sum(1 for s in tracked if s["fallback"]),
        "translation_mm": [round(s["translation"] * 1e3, 1) for s in tracked],
        "nominal_mm": [round(s["nominal"] * 1e3, 1) for s in tracked],
        "lifted_nominal_mm": [round(s["nominal"] * 1e3, 1) for s in lifted],
        "dz_mm": [round(s["dz"] * 1e3, 1) for s in tracked],
        "wall_ms": [round(s["wall_ms"], 1) for s in samples], "cpu_ms": [round(s["cpu_ms"], 1) for s in samples],
        "verify_seen": seen_ok, "verify_true": true_ok, "peak_seen_cm": round(seen_peak * 100, 1),
        "peak_true_cm": round(true_peak * 100, 1),
    }


def summary(records: list[dict]) -> str:
    def stat(values, q):
        return f"{np.percentile(values, q):.1f}" if values else "-"

    lines = ["| task | sensor | episodes | samples | lost | fallbacks | error median / p95 (mm) | vs nominal median / p95 (mm) "
             "| lifted vs nominal median (mm) | verify agrees | track CPU median / p95 (ms) | wall median (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["task"], r["sensor"]) for r in records}, key=lambda k: (k[0], k[1]))
    for task, sensor in keys:
        rs = [r for r in records if r["task"] == task and r["sensor"] == sensor]
        cat = lambda key: [v for r in rs for v in r[key]]   # noqa: E731
        lines.append(
            f"| {task} | {sensor} | {len(rs)} | {sum(r['samples'] for r in rs)} | {sum(r['lost'] for r in rs)} "
            f"| {sum(r['fallbacks'] for r in rs)} | {stat(cat('translation_mm'), 50)} / {stat(cat('translation_mm'), 95)} "
            f"| {stat(cat('nominal_mm'), 50)} / {stat(cat('nominal_mm'), 95)} | {stat(cat('lifted_nominal_mm'), 50)} "
            f"| {sum(r['verify_seen'] == r['verify_true'] for r in rs)}/{len(rs)} "
            f"| {stat(cat('cpu_ms'), 50)} / {stat(cat('cpu_ms'), 95)} | {stat(cat('wall_ms'), 50)} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--sensors", default="zed2,ideal")
    parser.add_argument("--seeds", default="0", help="comma-separated episode seeds")
    parser.add_argument("--split", default="in")
    parser.add_argument("--period", type=float, default=0.33, help="s of sim time between tracked samples")
    parser.add_argument("--lost", type=float, default=0.02, help="m off the nominal-camera truth: lost")
    parser.add_argument("--json", help="write the per-episode records here")
    args = parser.parse_args(argv)
    from services.perception.core import Perception
    from services.perception.robot import RobotMask
    from services.planner.core import Planner

    perception, planner = Perception(robot_mask=RobotMask()), Planner()
    records = []
    for task in args.tasks.split(","):
        for sensor in args.sensors.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                try:
                    record = measure_episode(task, seed, sensor, args.period, args.split, args.lost, perception, planner)
                except ValueError as exc:     # the planner or the demonstrator could not start it
                    print(json.dumps({"task": task, "seed": seed, "sensor": sensor, "error": str(exc)}), flush=True)
                    continue
                records.append(record)
                print(json.dumps(record), flush=True)
    print(summary(records))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
