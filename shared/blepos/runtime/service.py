"""The service runtime: a handler run on a Zenoh session until SIGTERM/SIGINT.

:class:`ServiceRuntime` owns the session, the subscriptions (fixed and on
demand), the queryables, the liveliness token, signals, counters and error
reports; one worker thread takes the inputs from its
:class:`~blepos.runtime.intake.Intake`, calls the handler
(:class:`~blepos.runtime.messages.Handler`) and publishes what it returns
(:func:`~blepos.runtime.bundles.plan_puts`). With ``BLEPOS_PROFILE_DIR`` set,
the worker runs under cProfile and writes its profile on exit.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from blepos.runtime.bundles import plan_puts
from blepos.runtime.intake import Intake, sample_incoming
from blepos.runtime.messages import Handler, Incoming, Input, Outgoing
from blepos.runtime.session import Publisher, open_session
from blepos.runtime.settings import BusSettings
from blepos.runtime.signals import on_signals
from blepos.wire import codec
from blepos.wire.keys import Keys
from blepos.wire.schemas import Message, ServiceStats

log = logging.getLogger("blepos")


class ServiceRuntime:
    """Runs a handler on a Zenoh session until SIGTERM/SIGINT or :meth:`stop`.

    subscriptions: key expressions whose samples go to ``handler.handle`` in
    batches (everything queued when the worker wakes, up to ``batch_max``).
    A bundle is taken apart as it enters the queue: the queue's bound,
    ``batch_max`` and ``received`` count the messages it carries. What one
    handler call returns is published by :func:`plan_puts` (obs and los of
    several targets in bundles of up to ``settings.bundle_max``).
    The queue and how samples reach it (``settings.intake``,
    ``settings.queue_capacity``) are the runtime's ``intake``
    (:class:`~blepos.runtime.intake.Intake`).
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
    :class:`~blepos.runtime.messages.Incoming` with an empty payload and the encoding
    ``LIVELINESS_PUT`` or ``LIVELINESS_DELETE`` (:mod:`blepos.runtime.messages`;
    the localizers share their targets this way).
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
        self.intake = Intake(keys, settings.queue_capacity, settings.intake)
        self._stop = threading.Event()
        self._t_start = time.time()
        # the worker thread's CPU seconds by step (the process's other threads are Zenoh's)
        self._cpu = {"intake": 0.0, "handle": 0.0, "publish": 0.0, "tick": 0.0}
        self._cpu0 = time.process_time()
        self._gc = {"collections": 0, "s": 0.0}  # the cyclic garbage collector's runs and their CPU time
        self._gc_t0 = 0.0
        self.published = 0  # messages (a bundle counts what it carries)
        self.bundles = 0  # puts of bundles (keys.Keys.bundle)
        self.publish_errors = 0

    # ---------------------------------------------------------------- control
    def stop(self, *_args) -> None:
        self._stop.set()
        self.intake.wake.set()

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            on_signals(self.stop)  # not signal.signal: see blepos.runtime.signals

    def _on_gc(self, phase: str, _info: dict) -> None:
        # in whichever thread allocated: the worker nearly always (Zenoh's threads run no Python)
        if phase == "start":
            self._gc_t0 = time.thread_time()
        else:
            self._gc["collections"] += 1
            self._gc["s"] += max(0.0, time.thread_time() - self._gc_t0)

    def counters(self) -> dict[str, Any]:
        intake = self.intake
        return {
            "service": self.service,
            "received": intake.received,
            "bundles_received": intake.bundles_received,
            "queue_overflow": intake.overflow,
            "queue_depth": len(intake.queue),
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
            subs = [self.intake.subscribe(session, k) for k in self.subscriptions]
            queryables = {**self.queryables, self.keys.stats(self.service, self.settings.instance_id): self.stats}
            qbls = [session.declare_queryable(k, self._make_reply(fn)) for k, fn in queryables.items()]
            subs += [session.liveliness().declare_subscriber(k, self.intake.on_alive, history=True)
                     for k in self.liveliness]
            self._session = session
            self._sync_on_demand()
            started: list[Input] = []
            try:
                for inp in self.inputs:
                    inp.start(self.intake.submit)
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
                    self.intake.unsubscribe(s)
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
                    self.intake.submit(sample_incoming(s, time.time()))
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
            self.intake.unsubscribe(self._on_demand.pop(k))
            log.info(f"unsubscribed from {k} (not needed now)", extra={"event": "unsubscribe", "key": k})
        for k in sorted(wanted - self._on_demand.keys()):
            self._on_demand[k] = self.intake.subscribe(self._session, k, on_demand=True)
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

    def _drain(self, pub: Publisher, final: bool = False) -> None:
        while True:
            self.intake.take()
            batch = self.intake.next_batch(self.batch_max)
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

    def _loop(self, pub: Publisher) -> None:
        self._t_loop = self._t_input = time.time()
        next_tick = time.time() + self.tick_interval_s
        next_stats = time.time() + self.settings.stats_interval_s if self.settings.stats_interval_s else None
        t_batch = -math.inf
        cpu = self._cpu
        intake = self.intake
        while not self._stop.is_set():
            timeout = max(0.0, min(next_tick - time.time(), 0.2))
            if (rest := t_batch + self.batch_wait_s() - time.time()) > 0:
                self._stop.wait(min(rest, timeout))
                timeout = max(0.0, min(next_tick - time.time(), 0.2))
            idle = not intake.queue
            batch: list[Incoming] = []
            c0 = time.thread_time()
            if intake.wait(timeout, self._stop, self._t_input):
                if idle and self.linger_s > 0:
                    # woken by one sample: let the ones behind it gather into the same call
                    time.sleep(max(0.0, intake.queue[0].t_recv_s + self.linger_s - time.time()))
                    intake.take()
                batch = intake.next_batch(self.batch_max)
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

