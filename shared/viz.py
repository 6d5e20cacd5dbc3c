"""Rerun for every process: one recording per run, never blocking the caller.

Every process calls :func:`init` once with its name. Processes of one run share the
application id ``ofa`` and the recording id ``$OFA_RUN_ID``, so the viewer shows them as one
recording. The sink is chosen at start, never left unset (an unset sink buffers without bound):

- ``RERUN=off`` → disabled;
- ``$OFA_RERUN_URL`` (the run's recorder/viewer gRPC proxy) when it accepts connections;
- else ``$OFA_RERUN_SAVE`` (a file of this process's own);
- else disabled.

Rerun's gRPC client blocks its caller when the server stops draining it. Services must never
stall on visualisation, so :func:`log` hands the archetype to a bounded queue drained by one
background thread, and drops (and counts) what does not fit.
"""

from __future__ import annotations

import atexit
import logging
import os
import queue
import socket
import threading
import uuid
from urllib.parse import urlparse

import rerun as rr

APP_ID = "ofa"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
log = logging.getLogger("ofa.viz")

_state = {"enabled": False, "dropped": 0, "sink": "off"}
_queue: "queue.Queue | None" = None


def run_id() -> str:
    return os.environ.get("OFA_RUN_ID") or uuid.uuid4().hex[:12]


def _reachable(url: str, timeout: float = 0.5) -> bool:
    parsed = urlparse(url.replace("rerun+http", "http").replace("rerun+https", "https").replace("rerun://", "http://"))
    try:
        with socket.create_connection((parsed.hostname, parsed.port or 9876), timeout=timeout):
            return True
    except OSError:
        return False


def init(process: str, *, recording_id: str | None = None) -> str:
    """Join the run's recording as ``process``; returns the sink in use ("grpc", "file", "off")."""
    global _queue
    if os.environ.get("RERUN", "").lower() == "off":
        return "off"
    url = os.environ.get("OFA_RERUN_URL")
    save = os.environ.get("OFA_RERUN_SAVE")
    sinks, kind = [], "off"
    if url and _reachable(url):
        sinks, kind = [rr.GrpcSink(url)], "grpc"
    elif save:
        sinks, kind = [rr.FileSink(save)], "file"
    elif url:
        log.warning("Rerun recorder %s is not reachable: visualisation off for %s", url, process)
    if not sinks:
        return "off"
    rr.init(APP_ID, recording_id=recording_id or run_id(), spawn=False)
    rr.set_sinks(*sinks)
    _queue = queue.Queue(maxsize=int(os.environ.get("OFA_RERUN_QUEUE", 256)))
    _state["thread"] = threading.Thread(target=_drain, name="rerun", daemon=True)
    _state["thread"].start()
    atexit.register(shutdown)
    _state.update(enabled=True, sink=kind, process=process)
    return kind


def enabled() -> bool:
    return _state["enabled"]


def log_data(entity: str, archetype, *, sim_time: float | None = None, frame: int | None = None, static: bool = False):
    """Queue ``rr.log(entity, archetype)`` at the given time(s); drops when the queue is full."""
    if not _state["enabled"]:
        return
    try:
        _queue.put_nowait((entity, archetype, sim_time, frame, static))
    except queue.Full:
        _state["dropped"] += 1


def log_batch(items, *, sim_time: float | None = None, frame: int | None = None, static: bool = False):
    """Queue several ``(entity, archetype)`` pairs logged at one time, as one queue item."""
    if not _state["enabled"]:
        return
    try:
        _queue.put_nowait((list(items), None, sim_time, frame, static))
    except queue.Full:
        _state["dropped"] += 1


def dropped() -> int:
    return _state["dropped"]


def _drain():
    while True:
        item = _queue.get()
        if item is None:
            return
        entity, archetype, sim_time, frame, static = item
        try:
            if sim_time is not None:
                rr.set_time("sim", duration=sim_time)
            if frame is not None:
                rr.set_time("frame", sequence=frame)
            if isinstance(entity, list):  # a batch from log_batch
                for name, arch in entity:
                    rr.log(name, arch, static=static)
            else:
                rr.log(entity, archetype, static=static)
        except Exception:
            log.exception("rerun log of %s failed", entity)


def shutdown(timeout_s: float = 2.0) -> None:
    """Flush what is queued (bounded in time) and close the sinks."""
    if not _state["enabled"]:
        return
    _state["enabled"] = False
    try:
        _queue.put(None, timeout=timeout_s)
    except queue.Full:
        pass
    _state["thread"].join(timeout_s)
    try:
        rr.get_global_data_recording().flush(timeout_sec=timeout_s)
    except Exception:
        pass
    rr.disconnect()
