"""Ingest: scans in, per-target observations out (no Zenoh here; unit-testable).

Pipeline for each received scan (docs/architecture.md, "Processes and data flow"):

1. **validate**: :func:`blepos.wire.codec.decode_scan_partial` keeps the valid
   readings of a scan and lists the bad ones (``out_of_range``, ``schema``);
   then the key must be ``scan/{source_id}``, ``site_id`` (when given) this
   site, ``kind`` the site's mode, and ``t_s`` not too far in the future;
2. **resolve anchors**: receiver mode (the paper's set-up: a phone/robot hears
   beacons): target = ``source_id``, every reading id must be a site anchor.
   Gateway mode (ESPresense-style: fixed gateways hear tags): ``source_id``
   must be a site anchor, every reading id is a target;
3. **de-duplicate** on ``(source_id, seq)``;
4. **re-order** in data time: accepted scans wait in a heap and are released
   in ``t_s`` order once ``t_s <= max_t_seen - reorder_s`` (the *watermark*);
5. **aggregate** per target over a window of ``window_s`` (data time) opened
   by its first released reading; per anchor: the median RSSI, the count, and
   the range from the anchor's path-loss model. A window is emitted once the
   watermark passes its end (so a tag that stops being heard is not held),
   when a later reading of the same target opens the next window, or (gateway
   mode) as soon as it holds every gateway that heard the target in the
   ``window_expect_s`` before (so a complete epoch waits for nothing);
6. **flush**: with no accepted scan for ``idle_flush_s`` of wall time (0.5 s more than the window), or on
   ``tick(inf)`` (shutdown), everything pending is released and emitted.

ESPresense gateways over MQTT (``--mqtt-url``, :mod:`.mqtt`), and with
``--theengs-base-topic`` OpenMQTTGateway / Theengs Gateway ones, enter the same
queue: each message is turned into a one-reading gateway scan first
(:mod:`.espresense`, :mod:`.theengs`; arrival time as ``t_s``) and then takes the
steps above; a message that cannot be turned into a scan is rejected like a bad scan.

Nothing valid is lost and nothing bad is silent: every rejection is an
:class:`~blepos.wire.schemas.ErrorReport` on ``errors/ingest`` plus a counter, and

    readings_received == readings_accepted + readings_rejected
    readings_accepted == sum(obs.count over emitted obs) + pending (+ readings_dropped_internal, a bug)

A reading released after its target's last emitted observation (``t_s`` before
that obs' ``t_s``) still goes out, as an observation of its own, counted as
``late``. An idle flush restarts data time (watermark and the "late" reference),
so a recording replayed again after a pause is windowed as usual.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import statistics
from array import array
from collections import OrderedDict
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Any, Literal, NamedTuple

from pydantic import Field, model_validator

from blepos.runtime.messages import Incoming, Outgoing, Rejections
from blepos.wire.codec import DecodeError, RejectedReading, decode_scan_partial
from blepos.wire.keys import KeyParseError, Keys, chunk_problem
from blepos.core.pathloss import RANGE_MAX_M, RANGE_MIN_M, PathLoss, log_distance_range_m
from blepos.wire.schemas import MAX_READINGS, Observations, ScanReport, trusted
from blepos.runtime.settings import BusSettings
from blepos.wire.site import Site

from blepos.runtime import espresense, theengs

__all__ = [
    "GATEWAY_WINDOW_S",
    "IngestHandler",
    "IngestSettings",
    "SERVICE",
]

log = logging.getLogger("blepos.ingest")

SERVICE = "ingest"
GATEWAY_WINDOW_S = 1.0
"""Default window in gateway mode: each gateway reports a tag on its own (ESPresense
nodes about once a second), so readings of one tag from several gateways are
gathered for up to a second; a window closes sooner once every gateway that
heard the tag lately is in it (``window_expect_s``)."""
WINDOW_EXPECT_S = 3.0
IDLE_FLUSH_S = 0.5  # the idle flush's wait beyond the window
RANGE_CACHE_MAX = 65_536  # (anchor, rssi) ranges kept (about 10 MB at most); cleared when full
_DETAIL_ITEMS = 5  # bad readings named in one ErrorReport's detail
_first = itemgetter(0)


class IngestSettings(BusSettings):
    """
    blepos ingest: scans in, per-target observations out.

    Subscribes to {prefix}/{site}/scan/**, validates each scan against the site file,
    resolves anchors (receiver mode: a phone/robot hears beacons; gateway mode: fixed
    gateways hear tags), drops duplicate (source, seq), re-orders in data time,
    aggregates per (target, anchor) by median over a window, converts RSSI to range
    with the site's path-loss model and publishes obs/{target}. Every rejected scan
    or reading is counted and reported with its reason on errors/ingest; valid
    readings are never dropped. Every flag can also be set as a BLEPOS_* environment
    variable (BLEPOS_WINDOW_S=0.5, BLEPOS_CONNECT='["tcp/10.0.0.2:7447"]').
    """

    window_s: float | None = Field(
        None, ge=0.0,
        description="aggregation window in data time, s; default by site mode: 0 in receiver mode "
        "(one obs per scan, a beacon heard several times in it medianed), 1 in gateway mode "
        "(gateways report a tag separately; see window_expect_s); 0 in gateway mode gives one obs per gateway scan",
    )
    window_expect_s: float = Field(
        WINDOW_EXPECT_S, ge=0.0,
        description="gateway mode: a window closes as soon as it holds every gateway that heard its target in "
        "this many seconds of data time before (0: every window lasts window_s)")
    reorder_s: float = Field(0.1, ge=0.0, description="hold scans this long in data time to re-order them, s")
    idle_flush_s: float | None = Field(
        None, gt=0.0, description="wall clock: flush everything pending when no scan was accepted for this long, s "
        "(default: 0.5 s more than the window, so that a pause shorter than a window does not cut it)"
    )
    dedup_window: int = Field(
        64, ge=1, description="sequence numbers remembered per source for de-duplication (a copy comes within "
        "a few scans: 64 is 9 s at 7 Hz; at 100,000 sources 4,096 each would be ~40 GB)")
    max_sources: int = Field(
        100_000, ge=1, description="sources (and targets) kept in memory; the least recently seen are evicted"
    )
    max_future_s: float | None = Field(
        300.0, ge=0.0,
        description="reject scans whose t_s is more than this ahead of the wall clock, s (null: off); "
        "past timestamps are always accepted, so replays work",
    )
    max_past_s: float | None = Field(
        None, gt=0.0,
        description="reject scans whose t_s is more than this behind the wall clock, s (null, the default: "
        "off, so recordings replay with their own times; set it for live sources, e.g. 86400 to catch a "
        "gateway whose clock restarted at 1970)",
    )
    targets: list[str] | None = Field(
        None, description="gateway mode: the tag ids to accept (null: any valid id); repeatable",
        json_schema_extra={"cli": "main", "metavar": "ID"},
    )
    mqtt_url: str | None = Field(
        None, description="also read gateways from this MQTT broker, mqtt://[user:pass@]host[:port] or "
        "mqtts://... (a gateway-mode site): ESPresense nodes, and OpenMQTTGateway / Theengs Gateway with "
        "--theengs-base-topic; null: Zenoh scans only",
        json_schema_extra={"cli": "main", "metavar": "URL"},
    )
    espresense_reference: Literal["rssi@1m", "distance", "none"] = Field(
        "rssi@1m", description="ESPresense readings: refer each RSSI to the node's own rssi@1m calibration of "
        "that device (rssi - rssi@1m + the site's path loss at 1 m), use the node's distance (as the RSSI the "
        "site's path loss gives there), or take the RSSI as sent (none); docs/espresense.md")
    mqtt_base_topic: str = Field(
        espresense.DEFAULT_BASE, description="ESPresense topic base: messages on {base}/{device_id}/{node_id}",
        json_schema_extra={"cli": "main", "metavar": "TOPIC"},
    )
    theengs_base_topic: str | None = Field(
        None, description="OpenMQTTGateway / Theengs Gateway topic base (their default: home): with --mqtt-url also "
        "read BLE advertisements on {base}/{gateway}/BTtoMQTT/{address}, the gateway an anchor of the site, the "
        "payload's id (the address without one) the target; null: off; docs/gateways.md",
        json_schema_extra={"cli": "main", "metavar": "TOPIC"},
    )
    theengs_reference: Literal["none", "txpower", "distance"] = Field(
        "none", description="OpenMQTTGateway / Theengs readings: the RSSI as heard (none), referred to the tag's "
        "advertised RSSI at 1 m (txpower: rssi - txpower + the site's path loss at 1 m), or the gateway's distance "
        "(as the RSSI the site's path loss gives there); docs/gateways.md")
    mqtt_client_id: str | None = Field(None, description="MQTT client id (default: blepos-ingest-{instance_id})")

    @model_validator(mode="after")
    def _targets_are_ids(self) -> IngestSettings:
        for t in self.targets or ():
            if chunk_problem(t) is not None:
                raise ValueError(f"targets: {t!r} {chunk_problem(t)}")
        return self


# --------------------------------------------------------------------------- state


class _SeqMemory:
    """The last ``n`` sequence numbers of one source, with the t_s each came with.

    Two preallocated rings of unboxed numbers: a source costs its 16 n bytes from its first scan
    on, so memory is flat from the first scan of every source (a deque and a dict per source would
    grow as they filled). A source counts up, so most seqs are above every one in the ring
    (``top`` bounds them): those are answered without searching it.
    """

    __slots__ = ("seqs", "ts", "next", "top")

    def __init__(self, n: int) -> None:
        self.seqs = array("q", [-1]) * n  # seq >= 0 by the schema: -1 is an empty slot
        self.ts = array("d", [0.0]) * n
        self.next = 0
        self.top = -1  # >= every seq in the ring (the largest ever added)

    def _index(self, seq: int) -> int:
        if seq > self.top:
            return -1
        try:
            return self.seqs.index(seq)
        except ValueError:
            return -1

    def seen(self, seq: int) -> float | None:
        i = self._index(seq)
        return None if i < 0 else self.ts[i]

    def add(self, seq: int, t_s: float) -> None:
        i = self._index(seq)
        if i < 0:
            i = self.next
            self.seqs[i] = seq
            self.next = (i + 1) % len(self.seqs)
            if seq > self.top:
                self.top = seq
        self.ts[i] = t_s


@dataclass
class _Window:
    """Readings of one target gathered over [t_open, t_end)."""

    t_open: float
    t_end: float
    t_last: float
    wid: int = 0
    rssi: dict[str, list[float]] = field(default_factory=dict)
    sources: dict[str, dict[str, None]] = field(default_factory=dict)  # anchor -> ordered set
    n: int = 0

    def add(self, t_s: float, source: str, items: list[tuple[str, float]]) -> None:
        self.t_last = max(self.t_last, t_s)
        for anchor, rssi in items:
            self.rssi.setdefault(anchor, []).append(rssi)
            self.sources.setdefault(anchor, {})[source] = None
        self.n += len(items)


class _Pending(NamedTuple):
    """An accepted scan waiting in the re-order heap; items are (target, anchor, rssi_dbm).

    A tuple, ordered by (t_s, order): the heap compares in C, not through an ordered dataclass's
    Python ``__lt__`` (several comparisons a scan)."""

    t_s: float
    order: int
    source: str
    items: tuple[tuple[str, str, float], ...]


# --------------------------------------------------------------------------- handler


class IngestHandler:
    """The ingest service's handler (:class:`blepos.runtime.messages.Handler`): scans -> obs and error reports.

    site: the site (anchors, mode, path-loss parameters); keys: the keys of this
    service's site; settings: :class:`IngestSettings` (default: its defaults).
    ``handle`` and ``tick`` never raise; ``tick(float('inf'))`` flushes everything.
    """

    def __init__(self, site: Site, keys: Keys, settings: IngestSettings | None = None):
        self.site = site
        self.keys = keys
        self.settings = settings if settings is not None else IngestSettings()
        s = self.settings
        self.mode: Literal["receiver", "gateway"] = site.mode
        self.window_s = float(s.window_s if s.window_s is not None else
                              (0.0 if self.mode == "receiver" else GATEWAY_WINDOW_S))
        self.idle_flush_s = float(s.idle_flush_s if s.idle_flush_s is not None else self.window_s + IDLE_FLUSH_S)
        # gateway windows gather different gateways and can be complete; a receiver window gathers
        # repeats of one phone's scans, for their median
        self._expect_s = s.window_expect_s if self.mode == "gateway" else 0.0
        self.anchors = frozenset(site.anchor_ids())
        self.site_ids = frozenset({site.site_id, keys.site})
        self.targets = frozenset(s.targets) if s.targets is not None else None
        # equal path-loss models share one object: _ranges groups anchors by identity
        shared: dict[PathLoss, PathLoss] = {}
        self.models: dict[str, PathLoss] = {}
        for a in self.anchors:
            m = site.pathloss_for(a)
            self.models[a] = shared.setdefault(m, m)
        self.rejections = Rejections(SERVICE, keys)
        self._range_cache: dict[tuple[str, float], float] = {}  # (anchor, rssi_dbm) -> range_m, see _ranges

        self._seqs: OrderedDict[str, _SeqMemory] = OrderedDict()  # LRU by source
        self._heap: list[_Pending] = []
        self._tie = itertools.count()
        self._max_t_seen = -math.inf
        self._last_input_s: float | None = None  # wall time of the last accepted scan
        self._last_now_s = 0.0  # latest finite wall time, for reports made during tick(inf)
        self._windows: dict[str, _Window] = {}
        self._window_ends: list[tuple[float, int, str]] = []  # (t_end, window id, target); stale ones skipped
        self._last_emitted: OrderedDict[str, float] = OrderedDict()  # LRU by target: t_s of its last obs
        self._heard: OrderedDict[str, dict[str, float]] = OrderedDict()  # LRU by target: anchor -> t_s last heard

        self.scans_received = 0
        self.scans_accepted = 0
        self.scans_rejected = 0
        self.readings_received = 0
        self.readings_accepted = 0
        self.readings_rejected = 0
        self.readings_dropped_internal = 0
        self.obs_published = 0
        self.late = 0
        self.seq_resets = 0
        self.sources_evicted = 0
        self.mqtt_messages = 0
        self._mqtt_seq: dict[str, int] = {}  # per node (anchors only): ESPresense sends no seq
        self._pending_heap = 0
        self._pending_windows = 0

    # ------------------------------------------------------------ Handler API
    def handle(self, batch: list[Incoming], now_s: float) -> list[Outgoing]:
        """Process received scans; return the obs and error reports to publish."""
        out: list[Outgoing] = []
        self._note_now(now_s)
        out += self._guard(self._idle_flush, now_s)
        for inc in batch:
            out += self._one(inc, now_s)
        out += self._guard(self._release, False)
        return out

    def tick(self, now_s: float) -> list[Outgoing]:
        """Time passes (wall clock): flush when idle; ``now_s = inf`` flushes everything."""
        self._note_now(now_s)
        return self._guard(self._idle_flush, now_s)

    def counters(self) -> dict[str, Any]:
        return {
            "scans_received": self.scans_received,
            "scans_accepted": self.scans_accepted,
            "scans_rejected": self.scans_rejected,
            "readings_received": self.readings_received,
            "readings_accepted": self.readings_accepted,
            "readings_rejected": self.readings_rejected,
            "readings_dropped_internal": self.readings_dropped_internal,
            "obs_published": self.obs_published,
            "late": self.late,
            "seq_resets": self.seq_resets,
            "sources_evicted": self.sources_evicted,
            "mqtt_messages": self.mqtt_messages,
            "rejected_by_reason": dict(self.rejections.by_reason),
            "pending": self._pending_heap + self._pending_windows,
            "pending_scans": len(self._heap),
            "open_windows": len(self._windows),
        }

    # ------------------------------------------------------------ helpers
    def _note_now(self, now_s: float) -> None:
        if isinstance(now_s, (int, float)) and math.isfinite(now_s):
            self._last_now_s = float(now_s)

    def _reject(self, reason: str, detail: str, key: str, source_id: str | None = None,
                count: int = 1) -> Outgoing:
        return self.rejections.reject(reason, detail, key, self._last_now_s, source_id=source_id, count=count)

    def _guard(self, fn, *args) -> list[Outgoing]:
        """Run a flush step; an unexpected exception becomes an ``internal`` report (a bug)."""
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the service must go on
            log.exception("ingest internal error", extra={"event": "internal_error", "step": fn.__name__})
            return [self._reject("internal", f"{fn.__name__}: {type(exc).__name__}: {exc}", "")]

    # ------------------------------------------------------------ one scan
    def _one(self, inc: Incoming, now_s: float) -> list[Outgoing]:
        self.scans_received += 1
        key = getattr(inc, "key", "")
        key = key if isinstance(key, str) else repr(key)
        encoding = getattr(inc, "encoding", None)
        from_mqtt = encoding in (espresense.ENCODING, theengs.ENCODING)
        if from_mqtt:
            key = f"mqtt:{key}"  # where a rejected MQTT message came from
        n_counted = 0  # readings of this scan already added to readings_received
        try:
            try:
                if encoding == theengs.ENCODING:
                    scan, bad, key = self._from_theengs(inc)
                elif from_mqtt:
                    scan, bad, key = self._from_espresense(inc)
                else:
                    scan, bad = decode_scan_partial(inc.payload, inc.encoding)
            except DecodeError as exc:
                self.scans_rejected += 1
                return [self._reject(exc.reason_code, exc.detail, key)]
            n = len(scan.readings) + len(bad)
            self.readings_received += n
            n_counted = n
            problem = self._scan_problem(scan, key, now_s)
            if problem is not None:
                reason, detail = problem
                self.scans_rejected += 1
                self.readings_rejected += n
                return [self._reject(reason, detail, key, scan.source_id)]
            return self._accept(scan, bad, key, now_s)
        except Exception as exc:  # noqa: BLE001 - never crash on input
            log.exception("ingest internal error", extra={"event": "internal_error", "key": key})
            self.scans_rejected += 1
            self.readings_rejected += n_counted
            return [self._reject("internal", f"{type(exc).__name__}: {exc}", key)]

    def _from_espresense(self, inc: Incoming) -> tuple[ScanReport, tuple[RejectedReading, ...], str]:
        """An MQTT message of an ESPresense node -> (scan, no bad readings, its scan key).

        ``inc.key`` is the MQTT topic; t_s is the arrival time (ESPresense sends none); seq counts per
        node. Raises DecodeError with the reason, reported under the key ``mqtt:{topic}``.
        """
        self.mqtt_messages += 1
        try:
            r = espresense.parse_message(inc.key, inc.payload, self.settings.mqtt_base_topic)
        except espresense.EspresenseError as exc:
            raise DecodeError(exc.reason_code, f"ESPresense message: {exc.detail}") from exc
        seq = self._mqtt_seq.get(r.node_id, 0)
        if r.node_id in self.anchors:  # bounded: unknown nodes are rejected, their counter never kept
            self._mqtt_seq[r.node_id] = seq + 1
        reference = self.settings.espresense_reference if r.node_id in self.anchors else "none"
        scan = espresense.site_scan(r, max(float(inc.t_recv_s), 0.0), seq, self.site, reference)
        return scan, (), self.keys.scan(r.node_id)

    def _from_theengs(self, inc: Incoming) -> tuple[ScanReport, tuple[RejectedReading, ...], str]:
        """An MQTT message of an OpenMQTTGateway / Theengs gateway -> (scan, no bad readings, its scan key);
        as :meth:`_from_espresense` (arrival time, seq per gateway, rejections under ``mqtt:{topic}``)."""
        self.mqtt_messages += 1
        try:
            r = theengs.parse_message(inc.key, inc.payload, self.settings.theengs_base_topic or theengs.DEFAULT_BASE)
        except theengs.TheengsError as exc:
            raise DecodeError(exc.reason_code, f"BTtoMQTT message: {exc.detail}") from exc
        seq = self._mqtt_seq.get(r.gateway_id, 0)
        if r.gateway_id in self.anchors:  # bounded: unknown gateways are rejected, their counter never kept
            self._mqtt_seq[r.gateway_id] = seq + 1
        reference = self.settings.theengs_reference if r.gateway_id in self.anchors else "none"
        scan = theengs.site_scan(r, max(float(inc.t_recv_s), 0.0), seq, self.site, reference)
        return scan, (), self.keys.scan(r.gateway_id)

    def _scan_problem(self, scan: ScanReport, key: str, now_s: float) -> tuple[str, str] | None:
        """Why the whole scan is rejected, or None. Registers (source, seq) only for scans that pass."""
        try:
            kind, rest = self.keys.parse(key)
        except KeyParseError as exc:
            return "schema", f"not a scan key of site {self.keys.site!r}: {exc}"
        if kind != "scan":
            return "schema", f"key {key!r} is not a scan/... key"
        if rest[-1] != scan.source_id:
            return "schema", (f"source_id {scan.source_id!r} does not match the key's last chunk "
                              f"{rest[-1]!r}: publish a scan on scan/{{source_id}}")
        if scan.site_id is not None and scan.site_id not in self.site_ids:
            return "wrong_site", f"scan is for site {scan.site_id!r}, this ingest serves {self.keys.site!r}"
        if scan.kind != self.mode:
            return "schema", (f"a {scan.kind!r} scan in a {self.mode!r}-mode site: "
                              + ("receiver scans (a phone hearing beacons) need a receiver-mode site"
                                 if scan.kind == "receiver" else
                                 "gateway scans (a gateway hearing tags) need a gateway-mode site"))
        s = self.settings
        if s.max_future_s is not None and math.isfinite(now_s) and scan.t_s > now_s + s.max_future_s:
            return "out_of_range", (f"t_s {scan.t_s} is {scan.t_s - now_s:.3f} s ahead of the wall clock "
                                    f"(limit max_future_s={s.max_future_s}); check the source's clock")
        if s.max_past_s is not None and math.isfinite(now_s) and scan.t_s < now_s - s.max_past_s:
            return "out_of_range", (f"t_s {scan.t_s} is {now_s - scan.t_s:.3f} s behind the wall clock "
                                    f"(limit max_past_s={s.max_past_s}); check the source's clock")
        if self.mode == "gateway" and scan.source_id not in self.anchors:
            return "unknown_anchor", (f"gateway {scan.source_id!r} is not an anchor of site {self.site.site_id!r}; "
                                      f"{len(scan.readings)} reading(s) rejected with it")
        mem = self._seqs.get(scan.source_id)
        if mem is not None:
            t_prev = mem.seen(scan.seq)
            if t_prev is not None and t_prev == scan.t_s:
                self._seqs.move_to_end(scan.source_id)
                return "duplicate", (f"(source {scan.source_id!r}, seq {scan.seq}, t_s {scan.t_s}) already received; "
                                     f"{len(scan.readings)} reading(s) dropped with it")
            if t_prev is not None:
                # same seq with another time: the source restarted its counter, not a copy
                self.seq_resets += 1
        else:
            mem = self._seqs[scan.source_id] = _SeqMemory(s.dedup_window)
            while len(self._seqs) > s.max_sources:
                self._seqs.popitem(last=False)
                self.sources_evicted += 1
        self._seqs.move_to_end(scan.source_id)
        mem.add(scan.seq, scan.t_s)
        return None

    def _accept(self, scan: ScanReport, bad: tuple[RejectedReading, ...], key: str,
                now_s: float) -> list[Outgoing]:
        """Resolve ids of an accepted scan, push its good readings, report the bad ones."""
        groups: dict[str, list[str]] = {}  # reason -> detail items
        for r in bad:
            groups.setdefault(r.reason_code, []).append(r.detail)
        items: list[tuple[str, str, float]] = []  # (target, anchor, rssi)
        for i, r in enumerate(scan.readings):
            if self.mode == "receiver":
                if r.id in self.anchors:
                    items.append((scan.source_id, r.id, r.rssi_dbm))
                else:
                    groups.setdefault("unknown_anchor", []).append(
                        f"beacon {r.id!r} is not an anchor of site {self.site.site_id!r}")
            elif self.targets is None or r.id in self.targets:
                items.append((r.id, scan.source_id, r.rssi_dbm))
            else:
                groups.setdefault("unknown_target", []).append(f"tag {r.id!r} is not in the targets allowlist")
        n_bad = sum(len(v) for v in groups.values())
        self.scans_accepted += 1
        self.readings_accepted += len(items)
        self.readings_rejected += n_bad
        self._last_input_s = now_s
        self._max_t_seen = max(self._max_t_seen, scan.t_s)
        if items:
            heapq.heappush(self._heap, _Pending(scan.t_s, next(self._tie), scan.source_id, tuple(items)))
            self._pending_heap += len(items)
        n = len(scan.readings) + len(bad)
        out = []
        for reason, details in groups.items():
            shown = "; ".join(details[:_DETAIL_ITEMS]) + ("; ..." if len(details) > _DETAIL_ITEMS else "")
            detail = (f"{len(details)} of {n} reading(s) rejected from (source {scan.source_id!r}, "
                      f"seq {scan.seq}), the rest kept: {shown}")
            out.append(self._reject(reason, detail, key, scan.source_id, count=len(details)))
        return out

    # ------------------------------------------------------------ release and aggregate
    def _idle_flush(self, now_s: float) -> list[Outgoing]:
        if self._last_input_s is None or not (now_s - self._last_input_s >= self.idle_flush_s):
            return []
        out = self._release(True)
        for target in list(self._windows):
            out += self._close(target)
        self._window_ends.clear()
        # data time restarts: a replay after a pause is windowed and re-ordered afresh
        self._max_t_seen = -math.inf
        self._last_emitted.clear()  # (which gateways hear a tag, _heard, is kept: a pause changes nothing there)
        self._last_input_s = None
        return out

    def _release(self, everything: bool) -> list[Outgoing]:
        """Pop scans up to the watermark (all of them if ``everything``), then close passed windows."""
        watermark = math.inf if everything else self._max_t_seen - self.settings.reorder_s
        out: list[Outgoing] = []
        while self._heap and self._heap[0].t_s <= watermark:
            p = heapq.heappop(self._heap)
            self._pending_heap -= len(p.items)
            by_target: dict[str, list[tuple[str, float]]] = {}
            for target, anchor, rssi in p.items:
                by_target.setdefault(target, []).append((anchor, rssi))
            for target, items in by_target.items():
                try:
                    out += self._add(target, p.t_s, p.source, items)
                except Exception as exc:  # noqa: BLE001 - counted as dropped: a bug, not bad input
                    log.exception("ingest internal error", extra={"event": "internal_error", "target": target})
                    self.readings_dropped_internal += len(items)
                    out.append(self._reject("internal", f"add to {target!r}: {type(exc).__name__}: {exc}", "",
                                            source_id=p.source, count=len(items)))
        while self._window_ends and self._window_ends[0][0] <= watermark:
            _, wid, target = heapq.heappop(self._window_ends)
            w = self._windows.get(target)
            if w is not None and w.wid == wid:
                out += self._close(target)
        return out

    def _add(self, target: str, t_s: float, source: str, items: list[tuple[str, float]]) -> list[Outgoing]:
        last = self._last_emitted.get(target)
        if last is not None and t_s < last:
            # behind the target's last obs: never lost, sent on its own
            self.late += 1
            return self._emit_scan(target, t_s, source, items)
        if self.window_s <= 0.0:
            return self._emit_scan(target, t_s, source, items)
        out: list[Outgoing] = []
        w = self._windows.get(target)
        if w is not None and t_s >= w.t_end:
            out += self._close(target)
            w = None
        if w is None:
            w = self._windows[target] = _Window(t_s, t_s + self.window_s, t_s, next(self._tie))
            heapq.heappush(self._window_ends, (w.t_end, w.wid, target))
        w.add(t_s, source, items)
        self._pending_windows += len(items)
        if self._complete(target, w):
            out += self._close(target)
        return out

    def _complete(self, target: str, w: _Window) -> bool:
        """Whether the window holds every anchor that heard ``target`` within window_expect_s before it."""
        expect = self._expect_s
        heard = self._heard.get(target)
        if expect <= 0.0 or not heard:
            return False
        since = w.t_open - expect
        expected = [a for a, t in heard.items() if t >= since]
        return bool(expected) and all(a in w.rssi for a in expected)

    def _close(self, target: str) -> list[Outgoing]:
        w = self._windows.pop(target)
        self._pending_windows -= w.n
        if self._expect_s > 0.0:
            heard = self._heard.setdefault(target, {})
            for a in w.rssi:
                heard[a] = w.t_last
            self._heard.move_to_end(target)
            while len(self._heard) > self.settings.max_sources:
                self._heard.popitem(last=False)
        return self._emit(target, w)

    def _ranges(self, anchors: list[str], rssi_dbm: list[float]) -> list[float]:
        """Path-loss ranges, m, clipped to [RANGE_MIN_M, RANGE_MAX_M]: :func:`log_distance_range_m`
        (PathLoss.range_m's formula) in plain floats (on the 6-10 readings of a scan numpy's
        per-call setup costs far more than the arithmetic)."""
        # receivers report whole dBm (medians: halves), so a few hundred (anchor, rssi) pairs make
        # up a site's readings: each range is computed once and cached
        cache = self._range_cache
        if len(cache) > RANGE_CACHE_MAX:
            cache.clear()
        out = []
        for a, r in zip(anchors, rssi_dbm):
            z = cache.get((a, r))
            if z is None:
                m = self.models[a]
                try:
                    z = log_distance_range_m(m.a_dbm, m.gamma, m.d0_m, r)
                except OverflowError:  # beyond 1e308 m: past any clip anyway
                    z = math.inf
                z = cache[(a, r)] = min(max(z, RANGE_MIN_M), RANGE_MAX_M)
            out.append(z)
        return out

    def _emit(self, target: str, w: _Window) -> list[Outgoing]:
        """Observations for one closed window (split if it names more than MAX_READINGS anchors)."""
        try:
            anchors = sorted(w.rssi)
            # one scan per window is the common case (a phone scans every 0.1-0.5 s, the window is
            # 0.25 s): a single reading is its own median, without statistics.median's sort
            medians = [float(v[0]) if len(v) == 1 else float(statistics.median(v))
                       for v in (w.rssi[a] for a in anchors)]
            counts = [len(w.rssi[a]) for a in anchors]
            sources = [tuple(dict.fromkeys(s for a in anchors[lo:lo + MAX_READINGS] for s in w.sources[a]))
                       for lo in range(0, len(anchors), MAX_READINGS)]
            out = self._obs(target, w.t_last, anchors, medians, counts, sources)
        except Exception as exc:  # noqa: BLE001 - counted as dropped: a bug, not bad input
            return self._dropped(target, w.n, exc)
        return self._emitted(target, w.t_last, out)

    def _emit_scan(self, target: str, t_s: float, source: str, items: list[tuple[str, float]]) -> list[Outgoing]:
        """The one obs of one scan's readings of ``target`` (window 0, or behind its last obs): what
        :meth:`_emit` makes of a window holding only them, without building one when each anchor is
        heard once (each reading its own median, count 1), which is nearly always so."""
        if len(items) > MAX_READINGS or len({a for a, _ in items}) != len(items):
            w = _Window(t_s, t_s, t_s)
            w.add(t_s, source, items)
            return self._emit(target, w)
        try:
            items = sorted(items, key=_first)
            out = self._obs(target, t_s, [a for a, _ in items], [float(r) for _, r in items], [1] * len(items),
                            [(source,)])
        except Exception as exc:  # noqa: BLE001 - counted as dropped: a bug, not bad input
            return self._dropped(target, len(items), exc)
        return self._emitted(target, t_s, out)

    def _obs(self, target: str, t_s: float, anchors: list[str], medians: list[float], counts: list[int],
             sources: list[tuple[str, ...]]) -> list[Outgoing]:
        """The obs of one target's aggregated readings, MAX_READINGS anchors each (``sources``: one
        tuple of source ids per part)."""
        ranges = self._ranges(anchors, medians)
        out = []
        for part_sources, lo in zip(sources, range(0, len(anchors), MAX_READINGS)):
            part = slice(lo, lo + MAX_READINGS)
            # not validated again (the classifier validates what it receives): the target and
            # the anchors are ids of validated scans, each anchor once (the window's keys), the
            # medians of valid RSSI, the counts >= 1, the ranges clipped, t_s a scan's
            obs = trusted(Observations, {
                "schema_version": 1, "target_id": target, "t_s": float(t_s), "anchor_ids": tuple(anchors[part]),
                "rssi_dbm": tuple(medians[part]), "counts": tuple(counts[part]),
                "range_m": tuple(ranges[part]), "source_ids": part_sources})
            out.append(Outgoing(obs.key_expr(self.keys), obs))
        return out

    def _dropped(self, target: str, n: int, exc: Exception) -> list[Outgoing]:
        log.error("ingest could not build obs", exc_info=exc, extra={"event": "internal_error", "target": target})
        self.readings_dropped_internal += n
        return [self._reject("internal", f"obs for {target!r}: {type(exc).__name__}: {exc}", "", count=n)]

    def _emitted(self, target: str, t_s: float, out: list[Outgoing]) -> list[Outgoing]:
        self.obs_published += len(out)
        self._last_emitted[target] = max(t_s, self._last_emitted.get(target, -math.inf))
        self._last_emitted.move_to_end(target)
        while len(self._last_emitted) > self.settings.max_sources:
            self._last_emitted.popitem(last=False)
        return out
