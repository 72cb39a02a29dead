"""The shared edge of every service process: settings -> site -> keys -> handler -> runtime."""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from blepos.bus import ServiceRuntime, setup_logging
from blepos.keys import Keys
from blepos.settings import BusSettings, parse_settings
from blepos.site import Site, SiteError, load_site


class ConfigError(Exception):
    """A configuration problem the user must fix; printed without a traceback, exit code 2."""


class TextFormatter(logging.Formatter):
    """bus.setup_logging's plain text line, with the record's ``extra`` fields as ``key=value`` after the message.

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


def setup_service_logging(level: str, fmt: str) -> None:
    """:func:`blepos.bus.setup_logging`, the text format carrying the extra fields (:class:`TextFormatter`)."""
    setup_logging(level, fmt)
    if fmt == "text":
        for h in logging.getLogger().handlers:
            old = h.formatter
            h.setFormatter(TextFormatter(getattr(old, "_fmt", None), getattr(old, "datefmt", None)))


def fail(service: str, msg: str) -> int:
    print(f"blepos {service}: {msg}", file=sys.stderr)
    return 2


def run_service(
    service: str,
    settings_cls: type[BusSettings],
    argv: list[str] | None,
    build: Callable[[Any, Site, Keys], tuple[Any, list[str], dict]],
) -> int:
    """Parse settings, load the site, build (handler, subscriptions, runtime kwargs), run until stopped.

    Returns 0 on a clean stop and 2 on a configuration error (bad flag, missing
    or invalid site file, ...), with the reason on stderr.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        settings = parse_settings(settings_cls, argv, f"blepos {service}")
    except ValidationError as exc:
        return fail(service, f"invalid settings:\n{exc}")
    setup_service_logging(settings.log_level, settings.log_format)
    if settings.site is None:
        return fail(service, "no site file: give --site FILE (or BLEPOS_SITE)")
    try:
        site = load_site(settings.site)
        keys = Keys(settings.site_id or site.site_id, settings.prefix)
        handler, subscriptions, kw = build(settings, site, keys)
    except (SiteError, ConfigError, ValueError, OSError) as exc:
        return fail(service, str(exc))
    return ServiceRuntime(service, settings, keys, handler, subscriptions, **kw).run()
