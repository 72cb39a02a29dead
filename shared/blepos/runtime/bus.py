"""The one Zenoh layer: session config, publishing, and the service runtime.

Rules from measurement (docs/architecture.md, "Zenoh rules"):
- sessions are always closed (``with``), never carried across fork;
- samples wait in Zenoh's own FIFO channels, which the one worker empties into
  its bounded queue between handler calls (no second Python thread fighting
  the worker for the GIL); overflow is counted and reported, never silent;
- data hops publish with congestion control BLOCK (DROP loses data under load);
- multicast scouting is off, endpoints are explicit, and clients wait for
  the router (``connect/timeout_ms = -1``) and reconnect after it restarts;
- the obs (los) that one handler call makes for several targets leave in one
  put, as columns (:class:`~blepos.wire.schemas.Columns`, :func:`plan_puts`); a receiving
  handler takes bundles apart first (:func:`unbundle`), tools use
  :func:`sample_items`. A put costs each process it passes a fixed amount
  of CPU, whatever it carries.

A service is a *handler* (pure: decoded input -> messages to publish, testable
without Zenoh) run by :class:`ServiceRuntime`, which owns the session, the
liveliness token, signals, counters and error reports.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import zenoh

from blepos.wire import codec
from blepos.wire.keys import BUNDLE_KINDS, Keys, bundle_head, valid_chunk
from blepos.wire.schemas import ErrorReport, Message, ServiceStats
from blepos.runtime.settings import BusSettings
from blepos.runtime.signals import on_signals

log = logging.getLogger("blepos")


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

    With ``stop``: given up (None) once it is set while waiting for the router (:func:`open_until`).
    """
    cfg = zenoh_config(settings.mode, settings.connect, settings.listen,
                       str(settings.zenoh_config) if settings.zenoh_config else None)
    return zenoh.open(cfg) if stop is None else open_until(cfg, stop)


