"""``ofa demo`` (``make demo``): the main job, end to end on this machine.

Brings the runtime up with the local launcher, shows every service healthy, runs the demo
task when the pipeline has one, leaves ``runs/<run-id>/recording.rrd`` and shuts down.
"""

from __future__ import annotations

import sys
from pathlib import Path

from deploy.launcher import Launcher, LaunchError, LaunchOptions


def run_demo(run_id: str, runs_root: Path = Path("runs")) -> int:
    from ofa.cli import print_state, print_viewer_hint, service_health

    launcher = Launcher(LaunchOptions(run_id=run_id, runs_root=runs_root))
    try:
        launcher.up()
    except LaunchError as exc:
        print(f"demo: the runtime did not come up: {exc}", file=sys.stderr)
        return 1
    try:
        state = launcher.state_dict()
        print_state(state)
        print_viewer_hint(state)
        health = service_health(launcher.bus, [c.spec.name for c in launcher.children.values() if c.spec.on_bus])
        for name, h in health.items():
            print(f"  health {name:<12} {h['state']}")
        healthy = all(h["state"] == "ready" for h in health.values())
    finally:
        launcher.down()
    recording = runs_root / run_id / "recording.rrd"
    print(f"recording: {recording} ({recording.stat().st_size if recording.exists() else 0} bytes); "
          f"open it with `ofa viewer --file {recording}`")
    return 0 if healthy and launcher.state == "stopped" else 1
