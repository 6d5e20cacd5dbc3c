"""The bus: the one place that opens Zenoh sessions, and typed helpers on top of them.

- Sessions come from :class:`BusConfig` (environment, or a Zenoh config file): by default a
  *client* of the router on ``tcp/127.0.0.1:7447`` with multicast scouting off. Client mode
  sends all traffic through the router, which is where access control is enforced.
- Control-plane payloads are JSON objects; data-plane payloads are :mod:`shared.codec` messages.
- No user code runs on Zenoh's threads: subscribers and queryables receive into Zenoh channels
  and a worker thread of ours drains them.
- Errors travel as ``reply_err`` with a JSON body ``{"error", "code", ...}`` and come back out of
  :meth:`Bus.query` as :class:`~shared.errors.OfaError` subclasses.
- Every open bus is closed at interpreter exit (an unclosed session with callbacks hangs it);
  a session never crosses ``fork``.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import zenoh

from shared import codec
from shared import messages as _messages  # noqa: F401  registers every schema "auto" may meet
from shared.errors import BusTimeout, CodecError, NoResponder, OfaError, RemoteError, RequestError
from shared.keys import Keys, robot_name

log = logging.getLogger("ofa.bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
JSON = zenoh.Encoding.APPLICATION_JSON
MAX_JSON_BYTES = 1 << 20

Decode = Any  # "json", "raw", "auto" or a message class


@dataclass
class BusConfig:
    """How to reach the Zenoh network.

    Environment: ``OFA_ZENOH_CONNECT`` (comma-separated endpoints), ``OFA_ZENOH_MODE``
    (client | peer), ``OFA_ZENOH_CONFIG`` (a Zenoh JSON5 config file, which then wins over
    everything else), ``OFA_ZENOH_USER`` / ``OFA_ZENOH_PASSWORD`` (identity for the router's
    access control), ``OFA_ROBOT`` (key namespace).
    """

    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    mode: str = "client"
    config_file: str | None = None
    user: str | None = None
    password: str | None = None
    robot: str = field(default_factory=robot_name)

    @classmethod
    def from_env(cls, **overrides) -> "BusConfig":
        env = os.environ
        cfg = cls(
            connect=[e.strip() for e in env.get("OFA_ZENOH_CONNECT", DEFAULT_ENDPOINT).split(",") if e.strip()],
            mode=env.get("OFA_ZENOH_MODE", "client"),
            config_file=env.get("OFA_ZENOH_CONFIG") or None,
            user=env.get("OFA_ZENOH_USER") or None,
            password=env.get("OFA_ZENOH_PASSWORD") or None,
            robot=robot_name(),
        )
        for k, v in overrides.items():
            setattr(cfg, k, v)
        return cfg

    def zenoh_config(self) -> zenoh.Config:
        if self.config_file:
            return zenoh.Config.from_file(self.config_file)
        if self.mode not in ("client", "peer"):
            raise ValueError(f"OFA_ZENOH_MODE must be client or peer, got {self.mode!r}")
        cfg = {
            "mode": self.mode,
            "connect": {"endpoints": self.connect},
            "scouting": {"multicast": {"enabled": False}},
        }
        if self.mode == "peer":
            cfg["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}
        config = zenoh.Config.from_json5(json.dumps(cfg))
        if self.user:
            config.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            config.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password or ""))
        return config


def router_config(listen: list[str], acl_file: str | None = None) -> zenoh.Config:
    """Config of a router session: listens on ``listen``, multicast off, optional ACL file."""
    if acl_file:
        config = zenoh.Config.from_file(acl_file)
        config.insert_json5("listen/endpoints", json.dumps(listen))
        return config
    return zenoh.Config.from_json5(
        json.dumps({"mode": "router", "listen": {"endpoints": listen}, "scouting": {"multicast": {"enabled": False}}})
    )


# ---------------------------------------------------------------- payloads


def to_payload(value) -> tuple[bytes | bytearray, zenoh.Encoding]:
    """dict/list -> JSON; registered message -> binary codec; bytes pass through."""
    if isinstance(value, (bytes, bytearray)):
        return value, zenoh.Encoding.APPLICATION_OCTET_STREAM
    if isinstance(value, (dict, list)):
        return json.dumps(value, allow_nan=False, default=codec._json_default).encode(), JSON
    if hasattr(value, "_ofa_schema"):
        return codec.encode(value), zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(codec.schema_of(value))
    raise TypeError(f"cannot send a {type(value).__name__} on the bus")


def parse_json(data: bytes, what: str = "payload") -> dict:
    """Parse a control-plane JSON object, with a clear :class:`RequestError` when it is not one."""
    if len(data) > MAX_JSON_BYTES:
        raise RequestError(f"{what} of {len(data)} bytes exceeds the JSON limit of {MAX_JSON_BYTES}", code="too_large")
    if not data:
        return {}
    try:
        value = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RequestError(f"{what} is not valid JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise RequestError(f"{what} must be a JSON object, got {type(value).__name__}")
    return value


def from_payload(data: bytes, encoding: zenoh.Encoding | None, decode: Decode):
    if decode == "raw":
        return data
    if decode == "json":
        return parse_json(data)
    if decode == "auto":
        if encoding is not None and str(encoding).startswith(str(JSON)):
            return parse_json(data)
        if data[: len(codec.MAGIC)] == codec.MAGIC:
            return codec.decode(data)
        return data
    return codec.decode(data, expected=decode)


# ---------------------------------------------------------------- handles


class _Worker:
    """Drains a Zenoh channel on a thread of ours, so no user code runs on Zenoh's threads."""

    def __init__(self, entity, name: str, fn: Callable):
        self.entity = entity
        self.thread = threading.Thread(target=self._drain, args=(fn,), name=name, daemon=True)
        self.thread.start()

    def _drain(self, fn):
        for item in self.entity.handler:
            try:
                fn(item)
            except Exception:  # a bad sample must never kill the worker
                log.exception("handler failed on %s", self.thread.name)

    def close(self, join_timeout: float = 2.0):
        try:
            self.entity.undeclare()
        except zenoh.ZError:
            pass  # already undeclared with its session
        if threading.current_thread() is not self.thread:
            self.thread.join(join_timeout)


