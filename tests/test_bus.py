"""The bus over a real loopback router: pub/sub, queries, error replies, liveliness, lifecycle."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from shared.bus import Bus, BusConfig
from shared.errors import BusTimeout, NoResponder, RemoteError, RequestError
from shared.messages import CameraFrame
from tests.conftest import PYTHON, service_env


def wait_for(pred, timeout=5.0, step=0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


def stream_until(bus, samples: list[tuple[str, object]], received, timeout: float = 10.0) -> bool:
    """Put the samples again every 0.25 s until ``received()``, as a camera and the robot stream
    them: Zenoh drops a put under congestion (a 1280x720 RGB-D frame is several MB), so one put
    alone may never arrive."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for key, value in samples:
            bus.put(key, value)
        if wait_for(received, timeout=0.25):
            return True
    return False


def a_frame(seq=1):
    return CameraFrame("left", seq, 0.5, np.full((3, 4, 3), seq, np.uint8), np.ones((3, 4), np.float32), np.eye(3), np.eye(4))


def test_json_and_binary_pub_sub(bus, make_bus):
    other = make_bus()
    got_json, got_frames = [], []
    other.subscribe(bus.keys.key("t/json"), lambda v, k: got_json.append((v, k)))
    other.subscribe(bus.keys.key("t/frame"), lambda v, k: got_frames.append(v), decode=CameraFrame)
    time.sleep(0.3)
    bus.put(bus.keys.key("t/json"), {"a": [1, 2]})
    pub = bus.publisher(bus.keys.key("t/frame"), drop_when_congested=False)
    pub.put(a_frame(7))
    assert wait_for(lambda: got_json and got_frames)
    assert got_json[0] == ({"a": [1, 2]}, "ofa/test0/t/json")
    assert got_frames[0].seq == 7 and got_frames[0].rgb[0, 0, 0] == 7


def test_malformed_samples_are_dropped_and_the_subscription_keeps_working(bus, make_bus, caplog):
    other = make_bus()
    got = []
    other.subscribe(bus.keys.key("t/frame"), lambda v, k: got.append(v.seq), decode=CameraFrame)
    time.sleep(0.3)
    key = bus.keys.key("t/frame")
    for bad in (b"", b"garbage", b"OFAB\xff\xff\xff\xff", json.dumps({"x": 1}).encode()):
        bus.put(key, bad)
    bus.put(key, a_frame(3))
    assert wait_for(lambda: got == [3])
    assert any("dropped a sample" in r.message for r in caplog.records)


def test_subscriber_callbacks_run_on_our_worker_thread(bus, make_bus):
    other = make_bus()
    names = []
    other.subscribe(bus.keys.key("t/thread"), lambda v, k: names.append(threading.current_thread().name))
    time.sleep(0.3)
    bus.put(bus.keys.key("t/thread"), {})
    assert wait_for(lambda: names)
    assert names[0] == "sub:ofa/test0/t/thread"


def test_query_reply_and_parameters(bus, make_bus):
    server = make_bus()
    server.queryable(bus.keys.key("t/echo"), lambda req: {"value": req.value, "params": req.parameters})
    time.sleep(0.3)
    assert bus.query(bus.keys.key("t/echo") + "?mode=fast", {"n": 1}) == {"value": {"n": 1}, "params": {"mode": "fast"}}
    assert bus.query(bus.keys.key("t/echo"))["value"] == {}  # no payload reads as {}


def test_binary_reply(bus, make_bus):
    server = make_bus()
    server.queryable(bus.keys.key("t/frame"), lambda req: a_frame(req.value["seq"]))
    time.sleep(0.3)
    frame = bus.query(bus.keys.key("t/frame"), {"seq": 9})
    assert isinstance(frame, CameraFrame) and frame.seq == 9


def test_error_replies_carry_code_and_details(bus, make_bus):
    server = make_bus()

    def handler(req):
        if req.value.get("boom"):
            raise KeyError("internal detail")
        raise RequestError("unknown object 'vase'", code="unknown_object", known=["cup", "mug"])

    server.queryable(bus.keys.key("t/err"), handler)
    time.sleep(0.3)
    with pytest.raises(RemoteError) as err:
        bus.query(bus.keys.key("t/err"), {})
    assert err.value.code == "unknown_object" and err.value.details["known"] == ["cup", "mug"]
    with pytest.raises(RemoteError) as err:
        bus.query(bus.keys.key("t/err"), {"boom": True})
    assert err.value.code == "internal" and "KeyError" in err.value.message


def test_malformed_requests_get_error_replies_and_the_service_keeps_serving(bus, make_bus):
    server = make_bus()
    server.queryable(bus.keys.key("t/q"), lambda req: {"ok": True})
    time.sleep(0.3)
    key = bus.keys.key("t/q")
    for payload, code in [(b"{not json", "bad_request"), (b"[1,2]", "bad_request"), (b"\xff\xfe", "bad_request"),
                          (b'{"a": "' + b"x" * (2 << 20) + b'"}', "too_large")]:
        with pytest.raises(RemoteError) as err:
            bus.query(key, payload)
        assert err.value.code == code
    assert bus.query(key, {}) == {"ok": True}


