"""``ofa demo`` (``make demo``): the main job, end to end on this machine.

Brings the runtime up with the local launcher (embedded Zenoh router, sim in realtime, every
service, the Rerun viewer and recorder), checks every service is healthy, asks the supervisor
to "grasp the cup" with the shipped checkpoint — the same query a plain Zenoh client sends —
prints the result and how to watch it, leaves ``runs/<run-id>/recording.rrd`` and shuts down.
Exits 0 only if the task succeeded.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from deploy.launcher import Launcher, LaunchError, LaunchOptions
from shared.errors import OfaError

INSTRUCTION = "grasp the cup"


def run_demo(run_id: str, runs_root: Path = Path("runs"), mode: str = "realtime", instruction: str = INSTRUCTION,
             timeout_s: float = 240.0) -> int:
    from ofa.cli import print_state, print_viewer_hint, service_health

    launcher = Launcher(LaunchOptions(run_id=run_id, runs_root=runs_root, env={"OFA_SIM_MODE": mode}))
    try:
        launcher.up()
    except LaunchError as exc:
        print(f"demo: the runtime did not come up: {exc}", file=sys.stderr)
        return 1
    result = None
    try:
        state = launcher.state_dict()
        print_state(state)
        print_viewer_hint(state)
        bus = launcher.bus
        health = service_health(bus, [c.spec.name for c in launcher.children.values() if c.spec.on_bus])
        for name, h in health.items():
            print(f"  health {name:<12} {h['state']}")
        if all(h["state"] == "ready" for h in health.values()) and "supervisor" in health:
            print(f'demo: asking the supervisor to "{instruction}" (ofa/{bus.keys.robot}/supervisor/task)', flush=True)
            bus.subscribe(bus.keys.supervisor_status, lambda s, _k: print(
                f"  [{s.get('elapsed_s', 0):6.2f} s] {s.get('stage', '?'):<16} {s.get('detail', '')}", flush=True))
            try:
                result = bus.query(bus.keys.supervisor_task, {"instruction": instruction, "timeout_s": timeout_s},
                                   timeout=timeout_s + 30)
            except OfaError as exc:
                result = {"ok": False, "success": False, "error": exc.message, "code": exc.code}
            print(json.dumps(result, indent=2))
    finally:
        launcher.down()
    recording = runs_root / run_id / "recording.rrd"
    size = recording.stat().st_size if recording.exists() else 0
    print(f"recording: {recording} ({size / 1e6:.1f} MB); replay it with `ofa viewer --file {recording}`")
    ok = bool(result and result.get("success"))
    print("demo: " + ("SUCCESS" if ok else "FAILED"))
    return 0 if ok else 1
