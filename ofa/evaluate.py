"""``ofa eval``: a policy's success rate in the twin, through the same path a user's query takes.

    ofa eval --policy CKPT --task grasp_cup --split in --episodes 20 --seed 0

brings the runtime up in lockstep with the checkpoint, and for every episode resets the scene
(seeded), sends the task to the supervisor (``supervisor/task``) and scores the episode with the
task's success detector on the sim's ground truth (sampled while the task runs; evaluation is
the one reader of ground truth). The supervisor's own verdict (from perception) is reported
beside it. Output: success rate with a 95 % Wilson interval, failures by stage, timings, as
JSON and Markdown, and a Rerun recording of each failed episode (``ofa.episode_recording``).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deploy.graph import EVALUATOR_IDENTITY, GRAPH
from ofa.runtime import lockstep_runtime
from services.policy.ablation import IMAGE_ABLATIONS, IMAGES_SEEN
from shared.errors import OfaError
from shared.objects.scenes import EVAL_SEED, TableLook, target_name, task_spec
from shared.success import SuccessDetector

log = logging.getLogger("ofa.eval")


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (sound at 0 and n successes too)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # rounding puts the bounds of 0 and n successes a hair past the rate: keep low <= p <= high
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


class GroundTruthWatcher:
    """Samples the target's true pose while a task runs and feeds the success detector."""

    def __init__(self, bus, task: str, period_s: float = 0.05, on_sample=None):
        self.bus, self.spec, self.period_s, self.on_sample = bus, task_spec(task), period_s, on_sample
        truth = bus.query(bus.keys.sim_ground_truth, timeout=10)
        # the scene as loaded, placements included (sim/scene and sim/reset do not show them)
        self.scene = truth.get("scene")
        self.object = target_name(truth, self.spec.object)         # the instance on the table
        rest = truth["objects"][self.object]
        self.rest_position = np.asarray(rest["position"], dtype=float)
        self.detector = SuccessDetector.for_task(task, rest["position"], rest["quaternion_xyzw"], self.object)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        self.sample()

    def sample(self):
        truth = self.bus.query(self.bus.keys.sim_ground_truth, timeout=10)
        obj = truth["objects"][self.object]
        if self.on_sample is not None:
            self.on_sample(truth["time"], obj["position"], obj["quaternion_xyzw"])
        return self.detector.update(truth["time"], obj["position"], obj["quaternion_xyzw"])

    def _run(self):
        while not self.stop.wait(self.period_s):
            try:
                self.sample()
            except OfaError:
                pass


RECORD_CHOICES = ("failures", "all", "none")


def wants_recording(record: str, success: bool) -> bool:
    return record == "all" or (record == "failures" and not success)


def evaluate(policy: Path, task: str, split: str = "in", episodes: int = 20, seed: int = EVAL_SEED,
             runs_root: Path = Path("runs"), progress: bool = True, selector: str | None = None,
             recordings: Path | None = None, record: str = "failures", table: dict | None = None,
             image_ablation: str = "none", sensor: str = "zed2", calibration: str = "drawn") -> dict:
    """``recordings``: the folder for the episodes' Rerun recordings (None: none are written);
    ``record``: which episodes get one (failures, all, none); ``table``: a table look every episode
    gets instead of its split's (``sim/reset``'s), the rest of each scene as its seed draws it;
    ``image_ablation``: grey or shuffle replaces the images the policy sees (services/policy/ablation.py)
    — shuffle first runs one unscored episode (seed ``seed + episodes``) to take images from;
    ``sensor`` (zed2 | ideal) and ``calibration`` (drawn | exact): the twin's head camera and
    calibration error (ideal and exact reproduce the revision-2 twin's perfect ones)."""
    from ofa.episode_recording import EpisodeRecorder

    check_arguments(policy, task, table, record, image_ablation)
    env = {"OFA_POLICY_CHECKPOINT": str(Path(policy).resolve()), "OFA_POLICY_IMAGE_ABLATION": image_ablation,
           "OFA_SIM_SENSOR": sensor, "OFA_SIM_CALIBRATION": calibration}
    if selector:
        env["OFA_POLICY_SELECTOR"] = selector
    records, t0 = [], time.monotonic()
    with lockstep_runtime(f"eval-{task}-{split}", runs_root, GRAPH, env=env, identity=EVALUATOR_IDENTITY) as launcher:
        bus = launcher.bus
        twin = bus.query(bus.keys.sim_scene, timeout=30).get("twin_revision")
        recorder = EpisodeRecorder(bus) if recordings is not None and record != "none" else None
        if image_ablation == "shuffle":   # the first run donates its images to the next
            donor = run_episode(bus, policy, task, split, seed + episodes, table=table)
            tqdm.write(f"  donor episode, seed {donor['seed']} (unscored): the shuffled images come from it, "
                       "then from each episode before", file=sys.stderr)
        for i in tqdm(range(episodes), desc=f"eval {task}/{split}", unit="ep", disable=not progress):
            episode = run_episode(bus, policy, task, split, seed + i, recorder, recordings, record, table)
            if image_ablation != "none" and episode["images"] not in (None, IMAGES_SEEN[image_ablation]):
                raise RuntimeError(f"seed {episode['seed']}: the policy saw {episode['images']} images, "
                                   f"not the {image_ablation} ablation's")
            records.append(episode)
            tqdm.write(f"  seed {episode['seed']}: {'success' if episode['success'] else 'FAILED'} "
                       f"(lifted at most {episode['peak_height'] * 100:.1f} cm, held at most "
                       f"{episode['longest_hold_s']:.1f} s, now {episode['lift_height'] * 100:.1f} cm"
                       + (f"; {episode['failed_stage']}: {episode['error']}" if not episode["success"] else "") + ")",
                       file=sys.stderr)   # stdout is the report's (ofa eval --json)
    return summarize(records, policy=str(policy), task=task, split=split, seed=seed, twin_revision=twin,
                     image_ablation=image_ablation, sensor=sensor, calibration=calibration,
                     seconds=time.monotonic() - t0, **({"table": table} if table is not None else {}))


