"""Service base (health, lifecycle) and configuration loading."""

import dataclasses
import json
import time

import pytest

from shared import __version__
from shared.config import load_config
from shared.service import Service
from tests.test_bus import wait_for


class Probe(Service):
    name = "probe"

    def setup(self):
        self.bus.queryable(self.keys.key("probe/x"), lambda r: {"x": 1})

    def health_details(self):
        return {"frames": 3}


def test_health_reports_state_and_details(bus, make_bus):
    svc = Probe(make_bus())
    svc.start()
    time.sleep(0.2)
    h = bus.query(bus.keys.health("probe"))
    assert h["name"] == "probe" and h["state"] == "ready" and h["version"] == __version__
    assert h["frames"] == 3 and h["last_error"] is None and h["uptime_s"] >= 0
    assert wait_for(lambda: "probe" in bus.alive_services())  # a liveliness get may time out under load
    svc.record_error("camera stalled")
    assert bus.query(bus.keys.health("probe"))["last_error"] == "camera stalled"


@dataclasses.dataclass
class SimSettings:
    mode: str = "realtime"
    camera_hz: float = 15.0
    width: int = 640
    publish_depth: bool = True
    cameras: list = dataclasses.field(default_factory=lambda: ["left", "right"])


def test_config_defaults_file_then_environment(tmp_path):
    assert load_config("sim", SimSettings, env={}) == SimSettings()
    path = tmp_path / "ofa.json"
    path.write_text(json.dumps({"sim": {"mode": "lockstep", "width": 1280}, "robot": {"rate": 5}}))
    cfg = load_config("sim", SimSettings, env={"OFA_CONFIG": str(path), "OFA_SIM_CAMERA_HZ": "30",
                                                  "OFA_SIM_PUBLISH_DEPTH": "off", "OFA_SIM_CAMERAS": '["left"]'})
    assert cfg == SimSettings(mode="lockstep", camera_hz=30.0, width=1280, publish_depth=False, cameras=["left"])


def test_config_errors_are_clear(tmp_path):
    with pytest.raises(ValueError, match="OFA_SIM_WIDTH='wide'"):
        load_config("sim", SimSettings, env={"OFA_SIM_WIDTH": "wide"})
    with pytest.raises(ValueError, match="OFA_SIM_PUBLISH_DEPTH"):
        load_config("sim", SimSettings, env={"OFA_SIM_PUBLISH_DEPTH": "maybe"})
    path = tmp_path / "ofa.json"
    path.write_text(json.dumps({"sim": {"colour": "red"}}))
    with pytest.raises(ValueError, match="unknown sim settings \\['colour'\\]"):
        load_config("sim", SimSettings, env={"OFA_CONFIG": str(path)})


def test_a_service_whose_shutdown_hangs_still_exits():
    """Asked to stop, a process leaves within the deadline even if its teardown never returns."""
    import subprocess
    import sys

    script = ("import threading, time\n"
              "from shared.service import exit_if_shutdown_hangs\n"
              "stop = threading.Event()\n"
              "exit_if_shutdown_hangs(stop, deadline_s=0.2)\n"
              "stop.set()\n"
              "time.sleep(60)  # a teardown that hangs\n")
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert done.returncode == 1 and time.monotonic() - t0 < 20
    assert "shutdown took over" in done.stderr


def test_a_burst_of_sigterms_still_stops_the_service(router, tmp_path):
    """Signals that arrive while the last one is being handled must not deadlock the service
    (a handler that took Event's lock did, when a second SIGTERM landed inside it)."""
    import os
    import signal
    import subprocess
    import sys

    log = tmp_path / "echo.log"
    env = {**os.environ, "OFA_ZENOH_CONNECT": router, "OFA_ECHO_NAME": "burst"}
    env.pop("OFA_PARENT_PID", None)
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "tests.fixtures.echo_service"], env=env, stdout=out,
                                stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: b"ready" in log.read_bytes(), timeout=30)
        for _ in range(50):
            proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0, log.read_text()
    finally:
        proc.kill()
