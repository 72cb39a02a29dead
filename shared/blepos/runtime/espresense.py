"""ESPresense gateway messages -> gateway scans (pure; no MQTT, no clock here).

ESPresense nodes (ESP32 gateways) publish one MQTT message per heard device on
``{base}/{device_id}/{node_id}`` (``base`` is ``espresense/devices``), a JSON
object such as::

    {"mac": "58b1294494d3", "id": "watch:darrell", "name": "Darrell's Watch", "idType": 250,
     "rssi@1m": -69, "rssi": -68, "raw": 0.93, "distance": 0.85, "int": 628}

There is no timestamp and no sequence number. This is the gateway set-up of
docs/architecture.md: the node is the anchor (it must be in the site), the device is
the target. One message becomes one :class:`~blepos.wire.schemas.ScanReport` of kind
``gateway`` with a single reading: ``source_id`` = node, ``readings[0].id`` =
device, ``t_s`` = the arrival time the caller gives, ``seq`` = the caller's
per-node counter. The ids come from the topic (ESPresense puts the payload's
``id`` in the topic). ``rssi_dbm`` is the payload's ``rssi``, referred to the
node's own calibration when the caller asks for it: ``rssi@1m`` is what that
node expects to hear from that device at 1 m, so the reading becomes
``rssi - rssi@1m + ref``, ``ref`` being blepos's path-loss model of the node at
1 m (:func:`reference_at_1m`). Or the node's own ``distance`` (its rssi@1m and
absorption setting) is the measurement, carried as the RSSI that blepos's
path-loss model gives at that distance (:func:`rssi_at`), so the filter's
range is the node's.

Bad input raises :class:`EspresenseError` with an ingest reason code:
``too_large``, ``malformed`` (not UTF-8 JSON), ``schema`` (wrong topic shape,
ids that are not key chunks, not an object, ``rssi`` missing or not a number)
or ``out_of_range`` (``rssi`` outside [-127, 20] dBm).
"""

from __future__ import annotations

import json
import math
from typing import NamedTuple

from blepos.core.pathloss import PathLoss
from blepos.wire.keys import chunk_problem
from blepos.wire.schemas import RSSI_MAX_DBM, RSSI_MIN_DBM, ScanReading, ScanReport

__all__ = [
    "DEFAULT_BASE",
    "ENCODING",
    "MAX_PAYLOAD_BYTES",
    "EspresenseError",
    "EspresenseReading",
    "parse_message",
    "read_json_rssi",
    "parse_topic",
    "REFERENCES",
    "reference_at_1m",
    "rssi_at",
    "site_scan",
    "to_scan",
]

DEFAULT_BASE = "espresense/devices"
REFERENCES = ("rssi@1m", "distance", "none")
"""What an ESPresense reading's RSSI becomes (:func:`to_scan`): referred to the node's rssi@1m, the RSSI of
the node's distance on blepos's model, or as sent."""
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
    """One parsed message: the node that heard, the device heard, the RSSI in dBm, and the node's
    calibrated RSSI of that device at 1 m (``rssi@1m``; None when the message has none)."""

    node_id: str
    device_id: str
    rssi_dbm: float
    rssi_1m_dbm: float | None = None
    distance_m: float | None = None


def reference_at_1m(pathloss: PathLoss) -> float:
    """A path-loss model's mean RSSI at 1 m, dBm: a - 10 gamma log10(1 m / d0)."""
    return float(pathloss.mean_dbm(1.0))


def rssi_at(pathloss: PathLoss, distance_m: float) -> float:
    """A path-loss model's mean RSSI at a distance (at least 0.1 m), dBm: a - 10 gamma log10(d / d0)."""
    return float(pathloss.mean_dbm(max(distance_m, 0.1)))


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