def check_arguments(policy: Path, task: str, table: dict | None = None, record: str = "failures",
                    image_ablation: str = "none") -> None:
    """Raise ValueError (task, table, record, ablation) or CheckpointError (policy) for what would
    fail an evaluation: before the runtime comes up, not 20 s later."""
    from services.policy.checkpoint import read_checkpoint

    task_spec(task)
    read_checkpoint(policy, weights=False)
    if table is not None:
        TableLook.from_json(table)
    if record not in RECORD_CHOICES:
        raise ValueError(f"record must be one of {', '.join(RECORD_CHOICES)}, got {record!r}")
    if image_ablation not in IMAGE_ABLATIONS:
        raise ValueError(f"image ablation must be one of {', '.join(IMAGE_ABLATIONS)}, got {image_ablation!r}")


def run_episode(bus, policy, task: str, split: str, seed: int, recorder=None, recordings: Path | None = None,
                record: str = "failures", table: dict | None = None) -> dict:
    """One seeded episode: reset, the task through the supervisor, scored on the ground truth;
    recorded into ``recordings`` when ``record`` asks for it."""
    reset = {"task": task, "split": split, "seed": seed, **({"table": table} if table is not None else {})}
    bus.query(bus.keys.sim_reset, reset, timeout=30)
    bus.query(bus.keys.robot_hold, {}, timeout=10)
    started = time.monotonic()
    if recorder is not None:
        recorder.start()
    with GroundTruthWatcher(bus, task, on_sample=recorder.add_truth if recorder else None) as watcher:
        try:
            result = bus.query(bus.keys.supervisor_task, {"task": task, "timeout_s": 240}, timeout=300)
        except OfaError as exc:
            result = {"ok": False, "success": False, "error": exc.message, "stages": []}
    truth = watcher.detector.last
    estimate = (result.get("pose") or {}).get("position")
    pose_error_mm = None if estimate is None else round(   # the sim's depth is noise-free: ~0.05 mm
        1000 * float(np.linalg.norm(np.asarray(estimate) - watcher.rest_position)), 2)
    failed_stage = result.get("failed_stage") or ("VERIFY" if result.get("ok") and not truth.success else None)
    recording = None
    if recorder is not None:
        recorder.stop()
        if recordings is not None and wants_recording(record, truth.success):
            outcome = "success" if truth.success else f"FAILED at {failed_stage}: {result.get('error')}"
            try:
                recording = str(recorder.write(Path(recordings) / f"seed-{seed}.rrd", f"{task}-{split}-seed-{seed}",
                                               watcher.object, policy, outcome, truth))
            except OSError as exc:   # a full disk costs the recording, not the evaluation
                log.warning("could not write the recording of seed %d: %s", seed, exc)
    return {"seed": seed, "success": bool(truth.success), "supervisor_success": bool(result.get("success")),
            "failed_stage": None if truth.success else failed_stage, "error": None if truth.success else result.get("error"),
            "lift_height": round(truth.height, 4), "held_for_s": round(truth.held_for, 3),
            "peak_height": round(truth.peak_height, 4), "longest_hold_s": round(truth.longest_hold, 3),
            "stages": {s["name"]: s["ms"] for s in result.get("stages", [])},
            "pose_error_mm": pose_error_mm,   # perception's position against the truth at rest
            "wall_s": round(time.monotonic() - started, 2), "recording": recording,
            "images": (result.get("policy") or {}).get("images"),   # what the policy saw: camera or an ablation
            "scene": watcher.scene}   # what the episode faced: placements, table look, lighting


