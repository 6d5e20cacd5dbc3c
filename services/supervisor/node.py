"""The supervisor service: one task at a time, triggered by a Zenoh query.

``ofa/<robot>/supervisor/task`` takes ``{"instruction": "grasp the red cup"}`` or
``{"task": "grasp_cup"}`` (optional ``"timeout_s"``) and replies, when the task is over, with
``{"ok", "success", "task", "object" (the instance perception located for the instruction's
object words, or for the task's kind), "stages": [{"name", "ok", "ms", "detail"}], "error",
"recording"}``. A second request while a task runs gets a ``busy`` error; ``supervisor/abort``
stops the running task (the robot holds). Progress goes out on ``supervisor/status``.

Before any stage, the task must have a policy (``policy/tasks``, see :mod:`services.supervisor.core`):
a task with none fails at once, naming the commands that train one, and nothing moves.

VERIFY: while the policy manipulates, the supervisor samples the object's pose from perception
(tracking mode) and feeds the task's success detector (``shared.success``) with it — the same
detector evaluation uses on ground truth. The samples are of one scene only: a pose stamped
before the latest one seen (the sim's clock went back: it was reset) fails VERIFY with
``sim_reset`` rather than mixing poses of two scenes into one verdict.
"""

from __future__ import annotations

import os
import threading
import time

import rerun as rr

from services.supervisor.core import POLICY_CHECK_TIMEOUT_S, STAGES, Ports, TaskRunner, parse_request
from shared import viz
from shared.bus import Request
from shared.errors import OfaError, RequestError
from shared.objects.scenes import task_spec
from shared.observer import STAMP_RESOLUTION_S
from shared.requests import no_fields
from shared.service import Service, main_for
from shared.success import SuccessDetector

PIPELINE = ("perception", "planner", "robot", "policy")


class BusPorts:
    """The runtime, as the state machine sees it."""

    def __init__(self, node: "SupervisorNode"):
        self.node, self.bus, self.keys = node, node.bus, node.keys

    def alive(self) -> set[str]:
        return set(self.node.alive)

    def policy_tasks(self) -> dict:
        return self.bus.query(self.keys.policy_tasks, {}, timeout=POLICY_CHECK_TIMEOUT_S)

    def locate(self, obj: str) -> dict:
        return self.bus.query(self.keys.perception_locate, {"object": obj}, timeout=10.0)

    def pose(self, obj: str, track: bool = False) -> dict:
        # after LOCATE the object is the instance it found ("cup" then is that cup, not any cup)
        return self.bus.query(self.keys.perception_pose, {"object": obj, "track": track, "instance": True},
                              timeout=10.0)

    def pre_manipulation(self, obj: str, pose: dict, hands: list[str]) -> dict:
        request = {"object": obj, "position": pose["position"], "quaternion_xyzw": pose["quaternion_xyzw"],
                   "hands": hands}
        reply = self.bus.query(self.keys.planner_pre_manipulation, request, timeout=10.0)
        reachable = [c for c in reply["candidates"] if c.get("reachable")]
        if not reachable:
            reasons = "; ".join(f"{c.get('name')}: {c.get('reason')}" for c in reply["candidates"])
            raise OfaError(f"no reachable pre-manipulation pose ({reasons})", code="unreachable")
        self.node.log_pre_manipulation(reachable[0])
        return {**reply, "candidates": reachable}

    def plan(self, goal: dict):
        """To exactly the T_m the policy will be given; naming the object lets the planner put its
        model in the world instead of its camera voxels (which the hand must approach)."""
        pose = goal["pose"]
        request = {"palm": goal["pre_manipulation"]["poses"], "object": goal["object"],
                   "position": pose["position"], "quaternion_xyzw": pose["quaternion_xyzw"]}
        return self.bus.query(self.keys.planner_plan, request, timeout=20.0)

    def execute(self, trajectory, timeout_s: float) -> dict:
        return self.bus.query(self.keys.robot_execute, trajectory, timeout=timeout_s)

    def manipulate(self, request: dict, timeout_s: float) -> dict:
        return self.bus.query(self.keys.policy_run, request, timeout=timeout_s)

    def hold(self) -> None:
        self.bus.query(self.keys.robot_hold, {}, timeout=5.0)

    def abort_policy(self) -> None:
        self.bus.query(self.keys.policy_abort, {}, timeout=5.0)


