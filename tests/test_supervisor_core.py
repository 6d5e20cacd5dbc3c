"""The task state machine on its own: request parsing, stage order, retries, timeouts, abort, and
a service dying mid-stage. The ports are a scripted stand-in for the runtime (the end-to-end
tests drive the real one); MANIPULATE answers what the policy service's ``policy/run`` answers,
and VERIFY judges as the supervisor node does, from the object poses perception saw while the
policy ran (``verify_from_samples``)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.policy.runner import RunResult
from services.supervisor.core import STAGES, StagePolicy, TaskRunner, parse_request
from services.supervisor.node import verify_from_samples
from shared.errors import NoResponder, OfaError, RequestError

FAST = {name: StagePolicy(2.0, 1, needs) for name, needs in
        [("LOCATE", ("perception",)), ("POSE", ("perception",)), ("PRE_MANIPULATION", ("planner",)),
         ("PLAN", ("planner",)), ("MOVE", ("robot",)), ("MANIPULATE", ("policy", "robot")), ("VERIFY", ())]}


class Trajectory:
    duration, time = 1.5, [0.0, 1.5]


REST = {"position": [0.5, -0.2, 0.75], "quaternion_xyzw": [0, 0, 0, 1]}
# policy/run's reply, as the policy service builds it: how the run went, never whether the task succeeded
POLICY_REPLY = {**RunResult(steps=90, chunks=5, stopped="horizon", inference_ms=[8.0], observation_ms=[3.0]).to_json(),
                "method": "ofa", "duration_s": 6.0}


def perception_saw(lift_m: float, hold_s: float = 3.0):
    """VERIFY as the supervisor node wires it: the task's success detector on the poses perception
    sampled during MANIPULATE, here the object ``lift_m`` above its POSE-stage pose for ``hold_s``."""
    def verify(request, pose, manip, ports):
        x, y, z = pose["position"]
        samples = [(float(t), [x, y, z + (lift_m if t >= 0.5 else 0.0)], pose["quaternion_xyzw"])
                   for t in np.arange(0.0, 0.5 + hold_s + 1e-9, 0.1)]
        return verify_from_samples(request, pose, samples)
    return verify


class ScriptedPorts:
    def __init__(self):
        self.services = {"perception", "planner", "robot", "policy"}
        self.calls, self.failures, self.delays, self.held = [], {}, {}, 0
        self.on_call = {}
        self.robot_mode, self.motion_stopped = "idle", None
        self.policies = {"grasp_cup": {"checkpoint": "services/policy/checkpoints/grasp_cup_ofa", "method": "ofa",
                                       "start": "pre_manipulation"}}

    def _call(self, name, value):
        self.calls.append(name)
        if name in self.on_call:
            self.on_call[name]()
        time.sleep(self.delays.get(name, 0.0))
        if self.failures.get(name):
            self.failures[name] -= 1
            raise OfaError(f"{name} failed on purpose", code="flaky")
        return value

    def alive(self):
        return set(self.services)

    def policy_tasks(self):
        return self._call("policy_tasks", self.policies)

    def locate(self, obj):
        return self._call("locate", {"confidence": 0.9})

    def pose(self, obj, track=False):
        return self._call("pose", {**REST, "score": 0.8})

    def pre_manipulation(self, obj, pose, hands):
        return self._call("pre_manipulation", {"candidates": [{"name": "side", "poses": {}}]})

    def plan(self, goal):
        return self._call("plan", Trajectory())

    def execute(self, trajectory, timeout_s):
        return self._call("execute", {"final_error_rad": 0.001})

    def manipulate(self, request, timeout_s):
        return self._call("manipulate", dict(POLICY_REPLY))

    def hold(self):
        self.held += 1
        self.robot_mode = "holding"
        if self.motion_stopped is not None:
            self.motion_stopped.set()

    def execute_on_a_robot(self, transit_s, duration_s):
        """``execute`` as the robot does it: the request reaches it ``transit_s`` after being
        sent, then the motion runs for ``duration_s`` unless a hold stops it."""
        def execute(trajectory, timeout_s):
            self.calls.append("execute")
            time.sleep(transit_s)
            self.motion_stopped, self.robot_mode = threading.Event(), "executing"
            if self.motion_stopped.wait(duration_s):
                raise OfaError("trajectory stopped: hold requested", code="execution_stopped")
            self.robot_mode = "idle"
            return {"final_error_rad": 0.001}
        self.execute = execute

    def abort_policy(self):
        pass


def run(ports, body=None, verify=None):
    progress = []
    runner = TaskRunner(ports, parse_request(body or {"task": "grasp_cup"}),
                        progress=lambda s, d, t: progress.append(s), policies=FAST,
                        verify=verify or perception_saw(0.08))
    return runner, runner.run(), progress


@pytest.mark.parametrize("text, task", [
    ("grasp the cup", "grasp_cup"), ("Pick up the MUG", "take_mug"), ("hold the barcode scanner", "hold_scanner"),
    ("lift the tray with both hands", "lift_tray"), ("please grasp the hand sanitizer", "grasp_sanitizer"),
])
def test_instructions_map_to_tasks(text, task):
    assert parse_request({"instruction": text}).task.name == task


@pytest.mark.parametrize("body, code, match", [
    ({"instruction": "grasp the vase"}, "unknown_object", "names no known object"),
    ({"task": "juggle"}, "unknown_task", "unknown task"),
    ({"instruction": 42}, "bad_request", "needs"),
    ({}, "bad_request", "needs"),
    ({"instruction": "x" * 600}, "bad_request", "longer than 500"),
    ({"task": "grasp_cup", "timeout_s": "soon"}, "bad_request", "timeout_s"),
    ({"task": "grasp_cup", "timeout_s": -1}, "bad_request", "timeout_s"),
    ({"task": "grasp_cup", "colour": "red"}, "bad_request", "unknown field 'colour'"),
    (["grasp the cup"], "bad_request", "JSON object"),
])
def test_bad_requests_are_rejected_clearly(body, code, match):
    with pytest.raises(RequestError, match=match) as err:
        parse_request(body)
    assert err.value.code == code
    if code == "unknown_object":
        assert "cup" in err.value.details["known_objects"] and err.value.details["instructions"]


def test_stages_run_in_order_and_success_comes_from_verify():
    ports = ScriptedPorts()
    _, result, progress = run(ports)
    assert [s["name"] for s in result["stages"]] == list(STAGES)
    assert result["ok"] and result["success"] and result["error"] is None
    assert ports.calls == ["policy_tasks", "locate", "pose", "pre_manipulation", "plan", "execute", "manipulate"]
    assert result["pose"] == {**REST, "score": 0.8}
    assert result["stages"][-1]["detail"].startswith("lifted at most 8.0 cm (need 5), held at most 3.0 s")
    assert progress[-1] == "DONE"


@pytest.mark.parametrize("lift_m, hold_s, why", [(0.0, 3.0, "lifted at most 0.0 cm"), (0.03, 3.0, "lifted at most 3.0 cm"),
                                                 (0.08, 1.0, "held at most 1.0 s (need 2.0)")])
def test_a_policy_run_that_ends_well_is_no_success_unless_perception_saw_the_lift(lift_m, hold_s, why):
    """The policy's reply says how its run went (ok, steps, stopped), never whether the object
    was lifted: the verdict is VERIFY's, from what perception saw."""
    assert POLICY_REPLY["ok"] and "success" not in POLICY_REPLY
    ports = ScriptedPorts()
    _, result, progress = run(ports, verify=perception_saw(lift_m, hold_s))
    assert result["ok"] and not result["success"] and result.get("failed_stage") is None
    assert result["error"].startswith("verify: ") and why in result["error"]
    assert [s["ok"] for s in result["stages"]] == [True] * len(STAGES)    # every stage ran; the task failed
    assert progress[-1] == "FAILED" and ports.held == 0