def open_until(config: zenoh.Config, stop: threading.Event, timeout_s: float | None = None,
               poll_s: float = 0.05) -> zenoh.Session | None:
    """``zenoh.open(config)``, or None when ``stop`` is set before it returns.

    zenoh.open waits in native code while it connects (with ``connect/timeout_ms`` -1 until a
    router answers) and no signal interrupts it, so it runs in a daemon thread, left behind
    when stopped (a session it opens after that is closed at once). Raises what zenoh.open
    raised, or TimeoutError after ``timeout_s`` (a bound on top of zenoh's own timeout).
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
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        stopped = stop.wait(poll_s)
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


def encoding_of(sample: zenoh.Sample) -> str:
    return str(sample.encoding)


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


LIVELINESS_PUT = "blepos/liveliness-put"
"""``Incoming.encoding`` of a liveliness token that appeared (see ``ServiceRuntime(liveliness=...)``)."""
LIVELINESS_DELETE = "blepos/liveliness-delete"
"""``Incoming.encoding`` of a liveliness token that went away."""


class Incoming(NamedTuple):
    """A received sample, copied out of Zenoh.

    ``t_recv_s``: when the worker took it from Zenoh's channel (the default intake, at most one
    batch interval and one handler call after it arrived) or when the callback queued it.
    A named tuple: one is made for every sample and every bundle row, in a third of a frozen
    dataclass's time.
    """

    key: str
    payload: bytes
    encoding: str
    t_recv_s: float
    row: Any = None
    """Row ``i`` of a :class:`~blepos.wire.schemas.Columns` bundle, ``(codec.ColumnRows, i)``, built when
    read (:func:`decode_incoming`; ``payload`` is empty)."""


def decode_incoming(tp: type, inc: Incoming) -> Any:
    """The ``tp`` message ``inc`` carries: a bundle row's (built and checked now), or its payload
    decoded (:func:`blepos.wire.codec.decode`). Raises :class:`~blepos.wire.codec.DecodeError`."""
    if inc.row is None:
        return codec.decode(tp, inc.payload, inc.encoding)
    rows, i = inc.row
    r = rows.row(i)
    if r.error is not None:
        raise r.error
    if type(r.message) is not tp:
        raise codec.DecodeError("schema", f"a {type(r.message).__name__} where a {tp.__name__} belongs")
    return r.message


def incoming_error(inc: Incoming) -> codec.DecodeError | None:
    """Why the bundle row ``inc`` carries is not a valid message (None: it is, or ``inc`` is no row)."""
    return None if inc.row is None else inc.row[0].row(inc.row[1]).error


def incoming_curves(inc: Incoming, dtype: Any) -> Any:
    """The LOS curves of the los bundle row ``inc`` carries, as its message's ``curves_array(dtype)``
    would give them (converted once for the whole bundle); None when ``inc`` is no such row."""
    return None if inc.row is None else inc.row[0].curves(inc.row[1], dtype)


def peek_incoming_t_s(inc: Incoming) -> float | None:
    """``t_s`` of what ``inc`` carries without decoding it (:func:`blepos.wire.codec.peek_t_s`), or None."""
    if inc.row is None:
        return codec.peek_t_s(inc.payload, inc.encoding)
    rows, i = inc.row
    return rows.t_s_of(i)


@dataclass
class Outgoing:
    key: str
    message: Message


class Handler(Protocol):
    """What a service implements; no Zenoh inside, so it is unit-testable.

    Optional attribute ``linger_s``: how long the runtime's worker, woken from
    idle by one sample, waits for more before calling ``handle`` (default: the
    runtime's ``linger_s``, 0).
    """

    def handle(self, batch: list[Incoming], now_s: float) -> list[Outgoing]: ...

    def tick(self, now_s: float) -> list[Outgoing]: ...

    def counters(self) -> dict[str, Any]: ...


class Input(Protocol):
    """An input from outside Zenoh (e.g. an MQTT subscription) that feeds a service's queue.

    ``start(submit)`` begins delivering :class:`Incoming` items through ``submit``
    (which never blocks and returns False when the queue was full) and returns
    once the input is ready or gave up waiting; ``stop()`` ends delivery. Both
    run on the runtime's thread: ``start`` before the liveliness token is
    declared, ``stop`` before the final drain, so nothing it accepted is lost.
    """

    def start(self, submit: Callable[[Incoming], bool]) -> None: ...

    def stop(self) -> None: ...


BUNDLE_MAX_BYTES = 1 << 20
"""A bundle is closed once its items reach this many bytes (a quarter of what a receiver decodes)."""


_ROW_BYTES = 64  # a row's share of a Columns bundle besides its ids and curves, bytes (about)


def _same_bundle(first: Message, msg: Message) -> bool:
    """Whether ``msg`` may join the Columns bundle that ``first`` opened (los: one grid and model)."""
    a, b = first.__dict__, msg.__dict__
    ga, gb = a.get("distance_grid"), b.get("distance_grid")
    return (ga is gb or ga == gb) and a.get("model_version") == b.get("model_version")


def plan_puts(out: list[Outgoing], keys: Keys, instance_id: str,
              max_items: int) -> list[tuple[str, Message | bytes, int]]:
    """The puts that publish ``out``: ``(key, message or bytes, messages carried)``, in its order.

    The obs (or los) of several targets go in bundles of up to ``max_items``
    (:class:`~blepos.wire.schemas.Columns` on :meth:`Keys.bundle`), each where the
    first of its kind was (los of another distance grid or model version open
    a new one); one alone, and every other message, goes on its own key.
    ``max_items`` 1 bundles nothing.
    """
    if max_items <= 1 or len(out) < 2:
        return [(o.key, o.message, 1) for o in out]
    slots: list[Outgoing | str] = []  # a message, or the kind of a bundle group at its first message
    groups: dict[str, list[tuple[str, Message]]] = {}
    for o in out:
        kind = o.message.key_kind
        if kind in BUNDLE_KINDS:
            head = f"{keys.base}/{kind}/"
            target = o.key[len(head):]
            if o.key.startswith(head) and "/" not in target:
                g = groups.get(kind)
                if g is None:
                    g = groups[kind] = []
                    slots.append(kind)
                g.append((target, o.message))
                continue
        slots.append(o)
    puts: list[tuple[str, Message | bytes, int]] = []
    for slot in slots:
        if not isinstance(slot, str):
            puts.append((slot.key, slot.message, 1))
            continue
        group = groups[slot]
        if len(group) == 1:
            target, msg = group[0]
            puts.append((keys.key(slot, target), msg, 1))
            continue
        key = keys.bundle(slot, instance_id)
        rows: list[Message] = []
        size = 0
        for _, msg in group:
            d = msg.__dict__
            b = _ROW_BYTES + 40 * (len(d["anchor_ids"]) + len(d["source_ids"])) + len(d.get("los_curves", b""))
            if rows and (len(rows) >= max_items or size + b > BUNDLE_MAX_BYTES or not _same_bundle(rows[0], msg)):
                puts.append((key, codec.encode_columns(rows), len(rows)))
                rows, size = [], 0
            rows.append(msg)
            size += b
        puts.append((key, codec.encode_columns(rows), len(rows)))
    return puts


def unbundle(batch: list[Incoming], keys: Keys) -> tuple[list[Incoming], list[tuple[Incoming, codec.DecodeError]]]:
    """``batch`` with every bundle replaced by its messages, each an :class:`Incoming` as if it had
    come alone on ``{kind}/{target}`` (the bundle's receive time), in order; and the bundles that
    could not be read, with the reason (to reject). A row of a :class:`~blepos.wire.schemas.Columns`
    bundle is built when read (``Incoming.row``, :func:`decode_incoming`: its message, or the
    reason it is none); an item of a :class:`~blepos.wire.schemas.Bundle` carries its bytes. A batch
    without bundles is returned as it is."""
    items: list[Incoming] | None = None
    bad: list[tuple[Incoming, codec.DecodeError]] = []
    for n, inc in enumerate(batch):
        # a row already taken apart that had no target id to put in a key keeps the bundle's key
        kind = keys.bundle_kind(inc.key) if inc.row is None else None
        if kind is None:
            if items is not None:
                items.append(inc)
            continue
        if items is None:
            items = batch[:n]
        try:
            items += _bundle_incoming(f"{keys.base}/{kind}/", kind, inc)
        except codec.DecodeError as exc:
            bad.append((inc, exc))
    return (batch if items is None else items), bad


def _bundle_incoming(head: str, kind: str, inc: Incoming) -> list[Incoming]:
    # a bundle is msgpack whatever encoding it came with (JSON has no bytes)
    rows = codec.read_bundle(inc.payload, kind)
    t, m = inc.t_recv_s, codec.ENCODING_MSGPACK
    if isinstance(rows, codec.ColumnRows):
        # a row whose target id cannot be in a key comes on the bundle's key (and is refused when read)
        return [Incoming(head + tid if valid_chunk(tid) else inc.key, b"", m, t, (rows, i))
                for i, tid in enumerate(rows.target_ids)]
    return [Incoming(head + target, payload, m, t) for target, payload in rows]


def sample_items(key: str, payload: bytes) -> list[tuple[str, bytes]]:
    """``(key, payload)`` of each message a received sample carries: the messages of a bundle under
    their own keys (a Columns row as msgpack: its message, or the plain map of one that is not
    valid), or the sample itself. For subscribers outside the services (tools, tests): raises
    :class:`~blepos.wire.codec.DecodeError` for a bundle that cannot be read."""
    head = bundle_head(key)
    if head is None:
        return [(key, payload)]
    rows = codec.read_bundle(payload, head.rstrip("/").rpartition("/")[2])
    if isinstance(rows, codec.ColumnRows):
        out = []
        for i in range(len(rows)):
            r = rows.row(i)
            out.append((head + str(r.target_id),
                        codec.encode(r.message) if r.message is not None else codec.encode_plain(r.raw)))
        return out
    return [(head + t, p) for t, p in rows]


@dataclass
class Rejections:
    """Counts rejected input by reason and builds the ErrorReport for each one."""

    service: str
    keys: Keys
    by_reason: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def reject(self, reason: str, detail: str, key: str, now_s: float, source_id: str | None = None,
               count: int = 1) -> Outgoing:
        self.by_reason[reason] = self.by_reason.get(reason, 0) + count
        rep = ErrorReport(service=self.service, t_s=max(now_s, 0.0), reason_code=reason, detail=detail,
                          key=key, source_id=source_id, count_rejected_total=self.total)
        return Outgoing(rep.key_expr(self.keys), rep)


class ServiceRuntime:
    """Runs a handler on a Zenoh session until SIGTERM/SIGINT or :meth:`stop`.

    subscriptions: key expressions whose samples go to ``handler.handle`` in
    batches (everything queued when the worker wakes, up to ``batch_max``).
    A bundle is taken apart as it enters the queue: the queue's bound,
    ``batch_max`` and ``received`` count the messages it carries. What one
    handler call returns is published by :func:`plan_puts` (obs and los of
    several targets in bundles of up to ``settings.bundle_max``).
    How samples reach the queue is ``settings.intake``:

    - ``"channel"`` (default): each subscription has a Zenoh FIFO channel of
      ``queue_capacity`` samples, which the worker empties into its queue
      before every handler call, so samples are counted (queued, or dropped as
      overflow) between calls, not as they arrive. Idle, the worker looks
      again after a tenth of the time it has been idle (0.25-20 ms). Only a
      handler stuck for a whole channel's worth of samples pushes back on Zenoh.
    - ``"callback"``: Zenoh's callback thread queues each sample as it arrives:
      more CPU per scan and a higher latency than ``"channel"``, because that
      thread and the worker take the GIL in turns.
    ``settings.batch_interval_s`` (default 20 ms): while inputs keep coming, a
    handler call starts at most this often (:meth:`batch_wait_s`: the whole
    interval for a worker busy half the time or more, a proportional part of
    it for a less busy one), so each takes what arrived since the last and its
    outputs leave in one burst. Zenoh's CPU per message falls steeply with the
    burst size, and each handler call has a fixed cost (large live: caches
    gone cold while the other processes ran), so fewer, larger calls cost less
    CPU per scan. After a pause the first input is handled at once.
    linger_s: a worker woken from idle by one sample first waits this long for
    more (default 0: no wait). Worth it only for a handler with a large fixed
    cost per call, which then sets its own ``linger_s`` (the localizer: one
    filter update per batch); in ingest and the classifier a linger adds
    latency without raising the maximum rate.
    The counters include ``batches`` (handle calls) and ``busy_share`` (the
    share of time the worker spent in the handler lately, an EWMA over ~1 s).
    queryables: key expression -> function returning the message to reply.
    liveliness: key expressions of liveliness tokens to watch (history
    included): each token that appears or goes away reaches ``handle`` as an
    :class:`Incoming` with an empty payload and the encoding
    :data:`LIVELINESS_PUT` or :data:`LIVELINESS_DELETE` (the localizers share
    their targets this way).
    A handler with a ``wanted_subscriptions()`` method (returning a frozenset of key expressions)
    gets those subscribed on demand: the runtime asks after every handle and tick, declares the
    new ones and undeclares the ones no longer wanted (the localizer's obs/** fallback).
    """

    def __init__(
        self,
        service: str,
        settings: BusSettings,
        keys: Keys,
        handler: Handler,
        subscriptions: list[str],
        *,
        queryables: dict[str, Callable[[], Message | None]] | None = None,
        announce: list[Callable[[], Message]] | None = None,
        initial_queries: list[str] | None = None,
        inputs: list[Input] | None = None,
        liveliness: list[str] | None = None,
        tick_interval_s: float = 0.1,
        batch_max: int = 512,
        linger_s: float = 0.0,
    ):
        self.service = service
        self.settings = settings
        self.keys = keys
        self.handler = handler
        self.subscriptions = subscriptions
        self.queryables = queryables or {}
        self.announce = announce or []
        self.initial_queries = initial_queries or []
        self.liveliness = liveliness or []
        self.inputs = inputs or []
        self.tick_interval_s = tick_interval_s
        self.batch_max = batch_max
        # a handler with a large fixed cost per call (the localizer's filter update) asks for more
        self.linger_s = float(getattr(handler, "linger_s", linger_s))
        self.busy = 0.0  # share of the time in handle/tick lately (EWMA over ~1 s)
        self.batches = 0  # handle() calls
        self._session: zenoh.Session | None = None
        self._on_demand: dict[str, Any] = {}  # key -> subscriber declared for handler.wanted_subscriptions()
        self._t_loop = self._t_input = time.time()  # the loop's last pass, the last handled input
        self._capacity = settings.queue_capacity
        self._queue: deque[Incoming] = deque()  # bounded by _capacity in _accept
        self._lock = threading.Lock()  # the queue's bound and the counts, shared with callback threads
        self._wake = threading.Event()  # set by submit: the worker stops waiting
        self._channels: list[Any] = []  # subscribers with a FIFO channel (intake "channel")
        self._stop = threading.Event()
        self._t_start = time.time()
        # the worker thread's CPU seconds by step (the process's other threads are Zenoh's)
        self._cpu = {"intake": 0.0, "handle": 0.0, "publish": 0.0, "tick": 0.0}
        self._cpu0 = time.process_time()
        self._gc = {"collections": 0, "s": 0.0}  # the cyclic garbage collector's runs and their CPU time
        self._gc_t0 = 0.0
        self.received = 0
        self.overflow = 0
        self.published = 0  # messages (a bundle counts what it carries)
        self.bundles = 0  # puts of bundles (keys.Keys.bundle)
        self.bundles_received = 0  # bundles taken apart on intake (received counts their messages)
        self.publish_errors = 0

    # ---------------------------------------------------------------- control
    def stop(self, *_args) -> None:
        self._stop.set()
        self._wake.set()

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            on_signals(self.stop)  # not signal.signal: see blepos.runtime.signals

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # never block here: copy out and hand over
        self._accept(self._expand(_incoming(sample, time.time())))
        self._wake.set()

    def _expand(self, inc: Incoming) -> list[Incoming]:
        """A sample as the messages it carries: a bundle's items in its place (so the queue's bound
        and ``batch_max`` count messages, not puts), anything else as it is. A bundle that cannot be
        read stays whole: the handler's :func:`unbundle` rejects it with the reason."""
        if self.keys.bundle_kind(inc.key) is None:
            return [inc]
        items, bad = unbundle([inc], self.keys)
        if bad:
            return [inc]
        self.bundles_received += 1
        return items

    def _on_gc(self, phase: str, _info: dict) -> None:
        # in whichever thread allocated: the worker nearly always (Zenoh's threads run no Python)
        if phase == "start":
            self._gc_t0 = time.thread_time()
        else:
            self._gc["collections"] += 1
            self._gc["s"] += max(0.0, time.thread_time() - self._gc_t0)

    def submit(self, item: Incoming) -> bool:
        """Queue an input that did not come through Zenoh (see :class:`Input`); never blocks.

        Counted as received, or as overflow (returns False) when the queue is full.
        """
        accepted = self._accept([item]) == 1
        self._wake.set()
        return accepted

    def _accept(self, items: list[Incoming]) -> int:
        """Queue what fits under the capacity, count the rest as overflow; returns how many were queued."""
        with self._lock:
            n = min(len(items), max(0, self._capacity - len(self._queue)))
            self._queue.extend(items if n == len(items) else items[:n])
            self.received += n
            self.overflow += len(items) - n
        return n

    def _subscribe(self, session: zenoh.Session, key: str, on_demand: bool = False) -> Any:
        if self.settings.intake == "callback":
            return session.declare_subscriber(key, self._on_sample)
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(self._capacity))
        # the channels are emptied one after another, on-demand ones first: they carry what the fixed
        # ones are computed from (the localizer's obs/**, whose los/** the classifier publishes later),
        # so a take keeps the order in which the two were published
        if on_demand:
            self._channels.insert(0, sub)
        else:
            self._channels.append(sub)
        return sub

    def _unsubscribe(self, sub: Any) -> None:
        if sub in self._channels:
            self._take()
            self._channels.remove(sub)
        sub.undeclare()

    def _take(self) -> int:
        """Move what the Zenoh channels hold into the queue (intake "channel"); returns how many moved."""
        moved = 0
        now = time.time()
        for sub in self._channels:
            items: list[Incoming] = []
            # at most one channel's worth: a channel filling as fast as it is emptied cannot hold the worker
            for _ in range(self._capacity):
                sample = sub.try_recv()
                if sample is None:
                    break
                items += self._expand(_incoming(sample, now))
            if items:
                self._accept(items)
                moved += len(items)
        return moved

    def _on_alive(self, sample: zenoh.Sample) -> None:
        kind = LIVELINESS_DELETE if sample.kind == zenoh.SampleKind.DELETE else LIVELINESS_PUT
        self.submit(Incoming(str(sample.key_expr), b"", kind, time.time()))

    def counters(self) -> dict[str, Any]:
        return {
            "service": self.service,
            "received": self.received,
            "bundles_received": self.bundles_received,
            "queue_overflow": self.overflow,
            "queue_depth": len(self._queue),
            "published": self.published,
            "bundles_published": self.bundles,
            "publish_errors": self.publish_errors,
            "batches": self.batches,
            "busy_share": round(self.busy, 3),
            "cpu_s": {**{k: round(v, 3) for k, v in self._cpu.items()},
                      "process": round(time.process_time() - self._cpu0, 3)},
            "gc": {"collections": self._gc["collections"], "s": round(self._gc["s"], 3)},
            **self.handler.counters(),
        }

    def stats(self) -> ServiceStats:
        """The counters as a message (the reply of ``stats/{service}/{instance}``)."""
        now = time.time()
        return ServiceStats(service=self.service, instance_id=self.settings.instance_id, t_s=now,
                            uptime_s=max(0.0, now - self._t_start),
                            counters={k: v for k, v in self.counters().items() if k != "service"})

    # ------------------------------------------------------------------- run
    def run(self) -> int:
        self.install_signal_handlers()
        alive_key = self.keys.alive(self.service, self.settings.instance_id)
        # waits for the router as long as it takes (docker-compose starts everything at once),
        # but not past a SIGTERM/SIGINT
        session = open_session(self.settings, stop=self._stop)
        if session is None:
            log.info("service stopped while connecting", extra={"event": "stop", "service": self.service})
            return 0
        with session:
            pub = Publisher(session)
            # subscribe first, then announce: whoever waits for the liveliness token
            # may publish right away
            subs = [self._subscribe(session, k) for k in self.subscriptions]
            queryables = {**self.queryables, self.keys.stats(self.service, self.settings.instance_id): self.stats}
            qbls = [session.declare_queryable(k, self._make_reply(fn)) for k, fn in queryables.items()]
            subs += [session.liveliness().declare_subscriber(k, self._on_alive, history=True)
                     for k in self.liveliness]
            self._session = session
            self._sync_on_demand()
            started: list[Input] = []
            try:
                for inp in self.inputs:
                    inp.start(self.submit)
                    started.append(inp)
            except BaseException:
                for inp in started:
                    inp.stop()
                raise
            token = session.liveliness().declare_token(alive_key)
            # state that was published before we started (e.g. the classifier's model info): ask the
            # queryables; replies enter the same queue as samples. A client that has just connected may
            # not know the queryable yet (its get then ends with no reply): unanswered keys are asked
            # again in the background until they are answered.
            unanswered = [k for k in self.initial_queries if not self._query_into_queue(session, k)]
            retry = None
            if unanswered:
                retry = threading.Thread(target=self._retry_queries, args=(session, unanswered),
                                         name=f"{self.service}-queries", daemon=True)
                retry.start()
            for fn in self.announce:
                msg = fn()
                self._publish(pub, [Outgoing(msg.key_expr(self.keys), msg)])
            # what exists now (modules, schemas, the model) lives as long as the process: keep it out
            # of the garbage collector's full passes, which otherwise take ~20 ms each (a latency spike)
            gc.freeze()
            if self.settings.gc_threshold:
                _, g1, g2 = gc.get_threshold()
                gc.set_threshold(self.settings.gc_threshold, g1, g2)
            gc.callbacks.append(self._on_gc)
            log.info("service started", extra={"event": "start", "service": self.service,
                                                "subscriptions": self.subscriptions, "alive": alive_key})
            prof = _profiler_from_env()
            try:
                self._loop(pub)
            finally:
                gc.callbacks.remove(self._on_gc)
                if prof is not None:
                    _dump_profile(prof, self.service)
                if retry is not None:
                    retry.join(5.0)  # it sees the stop flag within one query's timeout
                for inp in started:
                    inp.stop()
                for s in subs + qbls + list(self._on_demand.values()):
                    self._unsubscribe(s)
                self._on_demand.clear()
                self._session = None
                # flush what is still queued so no accepted sample is lost on shutdown
                self._drain(pub, final=True)
                token.undeclare()
                pub.close()
                log.info("service stopped", extra={"event": "stop", **self.counters()})
        return 0

    def _query_into_queue(self, session: zenoh.Session, key: str, timeout_s: float = 2.0,
                          log_miss: bool = True) -> bool:
        """Ask ``key``'s queryables once; their replies go into the queue. True if any answered."""
        answered = False
        try:
            for reply in session.get(key, timeout=timeout_s):
                if reply.ok is not None:
                    s = reply.ok
                    self.submit(_incoming(s, time.time()))
                    answered = True
        except Exception:  # noqa: BLE001 - nobody answering is normal at start
            pass
        if not answered and log_miss:
            log.info("initial query got no answer (asked again in the background)",
                     extra={"event": "query", "key": key})
        return answered

    def _retry_queries(self, session: zenoh.Session, keys: list[str], every_s: float = 0.5,
                       give_up_s: float = 60.0) -> None:
        """Ask the unanswered keys again until each is answered, the service stops or ``give_up_s``
        passed (whatever it asks is also published when it changes: the query is only for a start)."""
        t_end = time.time() + give_up_s
        while keys and not self._stop.wait(every_s) and time.time() < t_end:
            keys = [k for k in keys if not self._query_into_queue(session, k, timeout_s=1.0, log_miss=False)]

    def _make_reply(self, fn):
        def reply(query: zenoh.Query) -> None:
            try:
                msg = fn()
                if msg is not None:
                    query.reply(msg.key_expr(self.keys), codec.encode(msg), encoding=codec.ENCODING_MSGPACK)
            except Exception:  # noqa: BLE001 - a failed reply must not kill the service
                log.exception("query reply failed", extra={"event": "query_error"})

        return reply

    def _sync_on_demand(self) -> None:
        """Declare / undeclare the handler's on-demand subscriptions to match what it wants now."""
        wanted_fn = getattr(self.handler, "wanted_subscriptions", None)
        if wanted_fn is None or self._session is None:
            return
        wanted = wanted_fn()
        if wanted == self._on_demand.keys():
            return
        for k in [k for k in self._on_demand if k not in wanted]:
            self._unsubscribe(self._on_demand.pop(k))
            log.info(f"unsubscribed from {k} (not needed now)", extra={"event": "unsubscribe", "key": k})
        for k in sorted(wanted - self._on_demand.keys()):
            self._on_demand[k] = self._subscribe(self._session, k, on_demand=True)
            log.info(f"subscribed to {k} (needed now)", extra={"event": "subscribe", "key": k})

    def _publish(self, pub: Publisher, out: list[Outgoing]) -> None:
        try:
            puts = plan_puts(out, self.keys, self.settings.instance_id, self.settings.bundle_max)
        except Exception:  # noqa: BLE001 - a bug in bundling: each message goes alone, and fails alone
            log.exception("bundling failed", extra={"event": "publish_error"})
            puts = [(o.key, o.message, 1) for o in out]
        for key, payload, n in puts:
            try:
                pub.put(key, payload)
                self.published += n
                if isinstance(payload, bytes) and self.keys.bundle_kind(key):
                    self.bundles += 1
            except Exception:  # noqa: BLE001 - counted and logged, the service goes on
                self.publish_errors += n
                log.exception("publish failed", extra={"event": "publish_error", "key": key, "messages": n})

    def _next_batch(self) -> list[Incoming]:
        q = self._queue
        with self._lock:
            return [q.popleft() for _ in range(min(len(q), self.batch_max))]

    def _drain(self, pub: Publisher, final: bool = False) -> None:
        while True:
            self._take()
            batch = self._next_batch()
            if batch:
                self.batches += 1
                self._publish(pub, self.handler.handle(batch, time.time()))
            # the final flush empties the whole queue, not just one batch of it
            if not (final and batch):
                break
        if final:
            self._publish(pub, self.handler.tick(float("inf")))

    def _note_busy(self, t_work_start: float, t_work_end: float, tau_s: float = 1.0) -> None:
        """The share of time the worker spends in the handler, an EWMA over about ``tau_s``."""
        dt = t_work_end - self._t_loop
        if dt > 0:
            w = min(1.0, dt / tau_s)
            self.busy += w * ((t_work_end - t_work_start) / dt - self.busy)
        self._t_loop = t_work_end

    POLL_MIN_S = 0.00025  # the idle worker's shortest and longest look at its channels, s
    POLL_MAX_S = 0.02
    BUSY_FULL = 0.5
    """A worker busy this share of the time or more waits the whole batch interval between handler
    calls; a less busy one a proportional part of it (an idle one not at all)."""

    def batch_wait_s(self) -> float:
        """How long after a handler call the next one may start while inputs keep coming, s:
        ``batch_interval_s`` scaled by the busy share. Waiting lets more inputs share one call and one
        burst of puts, whose fixed costs then weigh less: worth it when CPU is short, and a busy worker
        is the sign of that (its handler calls stretch when other processes take the cores); a mostly
        idle worker handles its inputs as they come."""
        return self.settings.batch_interval_s * min(1.0, self.busy / self.BUSY_FULL)

    def _wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for input; True if some is queued."""
        self._wake.clear()
        if self._take() or self._queue:
            return True
        if not self._channels:
            self._wake.wait(timeout_s)
            return bool(self._queue)
        # Zenoh's channels cannot wake us: look again after a tenth of the time idle so far
        t_end = time.time() + timeout_s
        while not self._stop.is_set():
            now = time.time()
            if now >= t_end:
                return False
            poll_s = min(max(0.1 * (now - self._t_input), self.POLL_MIN_S), self.POLL_MAX_S, t_end - now)
            if self._wake.wait(poll_s) or self._take():
                return bool(self._queue)
        return False

    def _loop(self, pub: Publisher) -> None:
        self._t_loop = self._t_input = time.time()
        next_tick = time.time() + self.tick_interval_s
        next_stats = time.time() + self.settings.stats_interval_s if self.settings.stats_interval_s else None
        t_batch = -math.inf
        cpu = self._cpu
        while not self._stop.is_set():
            timeout = max(0.0, min(next_tick - time.time(), 0.2))
            if (rest := t_batch + self.batch_wait_s() - time.time()) > 0:
                self._stop.wait(min(rest, timeout))
                timeout = max(0.0, min(next_tick - time.time(), 0.2))
            idle = not self._queue
            batch: list[Incoming] = []
            c0 = time.thread_time()
            if self._wait(timeout):
                if idle and self.linger_s > 0:
                    # woken by one sample: let the ones behind it gather into the same call
                    time.sleep(max(0.0, self._queue[0].t_recv_s + self.linger_s - time.time()))
                    self._take()
                batch = self._next_batch()
                t_batch = time.time()
            now = time.time()
            c1 = time.thread_time()
            cpu["intake"] += c1 - c0
            if batch:
                self._t_input = now
                self.batches += 1
                out = self.handler.handle(batch, now)
                c2 = time.thread_time()
                cpu["handle"] += c2 - c1
                self._publish(pub, out)
                c1 = time.thread_time()
                cpu["publish"] += c1 - c2
            if now >= next_tick:
                self._publish(pub, self.handler.tick(now))
                next_tick = now + self.tick_interval_s
                cpu["tick"] += time.thread_time() - c1
            self._sync_on_demand()
            self._note_busy(now, time.time())
            if next_stats is not None and now >= next_stats:
                log.info("counters", extra={"event": "stats", **self.counters()})
                next_stats = now + self.settings.stats_interval_s


def _incoming(sample: zenoh.Sample, t_recv_s: float) -> Incoming:
    return Incoming(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), t_recv_s)


PROFILE_ENV = "BLEPOS_PROFILE_DIR"


def _profiler_from_env():
    """A running cProfile of the worker thread when ``BLEPOS_PROFILE_DIR`` is set (diagnosis), else None."""
    if not os.environ.get(PROFILE_ENV):
        return None
    import cProfile

    prof = cProfile.Profile()
    prof.enable()
    return prof


def _dump_profile(prof, service: str) -> None:
    """Write the worker's profile to ``$BLEPOS_PROFILE_DIR/{service}-{pid}.prof`` (pstats format)."""
    prof.disable()
    out = Path(os.environ[PROFILE_ENV]) / f"{service}-{os.getpid()}.prof"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(out))
        log.info(f"profile written to {out}", extra={"event": "profile", "path": str(out)})
    except OSError as exc:
        log.warning(f"could not write the profile {out}: {exc}", extra={"event": "profile_error"})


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
