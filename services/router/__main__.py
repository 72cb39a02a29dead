"""``blepos router``: a Zenoh router in this Python process, for laptops, tests and the demo.

In docker-compose the official eclipse/zenoh router image is used instead
(deploy/zenoh/); both speak the same protocol, so services do not care.
"""

from __future__ import annotations

import logging
import sys
import threading
from pathlib import Path

import zenoh
from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from blepos.runtime.logs import setup_logging
from blepos.runtime.session import zenoh_config
from blepos.runtime.settings import parse_settings
from blepos.runtime.signals import on_signals

log = logging.getLogger("blepos.router")


class RouterSettings(BaseSettings):
    """
    blepos router: run an embedded Zenoh router (zenoh-python, mode "router").

    Services connect to it as clients (their default --connect is tcp/127.0.0.1:7447).
    Multicast scouting is off; listen endpoints are explicit. A Zenoh JSON5 config file
    (access control, user/password, TLS) can be applied with --zenoh-config.
    Flags are also BLEPOS_* environment variables (BLEPOS_LISTEN='["tcp/0.0.0.0:7447"]').
    """

    model_config = SettingsConfigDict(env_prefix="BLEPOS_", cli_kebab_case=True, cli_implicit_flags=True,
                                      extra="ignore", frozen=True)

    listen: list[str] = Field(["tcp/127.0.0.1:7447"], description="endpoints to listen on; repeatable")
    connect: list[str] = Field([], description="other routers to mesh with; repeatable")
    zenoh_config: Path | None = Field(None, description="Zenoh JSON5 config file applied first")
    log_level: str = Field("INFO", description="log level")
    log_format: str = Field("json", description="json or text")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        s = parse_settings(RouterSettings, argv, "blepos router")
    except ValidationError as exc:
        print(f"blepos router: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    setup_logging(s.log_level, s.log_format)
    stop = threading.Event()
    on_signals(stop.set)
    cfg = zenoh_config("router", s.connect, s.listen, str(s.zenoh_config) if s.zenoh_config else None)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        print(f"blepos router: cannot start on {s.listen}: {exc}", file=sys.stderr)
        return 2
    with session:
        log.info("router started", extra={"event": "start", "listen": s.listen, "zid": str(session.info.zid())})
        while not stop.wait(0.5):
            pass
    log.info("router stopped", extra={"event": "stop"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