def test_an_end_to_end_policy_skips_the_planned_arrival():
    ports = ScriptedPorts()
    runner = TaskRunner(ports, parse_request({"task": "grasp_cup"}), policies=FAST, plan_arrival=False,
                        verify=perception_saw(0.08))
    result = runner.run()
    assert [s["name"] for s in result["stages"]] == ["LOCATE", "POSE", "MANIPULATE", "VERIFY"]
    assert ports.calls == ["policy_tasks", "locate", "pose", "manipulate"] and result["success"]


def test_a_policy_that_starts_from_the_initial_pose_skips_the_planned_arrival():
    ports = ScriptedPorts()
    ports.policies["grasp_cup"]["start"] = "initial"     # ACT: the policy does the whole reach
    _, result, _ = run(ports)
    assert ports.calls == ["policy_tasks", "locate", "pose", "manipulate"] and result["success"]
    assert result["policy"]["start"] == "initial"


def test_a_task_with_no_policy_fails_before_any_stage_naming_the_train_command():
    ports = ScriptedPorts()
    _, result, progress = run(ports, {"instruction": "pick up the mug"})
    assert not result["ok"] and result["failed_stage"] == "POLICY" and result["code"] == "no_policy"
    assert "no policy for task 'take_mug'" in result["error"] and "has one for grasp_cup" in result["error"]
    assert "ofa collect take_mug --episodes 33" in result["error"]
    assert "ofa train --data experiments/datasets/take_mug --method ofa" in result["error"]
    assert "ofa up --policy take_mug=" in result["error"]
    assert ports.calls == ["policy_tasks"] and ports.held == 0      # nothing moved, nothing to hold
    assert [s["name"] for s in result["stages"]] == ["POLICY"] and progress[-1] == "FAILED"


