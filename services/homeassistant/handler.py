"""Poses -> Home Assistant MQTT messages (pure: no broker inside, testable as it is).

Per target, on its first pose, two retained discovery configs (Home Assistant's
MQTT discovery, ``{prefix}/{component}/{object_id}/config``):

- a ``device_tracker`` (``source_type`` ``bluetooth_le``) whose state is the
  room the pose falls in (Home Assistant shows a state other than ``home`` /
  ``not_home`` as that zone's name), ``home`` inside the site but in no room,
  ``not_home`` outside its bounds; its attributes (``json_attributes_topic``)
  carry x, y, z, the floor, the room, the 2-sigma accuracy and the time;
- a ``sensor`` with the room name (``none`` outside every room).

Then on every pose (at most one per ``min_interval_s`` of data time per
target) the tracker state, its attributes and the room. Topics of the state
are under ``{state_base}/{site}/{target}/``; ids are made of the characters
discovery allows (``[a-zA-Z0-9_-]``).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from pydantic import Field

from blepos.wire import codec
from blepos.runtime.bundles import unbundle
from blepos.runtime.messages import Incoming, Outgoing, Rejections, decode_incoming
from blepos.wire.keys import KeyParseError, Keys
from blepos.wire.schemas import PoseEstimate
from blepos.runtime.settings import BusSettings

SERVICE = "homeassistant"


class HomeAssistantSettings(BusSettings):
    """
    blepos homeassistant: each target's room and x/y/z to Home Assistant over MQTT.

    Subscribes to {prefix}/{site}/pose/** and publishes, per target, a device_tracker and a room sensor
    with Home Assistant's MQTT discovery (docs/espresense.md). Every flag is also a BLEPOS_* variable.
    """

    mqtt_url: str = Field("mqtt://127.0.0.1:1883", description="MQTT broker: mqtt://[user[:pass]@]host[:port]",
                          json_schema_extra={"cli": "main", "metavar": "URL"})
    discovery_prefix: str = Field("homeassistant", description="Home Assistant's MQTT discovery prefix",
                                  json_schema_extra={"cli": "main", "metavar": "PREFIX"})
    state_base: str = Field("blepos", description="topics of the states: {state_base}/{site}/{target}/...")
    min_interval_s: float = Field(1.0, ge=0.0, description="publish a target's state at most this often, s of data time")


def object_id(text: str) -> str:
    """``text`` with every character outside [a-zA-Z0-9_-] as ``_``."""
    return re.sub(r"[^a-zA-Z0-9_-]", "_", text)


class HomeAssistantHandler:
    """Poses in, (topic, payload, retain) MQTT messages out via :meth:`messages`; nothing for Zenoh."""

    def __init__(self, site, keys: Keys, settings: HomeAssistantSettings | None = None, publish=None):
        self.site, self.keys = site, keys
        self.settings = settings or HomeAssistantSettings()
        self.publish = publish  # callable(topic, payload bytes, retain) -> None, or None to collect
        self.outbox: list[tuple[str, bytes, bool]] = []
        self.announced: set[str] = set()
        self.last_t: dict[str, float] = {}
        self.rejections = Rejections(SERVICE, keys)
        self.n = {"poses_received": 0, "states_published": 0, "discoveries_published": 0}

    def _send(self, topic: str, payload: Any, retain: bool) -> None:
        data = payload.encode() if isinstance(payload, str) else json.dumps(payload).encode()
        if self.publish is None:
            self.outbox.append((topic, data, retain))
        else:
            self.publish(topic, data, retain)

    def _base(self, target: str) -> str:
        return f"{self.settings.state_base}/{object_id(self.site.site_id)}/{object_id(target)}"

    def discovery(self, target: str) -> list[tuple[str, dict]]:
        """The two discovery configs of ``target``: [(topic, payload)]."""
        uid = f"blepos_{object_id(self.site.site_id)}_{object_id(target)}"
        base = self._base(target)
        device = {"identifiers": [uid], "name": target, "manufacturer": "blepos", "model": "BLE tag"}
        p = self.settings.discovery_prefix
        return [
            (f"{p}/device_tracker/{uid}/config",
             {"name": None, "unique_id": uid, "state_topic": f"{base}/state",
              "json_attributes_topic": f"{base}/attributes", "payload_home": "home", "payload_not_home": "not_home",
              "source_type": "bluetooth_le", "device": device}),
            (f"{p}/sensor/{uid}_room/config",
             {"name": "Room", "unique_id": f"{uid}_room", "state_topic": f"{base}/room", "icon": "mdi:map-marker",
              "device": device}),
        ]

    def on_pose(self, pose: PoseEstimate) -> None:
        self.n["poses_received"] += 1
        t = pose.target_id
        if t not in self.announced:
            for topic, payload in self.discovery(t):
                self._send(topic, payload, True)
                self.n["discoveries_published"] += 1
            self.announced.add(t)
        last = self.last_t.get(t)
        if last is not None and pose.t_s - last < self.settings.min_interval_s:
            return
        self.last_t[t] = pose.t_s
        inside = bool(self.site.bounds.contains((pose.x_m, pose.y_m)))
        room = pose.room
        state = room if room else ("home" if inside else "not_home")
        (a, _), (_, d) = pose.cov_xy_m2
        base = self._base(t)
        self._send(f"{base}/state", state, False)
        self._send(f"{base}/attributes", {"x": round(pose.x_m, 3), "y": round(pose.y_m, 3),
                                          "z": None if pose.z_m is None else round(pose.z_m, 3),
                                          "floor": pose.floor, "room": room,
                                          "gps_accuracy": round(2.0 * math.sqrt(max(a + d, 0.0) / 2.0), 3),
                                          "t_s": pose.t_s, "site": self.site.site_id}, False)
        self._send(f"{base}/room", room or "none", False)
        self.n["states_published"] += 1

    # the blepos.runtime.messages handler protocol
    def handle(self, batch: list[Incoming], now_s: float) -> list[Outgoing]:
        batch, bad = unbundle(batch, self.keys)
        out = [self.rejections.reject(exc.reason_code, f"bundle: {exc.detail}", inc.key, now_s) for inc, exc in bad]
        for item in batch:
            try:
                kind, _ = self.keys.parse(item.key)
                if kind == "pose":
                    self.on_pose(decode_incoming(PoseEstimate, item))
            except (KeyParseError, codec.DecodeError) as exc:
                reason = getattr(exc, "reason_code", "schema")
                out.append(self.rejections.reject(reason, getattr(exc, "detail", str(exc)), item.key, now_s))
        return out

    def tick(self, now_s: float) -> list[Outgoing]:
        return []

    def counters(self) -> dict[str, Any]:
        return {**self.n, "targets": len(self.announced), "rejected": self.rejections.total}
