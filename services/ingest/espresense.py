"""ESPresense gateway messages -> gateway scans (pure; no MQTT, no clock here).

ESPresense nodes (ESP32 gateways) publish one MQTT message per heard device on
``{base}/{device_id}/{node_id}`` (``base`` is ``espresense/devices``), a JSON
object such as::

    {"mac": "58b1294494d3", "id": "watch:darrell", "name": "Darrell's Watch", "idType": 250,
     "rssi@1m": -69, "rssi": -68, "raw": 0.93, "distance": 0.85, "int": 628}

There is no timestamp and no sequence number. This is the gateway set-up of
docs/architecture.md: the node is the anchor (it must be in the site), the device is
the target. One message becomes one :class:`~blepos.schemas.ScanReport` of kind
``gateway`` with a single reading: ``source_id`` = node, ``readings[0].id`` =
device, ``rssi_dbm`` = the payload's ``rssi``, ``t_s`` = the arrival time the
caller gives, ``seq`` = the caller's per-node counter. Only ``rssi`` is read
from the payload; the ids come from the topic (ESPresense puts the payload's
``id`` in the topic). Everything else (``distance``, ``rssi@1m``, ...) is the
node's own estimate and ignored: blepos ranges with its own path-loss model.

Bad input raises :class:`EspresenseError` with an ingest reason code:
``too_large``, ``malformed`` (not UTF-8 JSON), ``schema`` (wrong topic shape,
ids that are not key chunks, not an object, ``rssi`` missing or not a number)
or ``out_of_range`` (``rssi`` outside [-127, 20] dBm).
"""

from __future__ import annotations

import json
import math
from typing import NamedTuple

from blepos.keys import chunk_problem
from blepos.schemas import RSSI_MAX_DBM, RSSI_MIN_DBM, ScanReading, ScanReport

__all__ = [
    "DEFAULT_BASE",
    "ENCODING",
    "MAX_PAYLOAD_BYTES",
    "EspresenseError",
    "EspresenseReading",
    "parse_message",
    "parse_topic",
    "to_scan",
]

DEFAULT_BASE = "espresense/devices"
ENCODING = "application/x-espresense+json"
"""The ``Incoming.encoding`` the MQTT input gives its samples, so ingest knows to convert them."""
MAX_PAYLOAD_BYTES = 16 * 1024
"""A device message is about 200 bytes; anything far larger is not one."""


class EspresenseError(ValueError):
    """An ESPresense message that cannot become a scan; ``reason_code`` as in ErrorReport."""

    def __init__(self, reason_code: str, detail: str) -> None:
        self.reason_code = reason_code
        self.detail = detail
        super().__init__(f"{reason_code}: {detail}")


class EspresenseReading(NamedTuple):
    """One parsed message: the node that heard, the device heard, the RSSI in dBm."""

    node_id: str
    device_id: str
    rssi_dbm: float


def parse_topic(topic: str, base: str = DEFAULT_BASE) -> tuple[str, str]:
    """``{base}/{device_id}/{node_id}`` -> (device_id, node_id); raises EspresenseError('schema')."""
    head = base.rstrip("/") + "/"
    if not topic.startswith(head):
        raise EspresenseError("schema", f"topic {topic!r} is not under {head!r}")
    parts = topic[len(head):].split("/")
    if len(parts) != 2:
        raise EspresenseError("schema", f"topic {topic!r}: expected {head}{{device_id}}/{{node_id}}")
    device_id, node_id = parts
    for what, value in (("device id", device_id), ("node id", node_id)):
        problem = chunk_problem(value)
        if problem is not None:
            raise EspresenseError("schema", f"topic {topic!r}: {what} {value!r} {problem}")
    return device_id, node_id


def parse_message(topic: str, payload: bytes, base: str = DEFAULT_BASE) -> EspresenseReading:
    """Validate one MQTT message; returns the reading or raises :class:`EspresenseError`."""
    device_id, node_id = parse_topic(topic, base)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise EspresenseError("too_large", f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise EspresenseError("malformed", f"not UTF-8 JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise EspresenseError("schema", f"payload must be a JSON object, got {type(obj).__name__}")
    if "rssi" not in obj:
        raise EspresenseError("schema", "payload has no 'rssi'")
    rssi = obj["rssi"]
    if isinstance(rssi, bool) or not isinstance(rssi, (int, float)):
        raise EspresenseError("schema", f"'rssi' must be a number, got {type(rssi).__name__} {rssi!r:.40}")
    rssi = float(rssi)
    if not math.isfinite(rssi) or not RSSI_MIN_DBM <= rssi <= RSSI_MAX_DBM:
        raise EspresenseError("out_of_range", f"'rssi' {rssi} dBm is outside [{RSSI_MIN_DBM:g}, {RSSI_MAX_DBM:g}]")
    return EspresenseReading(node_id, device_id, rssi)


def to_scan(reading: EspresenseReading, t_s: float, seq: int, site_id: str | None = None) -> ScanReport:
    """The gateway scan for one reading: node = source (anchor), device = the one reading's id (target)."""
    return ScanReport(source_id=reading.node_id, kind="gateway", t_s=t_s, seq=seq, site_id=site_id,
                      readings=(ScanReading(id=reading.device_id, rssi_dbm=reading.rssi_dbm),))