def read_json_rssi(payload: bytes, error: type[ValueError], max_bytes: int) -> tuple[dict, float]:
    """The JSON object of an MQTT gateway message and its ``rssi`` (dBm, in range); raises ``error(reason_code,
    detail)`` (too_large, malformed, schema, out_of_range) otherwise."""
    if len(payload) > max_bytes:
        raise error("too_large", f"payload of {len(payload)} bytes exceeds {max_bytes}")
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise error("malformed", f"not UTF-8 JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise error("schema", f"payload must be a JSON object, got {type(obj).__name__}")
    if "rssi" not in obj:
        raise error("schema", "payload has no 'rssi'")
    rssi = obj["rssi"]
    if isinstance(rssi, bool) or not isinstance(rssi, (int, float)):
        raise error("schema", f"'rssi' must be a number, got {type(rssi).__name__} {rssi!r:.40}")
    rssi = float(rssi)
    if not math.isfinite(rssi) or not RSSI_MIN_DBM <= rssi <= RSSI_MAX_DBM:
        raise error("out_of_range", f"'rssi' {rssi} dBm is outside [{RSSI_MIN_DBM:g}, {RSSI_MAX_DBM:g}]")
    return obj, rssi


def parse_message(topic: str, payload: bytes, base: str = DEFAULT_BASE) -> EspresenseReading:
    """Validate one MQTT message; returns the reading or raises :class:`EspresenseError`."""
    device_id, node_id = parse_topic(topic, base)
    obj, rssi = read_json_rssi(payload, EspresenseError, MAX_PAYLOAD_BYTES)
    ref = obj.get("rssi@1m")
    ref = float(ref) if isinstance(ref, (int, float)) and not isinstance(ref, bool) else None
    if ref is not None and not (math.isfinite(ref) and RSSI_MIN_DBM <= ref <= RSSI_MAX_DBM):
        ref = None  # a broken calibration value: the reading is kept as sent
    dist = obj.get("distance")
    dist = float(dist) if isinstance(dist, (int, float)) and not isinstance(dist, bool) else None
    if dist is not None and not (math.isfinite(dist) and 0.0 <= dist <= 1e4):
        dist = None  # a broken distance: the RSSI is used
    return EspresenseReading(node_id, device_id, rssi, ref, dist)


def to_scan(reading: EspresenseReading, t_s: float, seq: int, site_id: str | None = None,
            ref_1m_dbm: float | None = None, pathloss=None) -> ScanReport:
    """The gateway scan for one reading: node = source (anchor), device = the one reading's id (target).

    ref_1m_dbm: blepos's model of this node at 1 m; given, and the message carrying ``rssi@1m``, the
    RSSI is referred to the node's calibration (``rssi - rssi@1m + ref_1m_dbm``). pathloss: blepos's
    model of this node; given, and the message carrying ``distance``, the RSSI is the model's at that
    distance (:func:`rssi_at`). Either clipped to the valid range; without the field, the RSSI as sent."""
    rssi = reading.rssi_dbm
    if pathloss is not None and reading.distance_m is not None:
        rssi = min(max(rssi_at(pathloss, reading.distance_m), RSSI_MIN_DBM), RSSI_MAX_DBM)
    elif ref_1m_dbm is not None and reading.rssi_1m_dbm is not None:
        rssi = min(max(rssi - reading.rssi_1m_dbm + ref_1m_dbm, RSSI_MIN_DBM), RSSI_MAX_DBM)
    return ScanReport(source_id=reading.node_id, kind="gateway", t_s=t_s, seq=seq, site_id=site_id,
                      readings=(ScanReading(id=reading.device_id, rssi_dbm=rssi),))


def site_scan(reading: EspresenseReading, t_s: float, seq: int, site, reference: str = "rssi@1m",
              site_id: str | None = None) -> ScanReport:
    """:func:`to_scan` with the node's path loss from ``site`` and ``reference`` one of :data:`REFERENCES`
    (the node must be an anchor of the site unless ``reference`` is "none")."""
    if reference not in REFERENCES:
        raise ValueError(f"reference {reference!r}: expected one of {REFERENCES}")
    pl = site.pathloss_for(reading.node_id) if reference != "none" else None
    if reference == "rssi@1m":
        return to_scan(reading, t_s, seq, site_id, ref_1m_dbm=reference_at_1m(pl))
    return to_scan(reading, t_s, seq, site_id, pathloss=pl)