class PoseSampler:
    """Samples the object's pose from perception in the background (verify's evidence).

    A pose stamped before the one before it means the sim's clock went back (a reset): the poses
    before it are of another scene, so they are dropped, and ``rewinds`` records (from, to)."""

    def __init__(self, ports: BusPorts, obj: str, period_s: float = 0.1):
        self.ports, self.obj, self.period_s = ports, obj, period_s
        self.samples: list[tuple[float, list, list]] = []
        self.failures: dict[str, int] = {}
        self.rewinds: list[tuple[float, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="pose-sampler", daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5.0)

    def _run(self):
        while not self.stop.wait(self.period_s):
            try:
                pose = self.ports.pose(self.obj, track=True)
            except OfaError as exc:  # e.g. hidden by the hand for a moment
                self.failures[exc.code] = self.failures.get(exc.code, 0) + 1
                continue
            self.add(float(pose.get("stamp", time.monotonic())), pose["position"], pose["quaternion_xyzw"])

    def add(self, stamp: float, position, quaternion_xyzw) -> None:
        """One pose; the same frame's pose again (the last one's stamp) is not a new observation."""
        latest = self.samples[-1][0] if self.samples else None
        if latest is not None and abs(stamp - latest) <= STAMP_RESOLUTION_S:
            return
        if latest is not None and stamp < latest:
            self.rewinds.append((latest, stamp))
            self.samples = []
        self.samples.append((stamp, position, quaternion_xyzw))


class SimWasReset(OfaError):
    code = "sim_reset"


def verify_from_samples(request, rest_pose: dict, samples: list, rewinds: list | tuple = ()) -> dict:
    """The success detector's verdict on the samples (stamp, position, quaternion) taken during
    the manipulation, in time order, from ``rest_pose`` (POSE's). Raises :class:`SimWasReset`
    when the sim's clock went back since that pose (``rewinds``, the sampler's, or a sample
    stamped before it): the task began in another scene than it ends in, and no verdict holds."""
    rest_t = rest_pose.get("stamp")
    samples = sorted(samples, key=lambda s: s[0])
    if rewinds:
        went_from, went_to = rewinds[0]
        raise SimWasReset(f"the sim was reset during the manipulation (its clock went back from {went_from:.3f} s "
                          f"to {went_to:.3f} s): the object's poses before and after are of different scenes",
                          from_s=went_from, to_s=went_to)
    if rest_t is not None and samples and samples[0][0] < float(rest_t) - STAMP_RESOLUTION_S:
        raise SimWasReset(f"the sim was reset after the object's pose was taken (at {float(rest_t):.3f} s; the "
                          f"manipulation's first look is at {samples[0][0]:.3f} s): the task cannot be judged",
                          from_s=float(rest_t), to_s=samples[0][0])
    detector = SuccessDetector.for_task(request.task.name, rest_pose["position"], rest_pose["quaternion_xyzw"],
                                        request.instance)
    status = None
    for t, position, quat in samples:
        status = detector.update(t, position, quat)
    if status is None:
        return {"success": False, "detail": "no pose of the object was observed during manipulation"}
    crit = request.task.success
    detail = (f"lifted at most {status.peak_height * 100:.1f} cm (need {crit.lift_height * 100:.0f}), held at most "
              f"{status.longest_hold:.1f} s (need {crit.hold_time:.1f}), {len(samples)} observations")
    return {"success": status.success, "detail": detail, **status.to_json()}


class SupervisorNode(Service):
    name = "supervisor"

    def setup(self) -> None:
        self.alive: set[str] = set()
        self.bus.watch_alive(self._on_alive)
        self.ports = BusPorts(self)
        self.runner: TaskRunner | None = None
        self.lock = threading.Lock()
        self.tasks_run = 0
        self.bus.queryable(self.keys.supervisor_task, self.on_task, workers=2)
        self.bus.queryable(self.keys.supervisor_abort, self.on_abort)
        viz.init(self.name)
        if viz.enabled():
            rr.send_blueprint(blueprint())

    def _on_alive(self, service: str, alive: bool) -> None:
        (self.alive.add if alive else self.alive.discard)(service)

    def health_details(self) -> dict:
        return {"busy": self.runner is not None, "tasks_run": self.tasks_run,
                "services_alive": sorted(self.alive)}

    def on_abort(self, req: Request) -> dict:
        no_fields(req.value, "supervisor/abort")
        runner = self.runner
        if runner is None:
            return {"ok": True, "aborted": False, "detail": "no task is running"}
        runner.abort()
        return {"ok": True, "aborted": True, "stage": runner.current}

    def on_task(self, req: Request) -> dict:
        request = parse_request(req.value)
        if not self.lock.acquire(blocking=False):
            raise RequestError(f"busy with {self.runner.request.task.name if self.runner else 'a task'}", code="busy")
        try:
            missing = [s for s in PIPELINE if s not in self.alive]
            if missing:
                raise RequestError(f"cannot start: {', '.join(missing)} not running", code="services_down",
                                   missing=missing)
            return self._run(request)
        finally:
            self.runner = None
            self.lock.release()

    def _run(self, request) -> dict:
        samples_box = {}

        def verify(req, pose, manip, ports):
            verdict = verify_from_samples(req, pose, samples_box.get("samples", []), samples_box.get("rewinds", ()))
            failures = samples_box.get("failures")
            if failures:
                verdict["detail"] += " (perception misses: " + ", ".join(f"{k} x{v}" for k, v in failures.items()) + ")"
            return verdict

        runner = TaskRunner(self.ports, request, progress=self._publish_progress, verify=verify)
        self.runner = runner
        original_manipulate = self.ports.manipulate

        def manipulate_and_sample(body, timeout_s):
            with PoseSampler(self.ports, request.object) as sampler:   # the instance LOCATE found
                result = original_manipulate(body, timeout_s)
                time.sleep(0.3)  # one more look after the last step
            samples_box["samples"] = sampler.samples
            samples_box["failures"] = sampler.failures
            samples_box["rewinds"] = sampler.rewinds
            return result

        self.ports.manipulate = manipulate_and_sample
        try:
            result = runner.run()
        finally:
            self.ports.manipulate = original_manipulate
        self.tasks_run += 1
        run_dir = os.environ.get("OFA_RUN_DIR")
        result["recording"] = os.path.join(run_dir, "recording.rrd") if run_dir and viz.enabled() else None
        return result

    def _publish_progress(self, stage: str, detail: str, elapsed: float) -> None:
        task = self.runner.request.task.name if self.runner else None
        self.bus.put(self.keys.supervisor_status, {"stage": stage, "detail": detail, "elapsed_s": round(elapsed, 3),
                                                   "task": task})
        level = "WARN" if stage in ("FAILED", "ABORTED") else "INFO"
        viz.log_data("supervisor/stages", rr.TextLog(f"{stage}: {detail}", level=level))
        self.log.info("%s %s", stage, detail)

    def log_pre_manipulation(self, candidate: dict) -> None:
        if not viz.enabled():
            return
        for side, pose in candidate["poses"].items():
            viz.log_data(f"world/pre_manipulation/{side}",
                         rr.Transform3D(translation=pose["position"], quaternion=rr.Quaternion(xyzw=pose["quaternion_xyzw"])))
            viz.log_data(f"world/pre_manipulation/{side}", rr.TransformAxes3D(0.08))


def blueprint():
    """How the viewer lays out a run: the 3-D world, the head camera with the mask, the policy's
    hand-focus input, and the stage log."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="world", origin="/"),
            rrb.Vertical(
                rrb.Spatial2DView(name="head camera: detection", origin="perception/left/image"),
                rrb.Spatial2DView(name="policy input (hand focus)", origin="policy/input"),
                rrb.TextLogView(name="stages", origin="supervisor"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


if __name__ == "__main__":
    main_for(SupervisorNode)
