"""A simulated ESPresense house: a companion ``config.yaml`` of two floors and what its nodes publish.

The tests and `blepos experiment espresense` use it in place of a real
capture: :func:`house_config` is a two-floor house (10 m x 8 m, 2.8 m a
storey, three rooms and four nodes a floor), :func:`house_capture` the MQTT
lines ``mosquitto_sub -v -F %j -t 'espresense/#'`` would print while devices
stand still at known points (the format `blepos import espresense-capture`
reads).

The radio, per node-device pair (choices, not measurements; docs/espresense.md):

- reference power at 1 m: the node's ``rssi@1m`` plus a calibration error,
  N(0, ``calib_sigma_db``): the user calibrated the nodes, not perfectly;
- log-distance loss with exponent ``gamma`` on the 3-D distance, plus
  ``floor_db`` per floor between device and node;
- a static shadowing offset N(0, ``shadow_sigma_db``) per pair (the device
  stands still) and N(0, ``noise_sigma_db``) per message; rounded to dBm;
- a message is lost below ``sensitivity_dbm`` and with ``drop`` probability;
- ``distance`` as ESPresense computes it, 10^((rssi@1m - rssi) / (10
  ``absorption``)), with the nodes' absorption setting.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from blepos.core.pathloss import log_distance_dbm, log_distance_range_m

__all__ = ["HouseRadio", "house_capture", "house_config"]

STOREY_M = 2.8
_ROOMS = {
    "ground": [("Kitchen", [[0, 0], [4, 0], [4, 4], [0, 4]]), ("Hall", [[0, 4], [4, 4], [4, 8], [0, 8]]),
               ("Living Room", [[4, 0], [10, 0], [10, 8], [4, 8]])],
    "upstairs": [("Bedroom", [[0, 0], [6, 0], [6, 8], [0, 8]]), ("Bathroom", [[6, 0], [10, 0], [10, 3], [6, 3]]),
                 ("Office", [[6, 3], [10, 3], [10, 8], [6, 8]])],
}
# (name, x, y, height above its floor, rssi@1m): spread over each floor, calibrations differing by node
_NODES = {
    "ground": [("Kitchen", 0.5, 0.8, 1.2, -63), ("Hall", 1.0, 7.5, 2.0, -68), ("Living Room", 9.5, 1.0, 1.0, -58),
               ("Dining", 8.0, 7.6, 1.5, -71)],
    "upstairs": [("Bedroom", 0.6, 2.0, 1.0, -60), ("Landing", 3.0, 7.6, 2.2, -66), ("Bathroom", 9.6, 0.5, 1.8, -70),
                 ("Office", 9.4, 6.5, 0.8, -62)],
}


def house_config() -> dict:
    """The companion config of the simulated house (a mapping; ``yaml.safe_dump`` writes config.yaml)."""
    floors, nodes = [], []
    for k, fid in enumerate(("ground", "upstairs")):
        z0 = k * STOREY_M
        floors.append({"id": fid, "name": fid.title(), "bounds": [[0, 0, z0], [10, 8, z0 + STOREY_M]],
                       "rooms": [{"name": n, "points": p} for n, p in _ROOMS[fid]]})
        for name, x, y, h, _ in _NODES[fid]:
            nodes.append({"name": name, "point": [x, y, round(z0 + h, 3)], "floors": [fid]})
    return {"mqtt": {"host": "mosquitto", "port": 1883}, "floors": floors, "nodes": nodes,
            "devices": [{"id": "watch:*"}, {"id": "phone:*"}]}


def _node_table(cfg: dict) -> list[tuple[str, np.ndarray, float]]:
    from blepos.tools.datasets.espresense import snake_id

    calib = {name: r for ns in _NODES.values() for name, _, _, _, r in ns}
    return [(snake_id(n["name"]), np.array(n["point"], float), float(calib[n["name"]])) for n in cfg["nodes"]]


@dataclass(frozen=True)
class HouseRadio:
    """The simulated radio of :mod:`blepos.tools.sim.house` (see the module's docstring)."""

    gamma: float = 2.5
    floor_db: float = 8.0
    calib_sigma_db: float = 2.0
    shadow_sigma_db: float = 3.0
    noise_sigma_db: float = 3.0
    sensitivity_dbm: float = -95.0
    drop: float = 0.1
    absorption: float = 3.5
    interval_s: float = 1.0


def _floor_of(z: float) -> int:
    return int(z // STOREY_M)


def house_capture(cfg: dict, devices: dict[str, tuple[float, float, float]], duration_s: float,
                  rng: np.random.Generator, radio: HouseRadio = HouseRadio(),
                  t0_s: float = 1_766_000_000.0) -> list[dict]:
    """The capture lines of ``devices`` (id -> (x, y, z) in the house, standing still) over ``duration_s``:
    each node reports each device it hears about every ``radio.interval_s``. Lines in arrival order,
    objects of ``mosquitto_sub -F %j`` (``payload`` a JSON string)."""
    nodes = _node_table(cfg)
    pairs = {}
    for dev, p in devices.items():
        for nid, q, r1 in nodes:
            pairs[dev, nid] = (np.asarray(p, float), q, r1, r1 + rng.normal(0, radio.calib_sigma_db),
                               rng.normal(0, radio.shadow_sigma_db))
    events = []
    for (dev, nid), (p, q, r1, ref, shadow) in pairs.items():
        d = max(float(np.linalg.norm(p - q)), 0.1)
        floors = abs(_floor_of(p[2]) - _floor_of(q[2]))
        mean = log_distance_dbm(ref, radio.gamma, 1.0, d) - radio.floor_db * floors + shadow  # ref: at 1 m
        t = t0_s + rng.uniform(0, radio.interval_s)
        while t < t0_s + duration_s:
            rssi = float(np.round(mean + rng.normal(0, radio.noise_sigma_db)))
            if rssi >= radio.sensitivity_dbm and rng.random() >= radio.drop:
                events.append((t, dev, nid, rssi, r1))
            t += radio.interval_s * rng.uniform(0.8, 1.2)
    events.sort()
    lines = []
    for t, dev, nid, rssi, r1 in events:
        dist = log_distance_range_m(r1, radio.absorption, 1.0, rssi)  # the node's own estimate
        payload = json.dumps({"id": dev, "rssi@1m": r1, "rssi": rssi, "raw": round(dist, 2),
                              "distance": round(dist, 2), "int": int(radio.interval_s * 1000)},
                             separators=(",", ":"))
        tst = datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="microseconds")
        lines.append({"tst": tst, "topic": f"espresense/devices/{dev}/{nid}", "qos": 0, "retain": 0,
                      "payloadlen": len(payload), "payload": payload})
    return lines