def test_no_responder_and_timeout(bus, make_bus):
    with pytest.raises(NoResponder, match="no service answers ofa/test0/t/none"):
        bus.query(bus.keys.key("t/none"), {})
    server = make_bus()
    server.queryable(bus.keys.key("t/slow"), lambda req: (time.sleep(1.5), {"late": True})[1])
    time.sleep(0.3)
    t0 = time.monotonic()
    with pytest.raises(BusTimeout):
        bus.query(bus.keys.key("t/slow"), {}, timeout=0.3)
    assert time.monotonic() - t0 < 1.2


def test_concurrent_queries_with_worker_pool(bus, make_bus):
    server = make_bus()
    server.queryable(bus.keys.key("t/pool"), lambda req: (time.sleep(0.3), {"i": req.value["i"]})[1], workers=4)
    time.sleep(0.3)
    results = []
    threads = [threading.Thread(target=lambda i=i: results.append(bus.query(bus.keys.key("t/pool"), {"i": i})["i"]))
               for i in range(4)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [0, 1, 2, 3]
    assert time.monotonic() - t0 < 1.0  # served in parallel, not one after another


def test_liveliness_tokens_and_watch(bus, make_bus):
    seen = []
    bus.watch_alive(lambda svc, alive: seen.append((svc, alive)))
    svc = make_bus()
    svc.declare_alive("planner")
    assert wait_for(lambda: ("planner", True) in seen)
    # a liveliness get is a network query: on a loaded machine one may time out, so ask again
    assert wait_for(lambda: "planner" in bus.alive_services())
    svc.close()
    assert wait_for(lambda: ("planner", False) in seen)
    assert wait_for(lambda: "planner" not in bus.alive_services())


def test_liveliness_notices_a_sigkilled_service_within_one_second(bus, router):
    seen = {}
    bus.watch_alive(lambda svc, alive: seen.setdefault((svc, alive), time.monotonic()))
    proc = subprocess.Popen([PYTHON, "-m", "tests.fixtures.echo_service"],
                            env=service_env(router, OFA_ECHO_NAME="victim"))
    try:
        assert wait_for(lambda: ("victim", True) in seen, timeout=20)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        assert wait_for(lambda: ("victim", False) in seen, timeout=3)
        assert seen[("victim", False)] - killed_at < 1.0
    finally:
        proc.kill()
        proc.wait()


def test_service_stops_cleanly_on_sigterm_and_sigint(bus, router):
    for sig in (signal.SIGTERM, signal.SIGINT):
        proc = subprocess.Popen([PYTHON, "-m", "tests.fixtures.echo_service"], env=service_env(router, OFA_ECHO_NAME="e1"),
                                stderr=subprocess.PIPE, text=True)
        try:
            assert wait_for(lambda: "e1" in bus.alive_services(timeout=0.3), timeout=20)
            assert bus.query(bus.keys.key("e1/ping"), {"x": 1})["pong"] == {"x": 1}
            proc.send_signal(sig)
            assert proc.wait(timeout=10) == 0
        finally:
            proc.kill()
        assert "stopping" in proc.stderr.read()


def test_a_process_that_never_closes_its_bus_still_exits(router):
    script = (
        "from shared.bus import Bus, BusConfig\n"
        f"b = Bus(BusConfig(connect=['{router}']))\n"
        "b.subscribe('ofa/test0/x', lambda v, k: None)\n"
        "b.queryable('ofa/test0/y', lambda r: {})\n"
        "b.watch_alive(lambda s, a: None)\n"
        "print('declared', flush=True)\n"
    )
    out = subprocess.run([PYTHON, "-c", script], env=service_env(router), capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "declared" in out.stdout


def test_a_bus_cannot_cross_fork(bus):
    pid = os.fork()
    if pid == 0:  # child: using the parent's session must fail loudly, never hang
        try:
            bus.put(bus.keys.key("t/x"), {})
            os._exit(1)
        except RuntimeError as exc:
            os._exit(0 if "fork" in str(exc) else 2)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_closed_bus_refuses_use(bus_config):
    b = Bus(bus_config)
    b.close()
    b.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        b.put("ofa/test0/x", {})


def test_config_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("OFA_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("OFA_ROBOT", "arm_b")
    monkeypatch.setenv("OFA_ZENOH_USER", "planner")
    monkeypatch.setenv("OFA_ZENOH_PASSWORD", "pw")
    cfg = BusConfig.from_env()
    assert cfg.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"] and cfg.robot == "arm_b"
    zcfg = json.loads(cfg.zenoh_config().get_json("connect/endpoints"))
    assert zcfg == cfg.connect
    assert json.loads(cfg.zenoh_config().get_json("transport/auth/usrpwd/user")) == "planner"
    assert json.loads(cfg.zenoh_config().get_json("scouting/multicast/enabled")) is False
    path = tmp_path / "z.json5"
    path.write_text('{mode: "client", connect: {endpoints: ["tcp/192.168.1.5:7447"]}}')
    monkeypatch.setenv("OFA_ZENOH_CONFIG", str(path))
    assert json.loads(BusConfig.from_env().zenoh_config().get_json("connect/endpoints")) == ["tcp/192.168.1.5:7447"]
    monkeypatch.setenv("OFA_ROBOT", "bad/name")
    with pytest.raises(ValueError, match="robot name"):
        BusConfig.from_env()
