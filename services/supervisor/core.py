"""The task state machine: LOCATE → POSE → PRE_MANIPULATION → PLAN → MOVE → MANIPULATE → VERIFY.

Before the first stage, the policy service is asked which tasks it has a policy for
(``policy/tasks``): a task with none fails at once, as stage ``POLICY``, naming the task and the
commands that train one, before anything has moved (running another task's policy moves the
hand through the wrong manipulation). Whether the planned arrival runs depends on that policy:
one that starts from the initial pose (ACT) does the whole reach itself.

Pure core: every service call goes through a :class:`Ports` object (the node wires it to the
bus; tests may wire it to anything), so the sequencing, timeouts, retries, abort and failure
reporting are plain Python. Each stage runs in a worker thread while the caller's thread
watches three things: the stage's deadline, the abort flag, and the liveliness of the services
the stage needs — a service that dies mid-stage fails the task at once, naming the service and
the stage, instead of waiting out a timeout.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from services.policy.registry import no_policy_message
from shared.errors import OfaError, RequestError
from shared.objects.catalog import load_catalog
from shared.objects.scenes import TaskSpec, resolve_instruction, task_spec, tasks
from shared.requests import check_fields

RETRY_PAUSE_S = 0.5
# A killed service's queryable vanishes (the call fails with no_responder) a moment before its
# liveliness token is seen to drop; this long a grace lets the failure name the dead service.
DEATH_GRACE_S = 1.0
PEER_LOST_CODES = ("no_responder", "timeout")
# An aborted stage's call may still be on its way (an execute sent just before the abort reaches
# the robot after the hold): hold again until that call has ended, this many times at most.
HOLD_TRIES = 5
HOLD_SETTLE_S = 0.5
STAGES = ("LOCATE", "POSE", "PRE_MANIPULATION", "PLAN", "MOVE", "MANIPULATE", "VERIFY")
POLICY_CHECK = "POLICY"          # before the stages: does the task have a policy? (no motion yet)
POLICY_CHECK_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class StagePolicy:
    timeout_s: float
    retries: int
    needs: tuple[str, ...]          # services that must stay alive during the stage


STAGE_POLICIES: dict[str, StagePolicy] = {
    "LOCATE": StagePolicy(10.0, 2, ("perception",)),
    "POSE": StagePolicy(10.0, 1, ("perception",)),
    "PRE_MANIPULATION": StagePolicy(10.0, 0, ("planner",)),
    "PLAN": StagePolicy(20.0, 1, ("planner",)),
    "MOVE": StagePolicy(60.0, 0, ("robot",)),
    "MANIPULATE": StagePolicy(120.0, 0, ("policy", "robot")),
    "VERIFY": StagePolicy(20.0, 0, ("perception",)),
}


def _ended_within(future: Future, seconds: float) -> bool:
    try:
        future.exception(timeout=seconds)
    except TimeoutError:
        return False
    return True


class TaskFailed(OfaError):
    code = "task_failed"


class TaskAborted(OfaError):
    code = "aborted"


class Ports(Protocol):
    """What the state machine needs from the rest of the runtime."""

    def alive(self) -> set[str]: ...
    def policy_tasks(self) -> dict: ...                     # {task: {"checkpoint", "method", "start", …}}
    def locate(self, obj: str) -> dict: ...
    def pose(self, obj: str, track: bool = False) -> dict: ...
    def pre_manipulation(self, obj: str, pose: dict, hands: list[str]) -> dict: ...
    def plan(self, goal: dict) -> Any: ...                  # a JointTrajectory
    def execute(self, trajectory, timeout_s: float) -> dict: ...
    def manipulate(self, request: dict, timeout_s: float) -> dict: ...
    def hold(self) -> None: ...
    def abort_policy(self) -> None: ...


@dataclass
class TaskRequest:
    """``words``: what perception is asked to find ("red cup", "plush toy"; a task alone: its
    kind). ``instance``: the catalog instance perception found (LOCATE's reply "object"), which
    the later stages, the policy and VERIFY use."""

    task: TaskSpec
    timeout_s: float
    words: str = ""
    instance: str | None = None

    def __post_init__(self):
        self.words = self.words or self.task.kind

    @property
    def object(self) -> str:
        """The located instance; before LOCATE, the words to look for."""
        return self.instance or self.words


def parse_request(body: Any, default_timeout_s: float = 300.0) -> TaskRequest:
    """``{"instruction": "grasp the cup"}`` or ``{"task": "grasp_cup"}``, optional ``timeout_s``."""
    body = check_fields(body, ("instruction", "task", "timeout_s"), "supervisor/task")
    timeout = body.get("timeout_s", default_timeout_s)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= 3600:
        raise RequestError(f"timeout_s must be a number of seconds in (0, 3600], got {timeout!r}")
    if "task" in body:
        name = body["task"]
        if not isinstance(name, str) or name not in tasks():
            raise RequestError(f"unknown task {name!r}", code="unknown_task", known=sorted(tasks()))
        return TaskRequest(task_spec(name), float(timeout))   # any instance of its kind
    instruction = body.get("instruction")
    if not isinstance(instruction, str) or not instruction.strip():
        raise RequestError('the request needs {"instruction": "..."} or {"task": "..."}')
    if len(instruction) > 500:
        raise RequestError("the instruction is longer than 500 characters")
    try:
        spec, words = resolve_instruction(instruction)
        return TaskRequest(spec, float(timeout), words)
    except ValueError:
        catalog = load_catalog()
        known = [task_spec(t).kind for t in tasks()]
        raise RequestError(f"the instruction {instruction!r} names no known object", code="unknown_object",
                           known_objects=known,
                           aliases={k: list(catalog.kind_aliases.get(k, ())) for k in known},
                           instances={k: {o.name: list(o.looks) for o in catalog.instances(k)} for k in known},
                           instructions=[task_spec(t).instruction for t in sorted(tasks())]) from None


@dataclass
class StageRecord:
    name: str
    ok: bool
    ms: float
    detail: str = ""
    attempts: int = 1
    data: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"name": self.name, "ok": self.ok, "ms": round(self.ms, 1), "detail": self.detail,
                "attempts": self.attempts}


class TaskRunner:
    """Runs one task. ``progress(stage, detail, elapsed_s)`` is called as stages start and end.

    ``verify(request, pose, manip, ports)`` is the VERIFY stage: it judges from what perception
    saw whether the task succeeded and answers ``{"success": bool, "detail": str}`` (``pose``: the
    POSE stage's result, ``manip``: the policy's ``policy/run`` reply, which says how the run
    went, never whether the task succeeded). There is no default: only the caller knows what
    was observed."""

    def __init__(self, ports: Ports, request: TaskRequest, progress: Callable[[str, str, float], None] | None = None,
                 policies: dict[str, StagePolicy] | None = None, *, verify: Callable[..., dict],
                 plan_arrival: bool | None = None):
        self.ports = ports
        self.request = request
        self.progress = progress or (lambda *a: None)
        self.policies = policies or STAGE_POLICIES
        self.verify_fn = verify
        # False for end-to-end policies (the ACT baseline) that start from the initial pose:
        # no pre-manipulation pose, no planned arrival; the policy does the whole reach itself.
        # None: as the task's policy says (its "start").
        self.plan_arrival = plan_arrival
        self.abort_event = threading.Event()
        self.stages: list[StageRecord] = []
        self.t0 = time.monotonic()
        self.current: str | None = None
        self.in_flight: Future | None = None   # the running stage's call

    # ------------------------------------------------------------------ control
    def abort(self) -> None:
        self.abort_event.set()

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    # ------------------------------------------------------------------ the stages
    def run(self) -> dict:
        words, hands = self.request.words, list(self.request.task.hands)
        result = {"ok": False, "success": False, "task": self.request.task.name, "object": words, "error": None}
        started = False                 # a stage has begun: something may have moved
        try:
            policy = self.check_policy()
            result["policy"] = policy
            if self.plan_arrival is None:
                self.plan_arrival = policy.get("start") != "initial"
            started = True
            located = self.stage("LOCATE", lambda: self.ports.locate(words),
                                 describe=lambda r: f"found {r.get('object', words)} (confidence {r.get('confidence', r.get('score', 0)):.2f})")
            # from here on the instance perception found: its model for the pose, the planner, the policy
            obj = self.request.instance = self._instance(located)
            result["object"] = obj
            pose = self.stage("POSE", lambda: self.ports.pose(obj), describe=lambda r: f"score {r.get('score', 0):.2f}")
            result["pose"] = {k: pose[k] for k in ("position", "quaternion_xyzw", "score") if k in pose}
            target = None
            if self.plan_arrival:
                pm = self.stage("PRE_MANIPULATION", lambda: self.ports.pre_manipulation(obj, pose, hands),
                                describe=lambda r: f"candidate {r['candidates'][0].get('name', '?')} for {hands}")
                target = pm["candidates"][0]
                trajectory = self.stage("PLAN", lambda: self.ports.plan({"pre_manipulation": target, "object": obj,
                                                                         "pose": pose}),
                                        describe=lambda t: f"{t.duration:.2f} s trajectory, {len(t.time)} points")
                self.stage("MOVE", lambda: self.ports.execute(trajectory, self.policies["MOVE"].timeout_s),
                           describe=lambda r: f"arrived (error {r.get('final_error_rad', 0):.4f} rad)")
            manip = self.stage("MANIPULATE", lambda: self.ports.manipulate(
                {"task": self.request.task.name, "object": obj, "pre_manipulation": target},
                self.policies["MANIPULATE"].timeout_s), describe=lambda r: f"{r.get('steps', 0)} steps, {r.get('stopped', '')}")
            verdict = self.stage("VERIFY", lambda: self.verify(pose, manip), describe=lambda v: v.get("detail", ""))
            result.update(ok=True, success=bool(verdict.get("success")))
            if not result["success"]:
                result["error"] = f"verify: {verdict.get('detail', 'the task did not succeed')}"
        except TaskAborted as exc:
            result.update(error=exc.message, aborted=True)
            self._safe_hold(until_the_call_ends=True)
        except TaskFailed as exc:
            result.update(error=exc.message, failed_stage=exc.details.get("stage"), code=exc.code)
            if started:
                self._safe_hold()
        result["stages"] = [s.to_json() for s in self.stages]
        result["elapsed_s"] = round(self.elapsed(), 3)
        self.progress("DONE" if result["success"] else ("ABORTED" if result.get("aborted") else "FAILED"),
                      result.get("error") or "success", self.elapsed())
        return result

    def _instance(self, located: dict) -> str:
        """The instance LOCATE found: its reply's "object"; a reply without one, the instance the
        words name (the kind's default for a kind)."""
        name = located.get("object") if isinstance(located, dict) else None
        if isinstance(name, str) and name:
            return name
        return load_catalog().get(self.request.words).name

    def check_policy(self) -> dict:
        """The task's entry in the policy service's registry; no entry, or no policy service to
        ask, fails the task before any stage."""
        name, start = self.request.task.name, time.monotonic()
        self.progress(POLICY_CHECK, "started", self.elapsed())
        self._check_abort(POLICY_CHECK)
        if "policy" not in self.ports.alive():
            self._fail(POLICY_CHECK, start, f"the policy service is not running: cannot run {name} (ofa status)", 1)
        try:
            registry = self.ports.policy_tasks()
        except OfaError as exc:
            self._fail(POLICY_CHECK, start, f"the policy service did not say which tasks it has a policy for "
                                            f"({exc.message}, {exc.code})", 1)
        if not isinstance(registry, dict):
            self._fail(POLICY_CHECK, start, f"policy/tasks answered {type(registry).__name__}, not a mapping", 1)
        if name not in registry:
            self._fail(POLICY_CHECK, start, no_policy_message(name, registry), 1, code="no_policy")
        entry = registry[name]
        self.progress(POLICY_CHECK, f"{entry.get('method')} policy {entry.get('checkpoint')}", self.elapsed())
        return entry

    def verify(self, pose: dict, manip: dict) -> dict:
        return self.verify_fn(self.request, pose, manip, self.ports)

    def _safe_hold(self, until_the_call_ends: bool = False) -> None:
        """Hold the robot and stop the policy. After an abort the stage's call is to a live
        service and will end once the hold reaches it; a failed stage's call may never end."""
        for _ in range(HOLD_TRIES if until_the_call_ends else 1):
            try:
                if "robot" in self.ports.alive():
                    self.ports.hold()
                if "policy" in self.ports.alive():
                    self.ports.abort_policy()
            except Exception:
                pass  # the failure is already being reported; holding is best effort
            call = self.in_flight
            if call is None or _ended_within(call, HOLD_SETTLE_S):
                return

    def stage(self, name: str, fn: Callable[[], Any], describe: Callable[[Any], str] = lambda r: "") -> Any:
        """Run one stage with its timeout, retries, abort and liveliness checks."""
        policy = self.policies[name]
        self.current = name
        start = time.monotonic()
        self.progress(name, "started", self.elapsed())
        last_error = None
        for attempt in range(1, policy.retries + 2):
            self._check_abort(name)
            missing = [s for s in policy.needs if s not in self.ports.alive()]
            if missing:
                self._fail(name, start, f"{' and '.join(missing)} not running at {name}", attempt)
            try:
                value = self._run_watched(name, fn, policy)
            except _ServiceDied as exc:
                self._fail(name, start, f"the {exc.service} service died during {name}", attempt)
            except TaskAborted:
                self.stages.append(StageRecord(name, False, (time.monotonic() - start) * 1e3, "aborted", attempt))
                raise
            except OfaError as exc:
                last_error = exc
                if exc.code in PEER_LOST_CODES:
                    dead = self._await_death(policy.needs)
                    if dead:
                        self._fail(name, start, f"the {dead} service died during {name}", attempt)
                if exc.code in ("unknown_object", "ambiguous", "bad_request", "unsafe_command", "estopped", "no_policy",
                                "sim_reset"):
                    break  # retrying cannot help
                time.sleep(RETRY_PAUSE_S)  # e.g. a restarted service waiting for its first frame
                continue
            detail = describe(value) if value is not None else ""
            self.stages.append(StageRecord(name, True, (time.monotonic() - start) * 1e3, detail, attempt))
            self.progress(name, detail, self.elapsed())
            return value
        self._fail(name, start, f"{name} failed: {last_error.message} ({last_error.code})", attempt)

    def _run_watched(self, name: str, fn, policy: StagePolicy):
        future: Future = Future()

        def work():
            try:
                future.set_result(fn())
            except BaseException as exc:  # handed to the watching thread
                future.set_exception(exc)

        self.in_flight = future
        threading.Thread(target=work, name=f"stage:{name}", daemon=True).start()
        deadline = time.monotonic() + policy.timeout_s
        while True:
            try:
                return future.result(timeout=0.05)
            except TimeoutError:
                pass
            if self.abort_event.is_set():
                raise TaskAborted(f"aborted during {name}", stage=name)
            for service in policy.needs:
                if service not in self.ports.alive():
                    raise _ServiceDied(service)
            if time.monotonic() > deadline:
                raise OfaError(f"no result within {policy.timeout_s:g} s", code="stage_timeout")

    def _await_death(self, needs: tuple[str, ...]) -> str | None:
        """The first needed service found dead within DEATH_GRACE_S, or None."""
        deadline = time.monotonic() + DEATH_GRACE_S
        while True:
            missing = [s for s in needs if s not in self.ports.alive()]
            if missing or time.monotonic() > deadline:
                return missing[0] if missing else None
            time.sleep(0.02)

    def _check_abort(self, name: str) -> None:
        if self.abort_event.is_set():
            raise TaskAborted(f"aborted before {name}", stage=name)

    def _fail(self, name: str, start: float, message: str, attempts: int, code: str | None = None):
        self.stages.append(StageRecord(name, False, (time.monotonic() - start) * 1e3, message, attempts))
        self.progress(name, message, self.elapsed())
        raise TaskFailed(message, code=code, stage=name)


class _ServiceDied(Exception):
    def __init__(self, service: str):
        super().__init__(service)
        self.service = service
