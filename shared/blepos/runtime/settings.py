"""Service settings: pydantic-settings, environment prefix ``BLEPOS_``, plus CLI flags.

Precedence: CLI flag > environment (``BLEPOS_CONNECT='["tcp/10.0.0.2:7447"]'``,
``BLEPOS_SITE=site.yaml``) > default. Parsing happens only at the edge
(:func:`parse_settings`); ``main()`` functions receive built settings.

Help: ``--help`` shows the fields marked ``json_schema_extra={"cli": "main"}`` (the
few a user sets); ``--help-all`` adds the others under "advanced options". A
settings class without any main field shows every field. ``"required": True``
says "(required)" for a field the service checks itself (``--site``);
``"default_text"`` replaces a default that means nothing to a user (a factory);
``"metavar"`` names the value (FILE, URL).
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import textwrap
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import Field
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined
from pydantic_settings import BaseSettings, CliApp, CliSettingsSource, SettingsConfigDict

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

    site: Path | None = Field(None, description="site file (YAML or JSON): anchors, bounds, walls",
                              json_schema_extra={"cli": "main", "required": True, "metavar": "FILE"})
    site_id: str | None = Field(None, description="site id for the keys; default: the site file's site_id")
    prefix: str = Field("blepos", description="key prefix: keys are {prefix}/{site_id}/...")
    mode: Literal["client", "peer"] = Field("client", description="Zenoh session mode: client of a router, or peer",
                                            json_schema_extra={"cli": "main"})
    connect: list[str] = Field(
        [DEFAULT_ROUTER_ENDPOINT], description="Zenoh endpoints to connect to (the router); repeatable",
        json_schema_extra={"cli": "main", "metavar": "ENDPOINT"},
    )
    listen: list[str] = Field([], description="Zenoh endpoints to listen on (peer mode); repeatable",
                              json_schema_extra={"cli": "main", "metavar": "ENDPOINT"})
    zenoh_config: Path | None = Field(
        None, description="a Zenoh JSON5 config file applied first (TLS, auth); flags override it",
        json_schema_extra={"cli": "main", "metavar": "FILE"},
    )
    instance_id: str = Field(default_factory=_default_instance_id, description="id of this process in alive/ keys",
                             json_schema_extra={"default_text": "host name and process id, HOST-PID"})
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="log level",
                                                                    json_schema_extra={"cli": "main"})
    log_format: Literal["json", "text"] = Field("json", description="structured JSON logs or plain text",
                                                json_schema_extra={"cli": "main"})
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
        "Python's default, 700); higher spares a busy service collecting young objects its next call frees "
        "anyway (BENCHMARKS.md)",
    )
    intake: Literal["channel", "callback"] = Field(
        "channel",
        description="how samples reach the worker: 'channel' (Zenoh FIFO channels the worker empties between "
        "handler calls: no second Python thread) or 'callback' (Zenoh's callback thread queues each sample)",
    )


S = TypeVar("S", bound=BaseSettings)


def _extra(info: FieldInfo) -> dict[str, Any]:
    return info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}


def _has_main(cls: type[BaseSettings]) -> bool:
    return any(_extra(f).get("cli") == "main" for f in cls.model_fields.values())


def is_advanced(cls: type[BaseSettings], name: str) -> bool:
    """Whether ``--help`` leaves the field out (``--help-all`` lists it under "advanced options")."""
    return _has_main(cls) and _extra(cls.model_fields[name]).get("cli") != "main"


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (list, tuple)):
        return ",".join(map(str, value))
    return str(value)


def help_text(info: FieldInfo) -> str:
    """A field's help line: its description, then "(required)" or its default when that means something.

    Nothing is added when the description already speaks of the default, when the
    default is None or empty (the description says what unset means) or a factory
    without a ``default_text``.
    """
    text = info.description or ""
    extra = _extra(info)
    if extra.get("required"):
        note = "required"
    elif "default_text" in extra:
        note = f"default: {extra['default_text']}"
    elif info.default is PydanticUndefined or info.default is None or info.default in ([], (), ""):
        note = None
    elif re.search(r"default:|\(default", text):
        note = None
    else:
        note = f"default: {_show(info.default)}"
    return f"{text} ({note})" if text and note else (note or text)


def _metavar(type_name: str) -> str:
    """pydantic-settings' metavar of a type as a value name: int -> INT, list[str] -> STR, Path -> PATH."""
    inner = type_name[5:-1] if type_name.startswith("list[") and type_name.endswith("]") else type_name
    return inner.upper() if inner.isidentifier() else type_name


