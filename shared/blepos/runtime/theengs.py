"""OpenMQTTGateway / Theengs Gateway messages -> gateway scans (pure; no MQTT, no clock here).

Both publish each BLE advertisement a gateway hears as one JSON object on
``{base}/{gateway}/BTtoMQTT/{address}`` (``base`` is ``home`` by default, ``{address}`` the
advertiser's MAC without colons), for example on ``home/kitchen_pi/BTtoMQTT/D4A1C37F0E25``::

    {"id": "D4:A1:C3:7F:0E:25", "name": "keyring", "rssi": -67, "txpower": -59, "distance": 1.9}

Only ``rssi`` is required; ``id`` (the MAC with colons, or an identity the gateway resolved),
``txpower`` and ``distance`` are used when present, anything else (``name``, ``brand``,
``model``, ``manufacturerdata``, sensor values) is ignored. There is no timestamp and no
sequence number. This is the gateway set-up of docs/architecture.md: the gateway (the
``{gateway}`` level of the topic) is the anchor and must be in the site; the tag is the target,
named by the payload's ``id`` (the topic's ``{address}`` when there is none). One message
becomes one :class:`~blepos.wire.schemas.ScanReport` of kind ``gateway`` with one reading,
``t_s`` the arrival time and ``seq`` the caller's per-gateway counter (docs/gateways.md).

What the RSSI becomes (:data:`REFERENCES`, ingest's ``--theengs-reference``): ``none``, the
RSSI as heard (the default); ``txpower``, referred to the tag's advertised 1 m power
(``rssi - txpower + ref``, ``ref`` blepos's path loss of the gateway at 1 m), for beacons whose
``txpower`` is the RSSI expected at 1 m (an iBeacon's measured power; a value above
:data:`TXPOWER_1M_MAX_DBM` is a transmitter's power level and leaves the RSSI as heard);
``distance``, the gateway's own distance estimate as the RSSI that blepos's path loss gives
at that distance, so that the filter's range is the gateway's.

Bad input raises :class:`TheengsError` with an ingest reason code: ``too_large``,
``malformed`` (not UTF-8 JSON), ``schema`` (wrong topic shape, ids that are not key chunks,
not an object, ``rssi`` missing or not a number) or ``out_of_range`` (``rssi`` outside
[-127, 20] dBm).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from blepos.runtime.espresense import read_json_rssi, reference_at_1m, rssi_at
from blepos.wire.keys import chunk_problem
from blepos.wire.schemas import RSSI_MAX_DBM, RSSI_MIN_DBM, ScanReading, ScanReport

__all__ = [
    "DEFAULT_BASE",
    "ENCODING",
    "LEVEL",
    "MAX_PAYLOAD_BYTES",
    "REFERENCES",
    "TXPOWER_1M_MAX_DBM",
    "TheengsError",
    "TheengsReading",
    "parse_message",
    "parse_topic",
    "site_scan",
    "to_scan",
    "topic_filter",
]

DEFAULT_BASE = "home"
LEVEL = "BTtoMQTT"
"""The topic level between the gateway's name and the advertiser's address."""
REFERENCES = ("none", "txpower", "distance")
ENCODING = "application/x-bttomqtt+json"
"""The ``Incoming.encoding`` the MQTT input gives these samples, so ingest knows to convert them."""
MAX_PAYLOAD_BYTES = 16 * 1024
"""An advertisement message is a few hundred bytes (more with advertising data); far larger is not one."""
TXPOWER_1M_MAX_DBM = -30.0
"""A ``txpower`` above this is not an RSSI at 1 m (a BLE tag heard at 1 m is weaker) but a power level."""


class TheengsError(ValueError):
    """A message that cannot become a scan; ``reason_code`` as in ErrorReport."""

    def __init__(self, reason_code: str, detail: str) -> None:
        self.reason_code = reason_code
        self.detail = detail
        super().__init__(f"{reason_code}: {detail}")


class TheengsReading(NamedTuple):
    """One parsed message: the gateway that heard, the tag heard, its RSSI in dBm, and the payload's
    ``txpower`` (dBm) and ``distance`` (m) when it has valid ones."""

    gateway_id: str
    target_id: str
    rssi_dbm: float
    txpower_dbm: float | None = None
    distance_m: float | None = None


def topic_filter(base: str = DEFAULT_BASE) -> str:
    """The MQTT subscription of every gateway's advertisements under ``base``."""
    return f"{base.rstrip('/')}/+/{LEVEL}/+"


