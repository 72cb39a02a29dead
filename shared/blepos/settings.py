"""Service settings: pydantic-settings, environment prefix ``BLEPOS_``, plus CLI flags.

Precedence: CLI flag > environment (``BLEPOS_CONNECT='["tcp/10.0.0.2:7447"]'``,
``BLEPOS_SITE=site.yaml``) > default. Parsing happens only at the edge
(:func:`parse_settings`); ``main()`` functions receive built settings.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Literal, TypeVar

from pydantic import Field
from pydantic_settings import BaseSettings, CliApp, SettingsConfigDict

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def host_label() -> str:
    """This host's name as it starts a default instance id (key-chunk safe, at most 40 characters)."""
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40]
    return host or "host"


def _default_instance_id() -> str:
    return f"{host_label()}-{os.getpid()}"


class BusSettings(BaseSettings):
    """Settings every blepos process shares (Zenoh connection, site, logging)."""

    model_config = SettingsConfigDict(
        env_prefix="BLEPOS_",
        cli_kebab_case=True,
        cli_implicit_flags=True,
        extra="ignore",
        frozen=True,
    )

    site: Path | None = Field(None, description="site file (YAML or JSON): anchors, bounds, walls")
    site_id: str | None = Field(None, description="site id for the keys; default: the site file's site_id")
    prefix: str = Field("blepos", description="key prefix: keys are {prefix}/{site_id}/...")
    mode: Literal["client", "peer"] = Field("client", description="Zenoh session mode")
    connect: list[str] = Field(
        [DEFAULT_ROUTER_ENDPOINT], description="Zenoh endpoints to connect to (the router); repeatable"
    )
    listen: list[str] = Field([], description="Zenoh endpoints to listen on (peer mode); repeatable")
    zenoh_config: Path | None = Field(
        None, description="a Zenoh JSON5 config file applied first (TLS, auth); flags override it"
    )
    instance_id: str = Field(default_factory=_default_instance_id, description="id of this process in alive/ keys")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="log level")
    log_format: Literal["json", "text"] = Field("json", description="structured JSON logs or plain text")
    stats_interval_s: float = Field(10.0, ge=0.0, description="log counters every N s (0: never)")
    queue_capacity: int = Field(100_000, ge=1, description="bounded input queue; overflow is counted and reported")
    batch_interval_s: float = Field(
        0.02, ge=0.0, le=1.0,
        description="while inputs keep coming, a busy worker starts a handler call at most this often, s "
        "(one busy half of the time or more; a less busy one after a proportional part of it, an idle one "
        "at once): what arrives meanwhile is handled together and its outputs go to Zenoh in one burst, "
        "whose CPU per message falls steeply with the burst size; costs up to this much latency per hop",
    )
    bundle_max: int = Field(
        256, ge=1, le=4096,
        description="obs and los: the messages of one handler call for several targets leave in one Zenoh put "
        "of up to this many, on {kind}/bundle/{instance} (1: each on its own key, as a single one always does); "
        "a put costs the publisher, the router and every subscriber a fixed amount of CPU, whatever it carries",
    )
    gc_threshold: int = Field(
        10_000, ge=0,
        description="allocations between two generation-0 runs of Python's cyclic garbage collector (0: "
        "Python's default, 700): at the default, a localizer filtering hundreds of targets per call spent "
        "~14 us of CPU a scan at 2,000 scans/s (one part in 25) collecting young objects that its next call "
        "freed anyway",
    )
    intake: Literal["channel", "callback"] = Field(
        "channel",
        description="how samples reach the worker: 'channel' (Zenoh FIFO channels the worker empties between "
        "handler calls: no second Python thread) or 'callback' (Zenoh's callback thread queues each sample)",
    )


S = TypeVar("S", bound=BaseSettings)


def parse_settings(cls: type[S], argv: list[str] | None, prog: str) -> S:
    """Build settings from CLI flags and BLEPOS_* environment variables (``--help`` explains)."""
    import sys

    cls.model_config["cli_prog_name"] = prog
    return CliApp.run(cls, cli_args=list(sys.argv[1:] if argv is None else argv))
