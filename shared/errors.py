"""The error types that cross service boundaries.

Every error a service reports on the bus is an :class:`OfaError`: a short machine-readable
``code``, a human message and optional details, serialised as the JSON body
``{"error": message, "code": code, ...details}`` of a Zenoh ``reply_err``.
"""

from __future__ import annotations


class OfaError(Exception):
    """Base class of the project's errors; ``code`` names the kind of failure."""

    code = "error"

    def __init__(self, message: str, code: str | None = None, **details):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        self.details = details

    def to_json(self) -> dict:
        return {"error": self.message, "code": self.code, **self.details}

    @classmethod
    def from_json(cls, body: dict) -> "OfaError":
        body = dict(body)
        message = str(body.pop("error", "unknown error"))
        code = str(body.pop("code", "error"))
        return cls(message, code=code, **body)


class CodecError(OfaError):
    """A payload that cannot be decoded: truncated, oversized, wrong magic, unknown schema, …"""

    code = "bad_payload"


class RequestError(OfaError):
    """A request that is well-formed bytes but asks for something invalid."""

    code = "bad_request"


class RemoteError(OfaError):
    """An error reply received from another service (its code and details are kept)."""


class BusTimeout(OfaError):
    """No reply arrived before the query's timeout."""

    code = "timeout"


class NoResponder(OfaError):
    """Nobody serves the queried key expression (the service is down or not started)."""

    code = "no_responder"
