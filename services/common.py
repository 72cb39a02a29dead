"""The shared edge of every service process: settings -> site -> keys -> handler -> runtime."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from blepos.runtime.logs import setup_logging
from blepos.runtime.service import ServiceRuntime
from blepos.wire.keys import Keys
from blepos.runtime.settings import BusSettings, parse_settings
from blepos.wire.site import Site, SiteError, load_site


class ConfigError(Exception):
    """A configuration problem the user must fix; printed without a traceback, exit code 2."""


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
    setup_logging(settings.log_level, settings.log_format)
    if settings.site is None:
        return fail(service, "no site file: give --site FILE (or BLEPOS_SITE)")
    try:
        site = load_site(settings.site)
        keys = Keys(settings.site_id or site.site_id, settings.prefix)
        handler, subscriptions, kw = build(settings, site, keys)
    except (SiteError, ConfigError, ValueError, OSError, ImportError) as exc:  # ImportError: a missing client
        return fail(service, str(exc))
    return ServiceRuntime(service, settings, keys, handler, subscriptions, **kw).run()
