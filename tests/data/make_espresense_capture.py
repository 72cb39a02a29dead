"""Writes espresense_capture.jsonl: what ESPresense nodes of espresense_config.yaml would publish.

Run once (``python tests/data/make_espresense_capture.py``); the output is committed. Two
devices (a watch walking a line, a phone lying still) heard by the four ground-floor nodes,
RSSI from the log-distance model of the paper's Table I plus 4 dB Gaussian noise, rounded to
whole dBm as ESPresense reports; and a few bad messages, each line naming the rejection
ingest must give it ("expect"). Lines: {"dt_s": delay after the previous line, "topic",
"payload" (a JSON value) or "payload_text" (raw text), "expect": "ok" or a reason code}.
"""

import json
import math
from pathlib import Path

import numpy as np

NODES = {"kitchen": (1.0, 1.0, 1.2), "living_room": (9.0, 1.0, 1.5), "hall": (1.0, 7.0, 2.0),
         "porch": (9.5, 7.5, 0.5)}
A_DBM, GAMMA, D0_M, SIGMA_DB = -64.53, 1.72, 1.78, 4.0  # Table I (sigma: typical)


def rssi(p, node, rng):
    d = max(math.dist(p, NODES[node]), 0.1)
    return int(round(A_DBM - 10 * GAMMA * math.log10(d / D0_M) + rng.normal(0, SIGMA_DB)))


def main():
    rng = np.random.default_rng(6)
    lines = []
    steps = 30
    for k in range(steps):
        watch = (1.0 + 8.0 * k / (steps - 1), 3.0 + 2.0 * k / (steps - 1), 1.0)
        phone = (6.0, 6.0, 0.8)
        for node in NODES:
            for dev, p, extra in (("watch:darrell", watch, {"mac": "58b1294494d3", "name": "Darrell's Watch",
                                                           "idType": 250, "rssi@1m": -69}),
                                  ("phone:ann", phone, {"mac": "c0ffee123456", "idType": 130, "rssi@1m": -59})):
                r = rssi(p, node, rng)
                payload = {"id": dev, **extra, "rssi": r, "raw": round(10 ** ((-69 - r) / 35), 2),
                           "distance": round(10 ** ((-69 - r) / 35), 2), "int": 600 + int(rng.integers(0, 60))}
                lines.append({"dt_s": 0.01, "topic": f"espresense/devices/{dev}/{node}", "payload": payload,
                              "expect": "ok"})
        if k == 5:
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/watch:darrell/kitchen",
                          "payload_text": "rssi=-60", "expect": "malformed"})
        if k == 10:
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/watch:darrell/hall",
                          "payload": {"id": "watch:darrell", "rssi": "loud"}, "expect": "schema"})
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/watch:darrell/hall",
                          "payload": {"id": "watch:darrell", "distance": 2.1}, "expect": "schema"})
        if k == 15:
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/phone:ann/porch",
                          "payload": {"id": "phone:ann", "rssi": 45}, "expect": "out_of_range"})
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/phone:ann/garage",
                          "payload": {"id": "phone:ann", "rssi": -70}, "expect": "unknown_anchor"})
        if k == 20:
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/phone:ann/porch/extra",
                          "payload": {"id": "phone:ann", "rssi": -70}, "expect": "schema"})
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/phone:ann",
                          "payload": {"id": "phone:ann", "rssi": -70}, "expect": "schema"})
            lines.append({"dt_s": 0.01, "topic": "espresense/devices/phone:ann/kitchen",
                          "payload": ["rssi", -70], "expect": "schema"})
    out = Path(__file__).with_name("espresense_capture.jsonl")
    out.write_text("".join(json.dumps(x, separators=(",", ":")) + "\n" for x in lines))
    print(f"wrote {out}: {len(lines)} messages")


if __name__ == "__main__":
    main()