def summarize(records: list[dict], **meta) -> dict:
    n = len(records)
    k = sum(r["success"] for r in records)
    low, high = wilson_interval(k, n)
    by_stage: dict[str, int] = {}
    for r in records:
        if not r["success"]:
            by_stage[r["failed_stage"] or "unknown"] = by_stage.get(r["failed_stage"] or "unknown", 0) + 1
    stage_ms: dict[str, list] = {}
    for r in records:
        for name, ms in r["stages"].items():
            stage_ms.setdefault(name, []).append(ms)
    median = lambda xs: sorted(xs)[len(xs) // 2] if xs else None
    agree = sum(r["success"] == r["supervisor_success"] for r in records)
    pose_errors = [r["pose_error_mm"] for r in records if r.get("pose_error_mm") is not None]
    return {**meta, "episodes": n, "successes": k, "success_rate": k / n if n else 0.0, "ci95": [low, high],
            "failures_by_stage": by_stage, "stage_ms_median": {s: median(v) for s, v in stage_ms.items()},
            "verify_agreement": agree / n if n else None,
            "pose_error_mm": {"median": median(pose_errors), "max": max(pose_errors)} if pose_errors else None,
            "records": records}


def markdown(report: dict) -> str:
    low, high = report["ci95"]
    lines = [f"# ofa eval: {report['task']} ({report['split']} split)", "",
             f"policy `{report['policy']}`, {report['episodes']} episodes from seed {report['seed']}, lockstep sim "
             f"(twin revision {report.get('twin_revision') or '1 or unrecorded'}"
             + (f", sensor {report['sensor']}, calibration {report['calibration']}" if "sensor" in report else "") + ")"
             + (f"; every episode on one table: {table_look(report['table'])}" if report.get("table") else "")
             + (f"; **image ablation: {report['image_ablation']}** (the policy's images replaced)"
                if report.get("image_ablation", "none") != "none" else ""),
             "",
             f"**success {report['successes']}/{report['episodes']} = {100 * report['success_rate']:.0f} %** "
             f"(95 % CI {100 * low:.0f}–{100 * high:.0f} %); supervisor's verdict agrees with ground truth in "
             f"{100 * (report['verify_agreement'] or 0):.0f} % of episodes", ""]
    if report.get("pose_error_mm"):
        lines += [f"perception's object position against the truth: median {report['pose_error_mm']['median']} mm, "
                  f"worst {report['pose_error_mm']['max']} mm", ""]
    lines += ["| failed stage | episodes |", "|---|---|"]
    lines += [f"| {stage} | {count} |" for stage, count in sorted(report["failures_by_stage"].items())] or ["| – | 0 |"]
    lines += ["", "| stage | median ms |", "|---|---|"]
    lines += [f"| {s} | {ms:.0f} |" for s, ms in report["stage_ms_median"].items() if ms is not None]
    failed = [r for r in report["records"] if not r["success"]]
    if failed:
        looks = report["split"] == "background" and not report.get("table")   # else one table throughout
        lines += ["", "| failed seed | stage | why | pose error (mm) |" + (" table |" if looks else "")
                  + " Rerun recording |", "|---|---|---|---|" + ("---|" if looks else "") + "---|"]
        lines += [f"| {r['seed']} | {r['failed_stage']} | {(r.get('error') or '').replace('|', '/')} | "
                  f"{r['pose_error_mm'] if r.get('pose_error_mm') is not None else '–'} | "
                  + (f"{table_look((r.get('scene') or {}).get('table'))} | " if looks else "")
                  + f"{'`' + r['recording'] + '`' if r.get('recording') else '–'} |" for r in failed]
    return "\n".join(lines) + "\n"


def table_look(table: dict | None) -> str:
    """A table look in words, e.g. ``stripes, tint (0.97, 0.88, 0.89)``; – for none (reports from
    before the scene was recorded)."""
    if not table:
        return "–"
    return f"{table['texture'] or 'plain'}, tint ({', '.join(f'{c:.2f}' for c in table['rgba'][:3])})"


def recordings_dir(report: Path) -> Path:
    """Where the episodes' recordings of the report at ``report`` (no suffix) go."""
    return report.with_name(report.name + "-recordings")


def write_report(report: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    out.with_suffix(".md").write_text(markdown(report))