@pytest.mark.parametrize("break_it, message", [
    (lambda p: p.services.discard("policy"), "the policy service is not running"),
    (lambda p: p.failures.update(policy_tasks=1), "did not say which tasks it has a policy for"),
])
def test_no_policy_service_to_ask_fails_before_any_stage(break_it, message):
    ports = ScriptedPorts()
    break_it(ports)
    _, result, _ = run(ports)
    assert result["failed_stage"] == "POLICY" and message in result["error"]
    assert "locate" not in ports.calls and ports.held == 0


def test_a_flaky_stage_is_retried_then_fails_with_the_stage_named():
    ports = ScriptedPorts()
    ports.failures["locate"] = 1  # fails once, retried
    _, result, _ = run(ports)
    assert result["success"] and result["stages"][0]["attempts"] == 2
    ports = ScriptedPorts()
    ports.failures["plan"] = 5  # more than its retries
    _, result, progress = run(ports)
    assert not result["ok"] and result["failed_stage"] == "PLAN" and "plan failed on purpose" in result["error"]
    assert "execute" not in ports.calls and ports.held == 1 and progress[-1] == "FAILED"


def test_a_stage_that_hangs_times_out():
    ports = ScriptedPorts()
    ports.delays["execute"] = 5.0
    t0 = time.monotonic()
    _, result, _ = run(ports)
    assert result["failed_stage"] == "MOVE" and "no result within 2 s" in result["error"]
    assert result["stages"][-1]["attempts"] == 2
    assert time.monotonic() - t0 < 9.0  # two 2 s attempts, not two 5 s waits


def test_a_service_dying_mid_stage_fails_at_once_naming_service_and_stage():
    ports = ScriptedPorts()
    ports.delays["manipulate"] = 10.0
    ports.on_call["manipulate"] = lambda: threading.Timer(0.3, lambda: ports.services.discard("policy")).start()
    t0 = time.monotonic()
    _, result, _ = run(ports)
    assert result["failed_stage"] == "MANIPULATE" and "the policy service died during MANIPULATE" in result["error"]
    assert time.monotonic() - t0 < 2.0 and ports.held == 1


def test_a_call_failing_because_its_service_was_killed_names_the_dead_service():
    # A killed service's queryable goes before its liveliness token: the call fails with
    # no_responder first, the death is seen a little later, and the error must name the death.
    ports = ScriptedPorts()

    def killed():
        threading.Timer(0.3, lambda: ports.services.discard("policy")).start()
        raise NoResponder("no service answers ofa/sim0/policy/run")

    ports.on_call["manipulate"] = killed
    _, result, _ = run(ports)
    assert result["failed_stage"] == "MANIPULATE" and "the policy service died during MANIPULATE" in result["error"]


def test_missing_service_before_a_stage():
    ports = ScriptedPorts()
    ports.services.discard("planner")
    _, result, _ = run(ports)
    assert result["failed_stage"] == "PRE_MANIPULATION" and "planner not running at PRE_MANIPULATION" in result["error"]


