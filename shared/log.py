"""Structured logging for every process: one line per event, ``key=value`` extras.

    13:02:11.482 INFO  sim      camera publishing fps=15 size=640x360

``log.info("camera publishing", extra={"fps": 15})`` puts ``fps=15`` on the line. The level
comes from ``OFA_LOG_LEVEL`` (default INFO).
"""

from __future__ import annotations

import logging
import os
import sys

_RESERVED = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "asctime"}


class KeyValueFormatter(logging.Formatter):
    def __init__(self, service: str):
        super().__init__("%(asctime)s.%(msecs)03d %(levelname)-5s %(service)-10s %(message)s", "%H:%M:%S")
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        record.service = self.service
        line = super().format(record)
        extras = {k: v for k, v in record.__dict__.items() if k not in _RESERVED and k != "service"}
        if extras:
            line += " " + " ".join(f"{k}={_fmt(v)}" for k, v in extras.items())
        return line


def _fmt(value) -> str:
    text = f"{value:.4g}" if isinstance(value, float) else str(value)
    return f'"{text}"' if " " in text else text


def setup_logging(service: str, level: str | None = None) -> logging.Logger:
    """Configure the root logger of this process for ``service`` and return its logger."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(KeyValueFormatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel((level or os.environ.get("OFA_LOG_LEVEL", "INFO")).upper())
    return logging.getLogger(f"ofa.{service}")
