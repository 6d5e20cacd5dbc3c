"""The whole runtime, end to end, as a user drives it: one Zenoh query per task.

The launcher brings every service up in lockstep (reproducible) with the shipped checkpoint;
the tests send ``supervisor/task`` queries exactly like the README's plain-Zenoh snippet.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from contextlib import contextmanager

import pytest
import zenoh

from deploy.graph import GRAPH
from deploy.launcher import Launcher, LaunchOptions, free_port
from shared.errors import RemoteError
from tests.test_bus import wait_for

TASK_TIMEOUT_S = 240


@contextmanager
def launched(root, run_id: str, mode: str):
    """The whole graph as `ofa up` runs it (every service its own process, a supervised restart
    of any that dies), on ports of its own; yields the launcher."""
    options = LaunchOptions(run_id=run_id, runs_root=root, zenoh_port=free_port(), rerun_port=free_port(),
                            web_port=free_port(), env={"OFA_SIM_MODE": mode, "OFA_SIM_CAMERAS": '["left"]'})
    launcher = Launcher(options, GRAPH)
    launcher.up()
    stop = threading.Event()
    supervising = threading.Thread(target=launcher.run_until, args=(stop,), daemon=True)
    supervising.start()  # restarts a killed service, as `ofa up` does
    try:
        yield launcher
    finally:
        stop.set()
        supervising.join(5)
        if launcher.state != "stopped":
            launcher.down()


@pytest.fixture(scope="module")
def runtime(tmp_path_factory):
    with launched(tmp_path_factory.mktemp("e2e"), "e2e", "lockstep") as launcher:
        yield launcher


def plain_zenoh_task(endpoint: str, body, timeout: float = TASK_TIMEOUT_S) -> dict:
    """The README's snippet: eclipse-zenoh only, no project code."""
    conf = zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                               "scouting": {"multicast": {"enabled": False}}}))
    payload = body if isinstance(body, (bytes, str)) else json.dumps(body)
    with zenoh.open(conf) as session:
        for reply in session.get("ofa/sim0/supervisor/task", payload=payload, timeout=timeout):
            sample = reply.ok if reply.ok is not None else reply.err
            return {"ok_reply": reply.ok is not None, **json.loads(sample.payload.to_string())}
    raise AssertionError("no reply")


def reset(bus, seed: int, task: str = "grasp_cup"):
    bus.query(bus.keys.sim_reset, {"task": task, "seed": seed}, timeout=30)
    bus.query(bus.keys.robot_hold, {}, timeout=10)


def test_grasp_the_cup_from_a_plain_zenoh_query(runtime):
    reset(runtime.bus, 1000)
    result = plain_zenoh_task(runtime.options.zenoh_endpoint, {"instruction": "grasp the cup"})
    assert result["ok_reply"] and result["ok"], repr(result)
    assert [s["name"] for s in result["stages"]] == ["LOCATE", "POSE", "PRE_MANIPULATION", "PLAN", "MOVE",
                                                      "MANIPULATE", "VERIFY"]
    assert result["task"] == "grasp_cup" and result["object"] == "cup"
    assert result["success"], result["error"]
    truth = runtime.bus.query(runtime.bus.keys.sim_ground_truth)["objects"]["cup"]
    assert truth["position"][2] > 0.75 + 0.05  # the ground truth agrees: the cup is up


@pytest.mark.parametrize("body, code", [
    (b"\xff\xfe not json", "bad_request"),
    (b"[1, 2, 3]", "bad_request"),
    ({"instruction": "grasp the vase"}, "unknown_object"),
    ({"instruction": 7}, "bad_request"),
    ({"task": "grasp_cup", "timeout_s": "forever"}, "bad_request"),
    ('{"instruction": "' + "x" * (2 << 20) + '"}', "too_large"),
])
def test_bad_requests_get_error_replies_and_the_supervisor_keeps_running(runtime, body, code):
    result = plain_zenoh_task(runtime.options.zenoh_endpoint, body, timeout=30)
    assert not result["ok_reply"] and result["code"] == code, result
    if code == "unknown_object":
        assert "cup" in result["known_objects"]
    assert runtime.bus.query(runtime.bus.keys.health("supervisor"))["state"] == "ready"


def run_in_thread(endpoint, body):
    box = {}
    thread = threading.Thread(target=lambda: box.update(plain_zenoh_task(endpoint, body)), daemon=True)
    thread.start()
    return thread, box


def wait_for_stage(bus, stage: str, timeout: float = 120.0):
    seen = []
    sub = bus.subscribe(bus.keys.supervisor_status, lambda s, k: seen.append(s["stage"]))
    try:
        assert wait_for(lambda: stage in seen, timeout=timeout), f"never reached {stage}: {seen}"
    finally:
        sub.close()


def test_one_task_at_a_time_and_abort_holds_the_robot(runtime):
    bus = runtime.bus
    # seed 1005: a scene the pipeline gets to MOVE on (on 1001 perception misses the tall cup
    # under that scene's calibration error, docs/perception.md; the abort is this test's point)
    reset(bus, 1005)
    thread, box = run_in_thread(runtime.options.zenoh_endpoint, {"task": "grasp_cup"})
    wait_for_stage(bus, "MOVE")
    busy = plain_zenoh_task(runtime.options.zenoh_endpoint, {"task": "grasp_cup"}, timeout=10)
    assert not busy["ok_reply"] and busy["code"] == "busy"
    assert bus.query(bus.keys.supervisor_abort, {})["aborted"]
    thread.join(60)
    assert box.get("aborted") and not box["success"] and "aborted" in box["error"]
    assert bus.query(bus.keys.health("robot"))["mode"] == "holding"


def test_a_service_killed_mid_task_fails_it_clearly_then_comes_back(runtime):
    bus = runtime.bus
    reset(bus, 1002)
    thread, box = run_in_thread(runtime.options.zenoh_endpoint, {"task": "grasp_cup"})
    wait_for_stage(bus, "MANIPULATE")
    policy = runtime.children["policy"]
    old_pid = policy.proc.pid
    policy.proc.send_signal(signal.SIGKILL)
    thread.join(60)
    assert box["ok"] is False and box["failed_stage"] == "MANIPULATE"
    assert "the policy service died during MANIPULATE" in box["error"]
    assert bus.query(bus.keys.health("robot"))["mode"] == "holding"
    # the launcher restarts it; the next task runs on the new process
    assert wait_for(lambda: policy.status == "healthy" and policy.proc.pid != old_pid, timeout=90), \
        f"policy {policy.status}, pid {policy.proc.pid} (killed {old_pid}), restarts {policy.restarts}, " \
        f"alive {sorted(runtime.alive)}"
    reset(bus, 1003)
    again = plain_zenoh_task(runtime.options.zenoh_endpoint, {"task": "grasp_cup"})
    assert again["ok"] and again["success"], again["error"]


def test_the_recording_holds_every_stage(runtime):
    """Last: it stops the runtime to close the recording."""
    from rerun.chunk import RrdReader

    bus = runtime.bus
    reset(bus, 1004)
    plain_zenoh_task(runtime.options.zenoh_endpoint, {"task": "grasp_cup"})
    time.sleep(1.0)
    runtime.down()
    summary = RrdReader(runtime.run_dir / "recording.rrd").stream().collect().summary()
    for entity in ("/world/head/left", "/perception/left/image/mask", "/perception/model/cup",
                   "/world/pre_manipulation/right", "/planner/path/right", "/transforms/right_joint_1",
                   "/policy/input/0", "/world/policy/chunk", "/supervisor/stages"):
        assert entity in summary, entity