class Publisher:
    """A declared publisher; binary messages are encoded into a buffer it reuses (``put``
    returns after Zenoh has copied the payload, so the next frame can overwrite it)."""

    def __init__(self, pub: zenoh.Publisher):
        self._pub = pub
        self._scratch: bytearray | None = None

    def put(self, value) -> None:
        if hasattr(value, "_ofa_schema"):
            self._scratch = codec.encode(value, self._scratch)
            self._pub.put(self._scratch, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(codec.schema_of(value)))
            return
        payload, encoding = to_payload(value)
        self._pub.put(payload, encoding=encoding)

    def close(self):
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass


@dataclass
class Request:
    """A query as a handler sees it: the key, the decoded payload, the selector's parameters."""

    key: str
    value: Any
    parameters: dict[str, str]


# ---------------------------------------------------------------- the bus

_open_buses: "weakref.WeakSet[Bus]" = weakref.WeakSet()


@atexit.register
def _close_all_at_exit():
    for bus in list(_open_buses):
        bus.close()


class Bus:
    """A Zenoh session plus the project's conventions. Use as a context manager or close()."""

    def __init__(self, config: BusConfig | None = None, *, robot: str | None = None):
        self.config = config or BusConfig.from_env()
        self.keys = Keys(robot or self.config.robot)
        self._pid = os.getpid()
        self._lock = threading.Lock()
        self._handles: list = []
        self._closed = False
        self.session = zenoh.open(self.config.zenoh_config())
        _open_buses.add(self)

    # lifecycle
    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
        if os.getpid() != self._pid:
            return  # a forked child must not touch its parent's session
        for h in reversed(handles):
            h.close()
        self.session.close()
        _open_buses.discard(self)

    @property
    def closed(self) -> bool:
        return self._closed

    def _check(self):
        if self._closed:
            raise RuntimeError("the bus is closed")
        if os.getpid() != self._pid:
            raise RuntimeError("a Zenoh session cannot be used across fork(); start processes with spawn")

    def _keep(self, handle):
        with self._lock:
            self._handles.append(handle)
        return handle

    # publish
    def publisher(self, key: str, *, drop_when_congested: bool = True, express: bool = False) -> Publisher:
        """A declared publisher. Streams (camera, state) drop under congestion rather than block."""
        self._check()
        cc = zenoh.CongestionControl.DROP if drop_when_congested else zenoh.CongestionControl.BLOCK
        return self._keep(Publisher(self.session.declare_publisher(key, congestion_control=cc, express=express)))

    def put(self, key: str, value) -> None:
        self._check()
        payload, encoding = to_payload(value)
        self.session.put(key, payload, encoding=encoding)

    # subscribe
    def subscribe(self, key: str, handler: Callable[[Any, str], None], *, decode: Decode = "json", keep_last: int = 8):
        """Call ``handler(value, key)`` for each sample, on a worker thread.

        At most ``keep_last`` samples wait; older ones are dropped (a slow consumer sees the
        latest data instead of falling behind). Undecodable samples are logged and dropped.
        """
        self._check()

        def on_sample(sample: zenoh.Sample):
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                value = from_payload(sample.payload.to_bytes(), sample.encoding, decode)
            except OfaError as exc:
                log.warning("dropped a sample on %s: %s", sample.key_expr, exc.message)
                return
            handler(value, str(sample.key_expr))

        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(keep_last))
        return self._keep(_Worker(sub, f"sub:{key}", on_sample))

    # queries
    def queryable(self, key: str, handler: Callable[[Request], Any], *, decode: Decode = "json", workers: int = 1):
        """Serve ``key``: ``handler(request)`` returns a dict (JSON reply), a message or bytes.

        Raising :class:`OfaError` sends its JSON as ``reply_err``; any other exception is
        reported as code ``internal``. The service keeps running either way.
        """
        self._check()
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"q:{key}") if workers > 1 else None

        def serve(query: zenoh.Query):
            try:
                data = query.payload.to_bytes() if query.payload is not None else b""
                enc = query.encoding if query.payload is not None else None
                params = dict(query.parameters) if query.parameters else {}
                value = from_payload(data, enc, decode)
                result = handler(Request(str(query.key_expr), value, params))
                payload, encoding = to_payload(result)
                query.reply(query.key_expr, payload, encoding=encoding)
            except OfaError as exc:
                query.reply_err(json.dumps(exc.to_json(), default=str), encoding=JSON)
            except Exception as exc:
                log.exception("queryable %s failed", key)
                query.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}", "code": "internal"}), encoding=JSON)
            finally:
                query.drop()

        dispatch = (lambda q: pool.submit(serve, q)) if pool else serve
        qbl = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
        worker = self._keep(_Worker(qbl, f"query:{key}", dispatch))
        if pool:
            self._keep(_PoolCloser(pool))
        return worker

    def query(self, key: str, value=None, *, timeout: float = 5.0, decode: Decode = "auto"):
        """Send a query and return the first reply's value; errors raise :class:`OfaError`.

        Raises :class:`NoResponder` when nobody serves ``key``, :class:`BusTimeout` when the
        reply is late, and :class:`RemoteError` (with the remote code) for an error reply.
        """
        self._check()
        kwargs = {}
        if value is not None:
            kwargs["payload"], kwargs["encoding"] = to_payload(value)
        for reply in self.session.get(key, timeout=timeout, **kwargs):
            if reply.ok is not None:
                return from_payload(reply.ok.payload.to_bytes(), reply.ok.encoding, decode)
            raise _error_from_reply(key, reply.err.payload.to_bytes(), timeout)
        raise NoResponder(f"no service answers {key}", key=key)

    # liveliness
    def declare_alive(self, service: str):
        """Declare ``ofa/<robot>/alive/<service>``; it disappears when the session ends."""
        self._check()
        return self._keep(_Token(self.session.liveliness().declare_token(self.keys.alive(service))))

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        """Names of the services whose liveliness token is present now."""
        self._check()
        found = set()
        for reply in self.session.liveliness().get(self.keys.alive_any, timeout=timeout):
            if reply.ok is not None:
                found.add(self.keys.service_of_alive_key(str(reply.ok.key_expr)))
        return found

    def watch_alive(self, callback: Callable[[str, bool], None], *, history: bool = True):
        """Call ``callback(service, alive)`` whenever a liveliness token appears or vanishes."""
        self._check()

        def on_sample(sample: zenoh.Sample):
            service = self.keys.service_of_alive_key(str(sample.key_expr))
            callback(service, sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_any, zenoh.handlers.FifoChannel(256), history=history
        )
        return self._keep(_Worker(sub, "liveliness", on_sample))


class _Token:
    def __init__(self, token):
        self.token = token

    def close(self):
        try:
            self.token.undeclare()
        except zenoh.ZError:
            pass


class _PoolCloser:
    def __init__(self, pool: ThreadPoolExecutor):
        self.pool = pool

    def close(self):
        self.pool.shutdown(wait=False, cancel_futures=True)


def _error_from_reply(key: str, body: bytes, timeout: float) -> OfaError:
    text = body.decode(errors="replace")
    if text.strip().lower() == "timeout":
        return BusTimeout(f"no reply from {key} within {timeout:g} s", key=key, timeout_s=timeout)
    try:
        parsed = json.loads(text)
    except json.JSONDecodeError:
        return RemoteError(text or "error reply without a body", code="remote_error", key=key)
    if isinstance(parsed, dict) and "error" in parsed:
        return RemoteError.from_json({**parsed, "key": key})
    return RemoteError(text, code="remote_error", key=key)


__all__ = [
    "Bus",
    "BusConfig",
    "Publisher",
    "Request",
    "router_config",
    "to_payload",
    "from_payload",
    "parse_json",
    "CodecError",
]
