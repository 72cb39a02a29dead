"""Writes the example captures of the docs: docs/examples/espresense-capture.jsonl (docs/espresense.md)
and docs/examples/theengs-capture.jsonl (docs/gateways.md), as `mosquitto_sub -v -F %j` prints them.

Run once (``python tests/data/make_example_captures.py``); the output is committed. Written for
blepos, no real house: the 8 m x 6 m ground floor of the docs' example config.yaml and site file,
one tag standing still for 30 s (at ESPRESENSE_AT, THEENGS_AT), heard by four gateways about once a
second each, RSSI from the paper's Table I log-distance model plus 4 dB Gaussian noise rounded to
whole dBm; and one message on another topic of each system (a node's telemetry, a gateway's LWT),
which the importers count as ``other_topic``.
"""

import json
import math
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
A_DBM, GAMMA, D0_M, SIGMA_DB = -64.53, 1.72, 1.78, 4.0
T0 = datetime(2026, 3, 14, 9, 30, 0, tzinfo=timezone(timedelta(hours=1)))
SECONDS = 30
ESPRESENSE_NODES = {"kitchen": (0.5, 0.5, 1.0), "lounge": (7.5, 0.5, 1.2), "study": (0.5, 5.5, 1.0),
                    "hallway": (7.5, 5.5, 2.0)}
ESPRESENSE_AT = (5.5, 2.0, 1.0)
THEENGS_GATEWAYS = {"kitchen_pi": (0.5, 0.5, 1.0), "lounge_pi": (7.5, 0.5, 1.2), "study_esp32": (0.5, 5.5, 1.0),
                    "hall_pi": (7.5, 5.5, 2.0)}
THEENGS_AT = (2.0, 4.5, 1.0)


def rssi(at, node, rng) -> int:
    d = max(math.dist(at, node), 0.1)
    return int(round(A_DBM - 10 * GAMMA * math.log10(d / D0_M) + rng.normal(0, SIGMA_DB)))


def line(t: datetime, topic: str, payload) -> str:
    text = payload if isinstance(payload, str) else json.dumps(payload, separators=(",", ":"))
    return json.dumps({"tst": t.strftime("%Y-%m-%dT%H:%M:%S.%f%z"), "topic": topic, "qos": 0, "retain": 0,
                       "payloadlen": len(text.encode()), "payload": text}, separators=(",", ":"))


def espresense(rng) -> list[str]:
    out = []
    for k in range(SECONDS):
        for j, (node, p) in enumerate(ESPRESENSE_NODES.items()):
            t = T0 + timedelta(seconds=k + 0.2 * j + float(rng.uniform(0, 0.15)))
            r = rssi(ESPRESENSE_AT, p, rng)
            dist = round(10 ** ((-65 - r) / 35), 2)  # what a node with rssi@1m -65 and absorption 3.5 reports
            out.append(line(t, f"espresense/devices/phone:alex/{node}",
                            {"id": "phone:alex", "name": "Alex phone", "rssi@1m": -65, "rssi": r,
                             "raw": dist, "distance": dist, "mac": "6e2f0a9c41d7", "int": 500 + int(rng.integers(0, 40))}))
        if k == 10:
            out.append(line(T0 + timedelta(seconds=k + 0.9), "espresense/rooms/study/telemetry",
                            {"ip": "192.0.2.23", "uptime": 86400 + k, "firm": "esp32", "rssi": -58, "adverts": 41}))
    return out


def theengs(rng) -> list[str]:
    out = []
    for k in range(SECONDS):
        for j, (gw, p) in enumerate(THEENGS_GATEWAYS.items()):
            t = T0 + timedelta(seconds=k + 0.2 * j + float(rng.uniform(0, 0.15)))
            r = rssi(THEENGS_AT, p, rng)
            if gw == "study_esp32":  # an OpenMQTTGateway ESP32: the raw advertisement and its distance estimate
                payload = {"id": "D4:A1:C3:7F:0E:25", "mac_type": 0, "adv_type": 0, "rssi": r,
                           "distance": round(10 ** ((-59 - r) / 20), 2)}
            else:  # Theengs Gateway on a Raspberry Pi: the advertisement decoded as an iBeacon
                payload = {"id": "D4:A1:C3:7F:0E:25", "name": "keyring", "rssi": r, "brand": "GENERIC",
                           "model": "iBeacon", "model_id": "IBEACON", "mfid": "4c00",
                           "uuid": "2f1b9d3ea6c84e0b9a51c7d2e4f60813", "major": 3, "minor": 17, "txpower": -59}
            out.append(line(t, f"home/{gw}/BTtoMQTT/D4A1C37F0E25", payload))
        if k == 0:
            out.append(line(T0 + timedelta(seconds=0.05), "home/hall_pi/LWT", "online"))
    return out


def main():
    rng = np.random.default_rng(29)
    for name, lines in (("espresense-capture.jsonl", espresense(rng)), ("theengs-capture.jsonl", theengs(rng))):
        path = ROOT / "docs" / "examples" / name
        path.write_text("\n".join(lines) + "\n")
        print(f"wrote {path}: {len(lines)} lines")


if __name__ == "__main__":
    main()