def test_abort_mid_task_holds_the_robot():
    ports = ScriptedPorts()
    ports.execute_on_a_robot(transit_s=0.0, duration_s=3.0)
    runner = TaskRunner(ports, parse_request({"task": "grasp_cup"}), policies=FAST, verify=perception_saw(0.08))
    threading.Timer(0.3, runner.abort).start()
    result = runner.run()
    assert result.get("aborted") and "aborted during MOVE" in result["error"] and ports.held == 1
    assert "manipulate" not in ports.calls and ports.robot_mode == "holding"


def test_an_abort_overtaking_the_execute_request_still_leaves_the_robot_holding():
    """The abort's hold reaches the robot before the trajectory does: the supervisor holds
    again once the trajectory has started, rather than leaving the robot moving."""
    ports = ScriptedPorts()
    ports.execute_on_a_robot(transit_s=0.7, duration_s=3.0)
    runner = TaskRunner(ports, parse_request({"task": "grasp_cup"}), policies=FAST, verify=perception_saw(0.08))
    ports.on_call["plan"] = lambda: threading.Timer(0.1, runner.abort).start()
    result = runner.run()
    time.sleep(1.0)  # long past the trajectory's arrival
    assert result.get("aborted") and "aborted during MOVE" in result["error"]
    assert ports.robot_mode == "holding" and ports.held >= 2


class InstancePorts(ScriptedPorts):
    """Perception finds the instance the words fit (a tall red cup) and says which; every later
    call records the object it was asked about."""

    def __init__(self):
        super().__init__()
        self.asked = []

    def locate(self, obj):
        self.asked.append(("locate", obj))
        return self._call("locate", {"object": "cup_tall", "confidence": 0.9})

    def pose(self, obj, track=False):
        self.asked.append(("pose", obj))
        return super().pose(obj, track)

    def pre_manipulation(self, obj, pose, hands):
        self.asked.append(("pre_manipulation", obj))
        return super().pre_manipulation(obj, pose, hands)

    def plan(self, goal):
        self.asked.append(("plan", goal["object"]))
        return super().plan(goal)

    def manipulate(self, request, timeout_s):
        self.asked.append(("manipulate", request["object"]))
        return super().manipulate(request, timeout_s)


@pytest.mark.parametrize("body, words", [
    ({"instruction": "grasp the red cup"}, "red cup"),
    ({"task": "grasp_cup"}, "cup"),                       # a task alone: any instance of its kind
])
def test_perception_is_asked_for_the_words_and_the_instance_it_found_is_used_after(body, words):
    ports = InstancePorts()
    seen = {}

    def verify(request, pose, manip, ports_):
        seen["instance"] = request.instance
        return perception_saw(0.08)(request, pose, manip, ports_)

    _, result, _ = run(ports, body, verify)
    assert result["success"] and result["object"] == "cup_tall"
    assert ports.asked == [("locate", words), ("pose", "cup_tall"), ("pre_manipulation", "cup_tall"),
                           ("plan", "cup_tall"), ("manipulate", "cup_tall")]
    assert seen["instance"] == "cup_tall"


def test_an_ambiguous_locate_fails_at_once_naming_the_candidates():
    ports = ScriptedPorts()

    def ambiguous(obj):
        ports.calls.append("locate")
        raise OfaError("2 cups are in view: cup (blue) at [0.50, -0.20, 0.75]; cup_wide (green, wide, short) at "
                       "[0.50, 0.00, 0.75]; say which", code="ambiguous")
    ports.locate = ambiguous
    _, result, _ = run(ports, {"instruction": "grasp the cup"})
    assert not result["ok"] and result["failed_stage"] == "LOCATE"
    assert ports.calls.count("locate") == 1                 # no retry: asking again cannot tell them apart
    assert "cup_wide (green, wide, short)" in result["error"] and "(ambiguous)" in result["error"]


def test_an_instruction_by_kind_names_the_kind_and_its_instances_when_unknown():
    assert parse_request({"instruction": "catch the plush toy"}).task.name == "catch_loopy"
    assert parse_request({"instruction": "catch the plush toy"}).words == "plush toy"
    with pytest.raises(RequestError) as err:
        parse_request({"instruction": "grasp the vase"})
    assert err.value.details["known_objects"][:2] == ["cup", "mug"]
    assert err.value.details["instances"]["cup"]["cup_tall"] == ["red", "tall"]