class _HelpAllAction(argparse.Action):
    """``--help-all``: print the help with the advanced options, then exit."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None, *, source):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)
        self.source = source

    def __call__(self, parser, namespace, values, option_string=None):
        src = self.source
        BleposCliSource(src.settings_cls, src.cli_prog_name, show_advanced=True).root_parser.print_help()
        parser.exit()


class BleposCliSource(CliSettingsSource):
    """pydantic-settings' CLI source with a help a user can read.

    Parsing is pydantic-settings' own (every flag and BLEPOS_* variable as
    before); only the help differs: the main fields first, the advanced ones
    behind ``--help-all`` (in their own group), "(required)" and meaningful
    defaults instead of "(default: null)" or "(default factory: ...)".
    """

    def __init__(self, settings_cls: type[BaseSettings], prog: str, show_advanced: bool = False) -> None:
        self._show_advanced = show_advanced
        self._advanced_group = None
        fields = settings_cls.model_fields
        self._n_advanced = sum(is_advanced(settings_cls, n) for n in fields)
        super().__init__(settings_cls, cli_prog_name=prog, cli_hide_none_type=True,
                         add_argument_method=self._add_arg,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
        parser = self.root_parser
        required = [f"--{n.replace('_', '-')} {_extra(f).get('metavar', n.upper())}" for n, f in fields.items()
                    if _extra(f).get("required")]
        parser.usage = " ".join(["%(prog)s", *required, "[options]"])
        if self._n_advanced and not show_advanced:
            parser.epilog = textwrap.fill(
                f"{self._n_advanced} advanced options (key names, limits, timeouts, queues, batching, tuning) "
                f"are not shown: `{prog} --help-all` lists them.", 79)

    def _add_arg(self, context: Any, *args: Any, **kwargs: Any) -> Any:
        """Every argument pydantic-settings adds passes here: its help, metavar and group are ours."""
        if kwargs.get("action") == "help":
            n = self._n_advanced
            kwargs["help"] = "show the main options and exit" if n else "show this help and exit"
            action = context.add_argument(*args, **kwargs)
            context.add_argument("--help-all", action=_HelpAllAction, source=self,
                                 help="show every option, the advanced ones too, and exit" if n else argparse.SUPPRESS)
            return action
        name = kwargs.get("dest")
        info = self.settings_cls.model_fields.get(name) if isinstance(name, str) else None
        if info is not None and kwargs.get("help") != argparse.SUPPRESS:
            advanced = is_advanced(self.settings_cls, name)
            if "metavar" in kwargs:
                kwargs["metavar"] = _extra(info).get("metavar") or _metavar(kwargs["metavar"])
            if advanced and not self._show_advanced:
                kwargs["help"] = argparse.SUPPRESS  # still parsed, just not listed
            else:
                kwargs["help"] = help_text(info).replace("%", "%%")
            if advanced and self._show_advanced:
                if self._advanced_group is None:
                    self._advanced_group = self.root_parser.add_argument_group(
                        "advanced options", "rarely needed: key names, limits, timeouts, queues, batching, tuning")
                context = self._advanced_group
        return context.add_argument(*args, **kwargs)


def parse_settings(cls: type[S], argv: list[str] | None, prog: str) -> S:
    """Build settings from CLI flags and BLEPOS_* environment variables (``--help`` explains)."""
    import sys

    cls.model_config["cli_prog_name"] = prog
    args = list(sys.argv[1:] if argv is None else argv)
    return CliApp.run(cls, cli_args=args, cli_settings_source=BleposCliSource(cls, prog))
