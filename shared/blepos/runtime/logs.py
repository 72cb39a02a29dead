"""Log lines of the processes: JSON objects (the default) or text with the records' extra fields."""

from __future__ import annotations

import json
import logging
from typing import Any


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, message and any ``extra`` fields."""

    _skip = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 3), "level": record.levelname, "logger": record.name,
               "msg": record.getMessage()}
        out.update({k: v for k, v in record.__dict__.items() if k not in self._skip})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class TextFormatter(logging.Formatter):
    """:func:`setup_logging`'s plain text line, with the record's ``extra`` fields as ``key=value`` after the message.

    ``counters: received=4314 published=717 cpu_s.handle=1.2 ...`` instead of a bare
    ``counters``; nested dicts are flattened with dots, ``event`` (the JSON format's
    category) is left out.
    """

    _skip = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime", "event"}

    @staticmethod
    def _pairs(prefix: str, value: Any):
        if isinstance(value, dict):
            for k, v in value.items():
                yield from TextFormatter._pairs(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, str) and value and not any(c.isspace() or c in "\"=" for c in value):
            yield f"{prefix}={value}"
        else:
            yield f"{prefix}={json.dumps(value, default=str)}"

    def formatMessage(self, record: logging.LogRecord) -> str:
        extra = {k: v for k, v in record.__dict__.items() if k not in self._skip and not k.startswith("_")}
        if extra:
            record.message = f"{record.message}: " + " ".join(p for k, v in extra.items() for p in self._pairs(k, v))
        return super().formatMessage(record)


def setup_logging(level: str = "INFO", fmt: str = "json") -> None:
    """Configure the root logger (call from a process's edge only): JSON lines, or text lines that carry the
    records' extra fields (:class:`TextFormatter`)."""
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else
                         TextFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
