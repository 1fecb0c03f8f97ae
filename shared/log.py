"""Structured logging: one logfmt line per event on stderr (journald keeps it as is).

    2026-12-13T16:50:01.123Z level=INFO service=phase event="model loaded" path=models/phase.pt
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any

_configured = False


def _quote(value: Any) -> str:
    text = str(value)
    if text == "" or any(c in text for c in ' ="\n'):
        return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return text


class _LogfmtFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        fields = getattr(record, "fields", {})
        parts = [
            f"{stamp}.{int(record.msecs):03d}Z",
            f"level={record.levelname}",
            f"service={_quote(record.name)}",
            f"event={_quote(record.getMessage())}",
        ]
        parts += [f"{k}={_quote(v)}" for k, v in fields.items()]
        if record.exc_info:
            parts.append(f"exc={_quote(self.formatException(record.exc_info))}")
        return " ".join(parts)


def configure(level: str = "INFO") -> None:
    global _configured
    root = logging.getLogger()
    if not _configured:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_LogfmtFormatter())
        root.handlers[:] = [handler]
        _configured = True
    root.setLevel(level)


def log_to_file(path: Path) -> None:
    """Also write every line to `path` (appended), as on stderr."""
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(_LogfmtFormatter())
    logging.getLogger().addHandler(handler)


class ServiceLogger:
    """`log.info("event", key=value, ...)`: the event text plus structured fields."""

    def __init__(self, service: str) -> None:
        self._logger = logging.getLogger(service)

    def _log(self, level: int, event: str, exc_info: bool = False, **fields: Any) -> None:
        if self._logger.isEnabledFor(level):
            self._logger.log(level, event, extra={"fields": fields}, exc_info=exc_info)

    def debug(self, event: str, **fields: Any) -> None:
        self._log(logging.DEBUG, event, **fields)

    def info(self, event: str, **fields: Any) -> None:
        self._log(logging.INFO, event, **fields)

    def warning(self, event: str, **fields: Any) -> None:
        self._log(logging.WARNING, event, **fields)

    def error(self, event: str, exc_info: bool = False, **fields: Any) -> None:
        self._log(logging.ERROR, event, exc_info=exc_info, **fields)


def get_logger(service: str) -> ServiceLogger:
    configure_default()
    return ServiceLogger(service)


def configure_default() -> None:
    if not _configured:
        configure()