def parse_topic(topic: str, base: str = DEFAULT_BASE) -> tuple[str, str]:
    """``{base}/{gateway}/BTtoMQTT/{address}`` -> (gateway, address); raises TheengsError('schema')."""
    head = base.rstrip("/") + "/"
    if not topic.startswith(head):
        raise TheengsError("schema", f"topic {topic!r} is not under {head!r}")
    parts = topic[len(head):].split("/")
    if len(parts) != 3 or parts[1] != LEVEL:
        raise TheengsError("schema", f"topic {topic!r}: expected {head}{{gateway}}/{LEVEL}/{{address}}")
    gateway, _, address = parts
    for what, value in (("gateway", gateway), ("address", address)):
        problem = chunk_problem(value)
        if problem is not None:
            raise TheengsError("schema", f"topic {topic!r}: {what} {value!r} {problem}")
    return gateway, address


def _number(obj: dict, name: str) -> float | None:
    v = obj.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        return None
    return float(v)


def parse_message(topic: str, payload: bytes, base: str = DEFAULT_BASE) -> TheengsReading:
    """Validate one MQTT message; returns the reading or raises :class:`TheengsError`."""
    gateway, address = parse_topic(topic, base)
    obj, rssi = read_json_rssi(payload, TheengsError, MAX_PAYLOAD_BYTES)
    target = obj.get("id", address)
    if not isinstance(target, str):
        raise TheengsError("schema", f"'id' must be a string, got {type(target).__name__} {target!r:.40}")
    problem = chunk_problem(target)
    if problem is not None:
        raise TheengsError("schema", f"'id' {target!r:.60} {problem}")
    tx = _number(obj, "txpower")
    if tx is not None and not RSSI_MIN_DBM <= tx <= RSSI_MAX_DBM:
        tx = None  # not a power: the reading is kept as heard
    dist = _number(obj, "distance")
    if dist is not None and not 0.0 <= dist <= 1e4:
        dist = None  # a broken distance: the RSSI is used
    return TheengsReading(gateway, target, rssi, tx, dist)


def to_scan(reading: TheengsReading, t_s: float, seq: int, site_id: str | None = None,
            reference: str = "none", pathloss=None) -> ScanReport:
    """The gateway scan of one reading: gateway = source (anchor), tag = the one reading's id (target).

    reference: one of :data:`REFERENCES` (module docstring); pathloss: blepos's path-loss model of this
    gateway, needed for "txpower" and "distance". A reading without the field it asks for (or with a
    ``txpower`` above :data:`TXPOWER_1M_MAX_DBM`) is taken as heard; the result is clipped to the
    valid range."""
    if reference not in REFERENCES:
        raise ValueError(f"reference {reference!r}: expected one of {REFERENCES}")
    rssi = reading.rssi_dbm
    if reference == "distance" and reading.distance_m is not None:
        rssi = rssi_at(pathloss, reading.distance_m)
    elif (reference == "txpower" and reading.txpower_dbm is not None
          and reading.txpower_dbm <= TXPOWER_1M_MAX_DBM):
        rssi = rssi - reading.txpower_dbm + reference_at_1m(pathloss)
    rssi = min(max(rssi, RSSI_MIN_DBM), RSSI_MAX_DBM)
    return ScanReport(source_id=reading.gateway_id, kind="gateway", t_s=t_s, seq=seq, site_id=site_id,
                      readings=(ScanReading(id=reading.target_id, rssi_dbm=rssi),))


def site_scan(reading: TheengsReading, t_s: float, seq: int, site, reference: str = "none",
              site_id: str | None = None) -> ScanReport:
    """:func:`to_scan` with the gateway's path loss from ``site`` (the gateway must be an anchor of the
    site unless ``reference`` is "none")."""
    pl = site.pathloss_for(reading.gateway_id) if reference != "none" else None
    return to_scan(reading, t_s, seq, site_id, reference, pl)
