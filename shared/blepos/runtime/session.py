"""Zenoh sessions and publishing: the config of every process, a connect that a stop interrupts, BLOCK puts.

Rules from measurement (docs/architecture.md, "Zenoh rules"):
- sessions are always closed (``with``), never carried across fork;
- data hops publish with congestion control BLOCK (DROP loses data under load);
- multicast scouting is off, endpoints are explicit, and clients wait for
  the router (``connect/timeout_ms = -1``) and reconnect after it restarts;
  a service that waits says so every few seconds, with the endpoints it tries.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from blepos.runtime.settings import BusSettings
from blepos.wire import codec
from blepos.wire.schemas import Message

log = logging.getLogger("blepos.session")

WAIT_FIRST_S = 2.0
"""A service still waiting for the router this long after it began says so ..."""
WAIT_EVERY_S = 5.0
"""... and again at this interval until it is connected."""


def zenoh_config(
    mode: str = "client",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | None = None,
) -> zenoh.Config:
    """A Zenoh config with multicast scouting off and explicit endpoints."""
    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    connect, listen = list(connect), list(listen)
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
        # wait for the router instead of failing at start
        cfg.insert_json5("connect/timeout_ms", "-1")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    return cfg


def open_session(settings: BusSettings, stop: threading.Event | None = None) -> zenoh.Session | None:
    """Open a session from bus settings; use it as a context manager.

    With ``stop``: given up (None) once it is set while waiting for the router (:func:`open_until`);
    while it waits, a warning names the endpoints every few seconds.
    """
    cfg = zenoh_config(settings.mode, settings.connect, settings.listen,
                       str(settings.zenoh_config) if settings.zenoh_config else None)
    if stop is None:
        return zenoh.open(cfg)
    where = ", ".join(settings.connect) or "(no --connect endpoint)"

    def waiting(waited_s: float) -> None:
        log.warning(f"waiting for the Zenoh router at {where} ({waited_s:.0f} s so far; is `blepos router` "
                    f"running there? --connect or BLEPOS_CONNECT names another)",
                    extra={"event": "waiting_for_router", "connect": list(settings.connect),
                           "waited_s": round(waited_s, 1)})

    return open_until(cfg, stop, on_wait=waiting)


def open_until(config: zenoh.Config, stop: threading.Event, timeout_s: float | None = None,
               poll_s: float = 0.05, on_wait: Callable[[float], None] | None = None) -> zenoh.Session | None:
    """``zenoh.open(config)``, or None when ``stop`` is set before it returns.

    zenoh.open waits in native code while it connects (with ``connect/timeout_ms`` -1 until a
    router answers) and no signal interrupts it, so it runs in a daemon thread, left behind
    when stopped (a session it opens after that is closed at once). Raises what zenoh.open
    raised, or TimeoutError after ``timeout_s`` (a bound on top of zenoh's own timeout).
    ``on_wait(seconds waited)`` is called after :data:`WAIT_FIRST_S` and then every :data:`WAIT_EVERY_S`
    while zenoh.open has not returned.
    """
    lock = threading.Lock()
    box: dict[str, Any] = {}

    def work() -> None:
        try:
            session = zenoh.open(config)
        except BaseException as exc:  # noqa: BLE001 - raised in the caller's thread
            with lock:
                box["error"] = exc
            return
        with lock:
            keep = not box.get("abandoned")
            if keep:
                box["session"] = session
        if not keep:
            session.close()

    threading.Thread(target=work, name="zenoh-open", daemon=True).start()
    t_start = time.monotonic()
    deadline = None if timeout_s is None else t_start + timeout_s
    next_say = t_start + WAIT_FIRST_S
    while True:
        stopped = stop.wait(poll_s)
        if on_wait is not None and not stopped and time.monotonic() >= next_say and not box:
            next_say += WAIT_EVERY_S
            on_wait(time.monotonic() - t_start)
        with lock:
            if "session" in box or "error" in box:
                break
            timed_out = deadline is not None and time.monotonic() >= deadline
            if stopped or timed_out:
                box["abandoned"] = True
                if stopped:
                    return None
                raise TimeoutError(f"zenoh.open did not return within {timeout_s:g} s")
    if "error" in box:
        raise box["error"]
    if stop.is_set():
        box["session"].close()
        return None
    return box["session"]


class Publisher:
    """Publishes messages with BLOCK congestion control through cached per-key publishers."""

    def __init__(self, session: zenoh.Session, max_cached: int = 4096, block: bool = True):
        self._session = session
        self._cache: OrderedDict[str, Any] = OrderedDict()
        self._max = max_cached
        self._cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP

    def put(self, key: str, msg: Message | bytes, encoding: str = codec.ENCODING_MSGPACK) -> None:
        pub = self._cache.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, congestion_control=self._cc, encoding=encoding)
            self._cache[key] = pub
            if len(self._cache) > self._max:
                _, old = self._cache.popitem(last=False)
                old.undeclare()
        else:
            self._cache.move_to_end(key)
        pub.put(msg if isinstance(msg, bytes) else codec.encode(msg, encoding))

    def close(self) -> None:
        for pub in self._cache.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._cache.clear()
