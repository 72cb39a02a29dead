"""`blepos import espresense-capture`: a captured ESPresense MQTT stream -> a blepos recording.

The capture is what ``mosquitto_sub -v -F %j -t 'espresense/#'`` prints (or
``%J``): one JSON object a line with ``tst`` (ISO 8601 time of arrival),
``topic`` and ``payload`` (the message as an escaped string with ``%j``, as
the decoded JSON object with ``%J``)::

    {"tst":"2026-12-20T18:02:11.123456+0100","topic":"espresense/devices/watch:ann/kitchen","qos":0,
     "retain":0,"payloadlen":97,"payload":"{\\"id\\":\\"watch:ann\\",\\"rssi@1m\\":-65,\\"rssi\\":-71.5}"}

Each device message becomes the gateway scan the live MQTT input makes of it
(:func:`blepos.runtime.espresense.parse_message` and ``to_scan``:
node = source, device = the reading's id, the RSSI referred to the node's
``rssi@1m`` as ingest refers it by default), with ``t_s`` the
line's ``tst`` and ``seq`` counting per node. With ``--truth X,Y[,Z]`` the
recording also holds a static truth pose for each device at its first and
last message, so that `blepos eval` and `blepos replay` work on it.

Lines that cannot become a scan are counted by reason and reported:
``malformed`` (not JSON), ``schema`` (no ``tst``/``topic``/``payload``, a bad
time, a bad topic or payload), ``too_large``, ``out_of_range`` (RSSI), and
``unknown_anchor`` (a node the site does not have); messages on other topics
(``espresense/rooms/...``, settings, telemetry) are counted as
``other_topic``. Every valid device message of a known node is written; a
capture of which nothing converts writes no file (and the command exits 1).
The same conversion reads OpenMQTTGateway / Theengs Gateway captures
(:mod:`blepos.tools.datasets.theengs_capture`) through :func:`convert_stream`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from datetime import datetime
from pathlib import Path

from blepos.wire.recording import RecordingWriter
from blepos.wire.site import SiteError, load_site
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = ["CaptureResult", "convert_capture", "convert_stream", "main", "parse_truth", "parse_tst", "report"]


def parse_tst(text: str) -> float:
    """ISO 8601 time (mosquitto's ``tst``, e.g. ``2026-12-20T18:02:11.123456+0100`` or ``...Z``) -> unix s."""
    s = str(text).strip()
    if s.endswith("Z"):
        s = s[:-1] + "+00:00"
    dt = datetime.fromisoformat(s)
    if dt.tzinfo is None:
        raise ValueError(f"time {text!r} has no UTC offset")
    return dt.timestamp()


class CaptureResult:
    """What a conversion did: scans written, devices, bad lines by reason (with an example each)."""

    def __init__(self) -> None:
        self.lines = 0
        self.scans = 0
        self.devices: Counter = Counter()
        self.rejected: Counter = Counter()
        self.examples: dict[str, str] = {}

    def reject(self, reason: str, lineno: int, detail: str) -> None:
        self.rejected[reason] += 1
        self.examples.setdefault(reason, f"line {lineno}: {detail}"[:300])


def _payload_bytes(payload) -> bytes:
    if isinstance(payload, str):
        return payload.encode("utf-8")
    return json.dumps(payload).encode("utf-8")  # %J: the decoded JSON object


def convert_capture(capture: Path, site, out: Path, *, truth_xyz=None, base: str | None = None,
                    device: str | None = None, reference: str = "rssi@1m") -> CaptureResult:
    """Convert ``capture`` (JSON lines, see the module docstring) into the recording ``out`` (not written
    when nothing converts)."""
    from blepos.runtime import espresense

    base = espresense.DEFAULT_BASE if base is None else base
    return convert_stream(
        capture, site, out, under_base=lambda topic: topic.startswith(base.rstrip("/") + "/"),
        parse=lambda topic, payload: espresense.parse_message(topic, payload, base),
        ids=lambda r: (r.node_id, r.device_id), error=espresense.EspresenseError,
        scan=lambda r, t_s, seq: espresense.site_scan(r, t_s, seq, site, reference, site.site_id),
        truth_xyz=truth_xyz, device=device, description="ESPresense MQTT capture",
        meta={"base_topic": base, "reference": reference})


def convert_stream(capture: Path, site, out: Path, *, under_base, parse, ids, error, scan, truth_xyz=None,
                   device: str | None = None, description: str, meta: dict) -> CaptureResult:
    """A capture of one-reading gateway messages -> the recording ``out``, written only if a scan converts.

    under_base(topic): whether a topic is one of the format's (others are counted as ``other_topic``);
    parse(topic, payload bytes): the reading, or raises ``error`` (with ``reason_code``, ``detail``);
    ids(reading): (anchor, target); scan(reading, t_s, seq): its gateway scan."""
    anchors = set(site.anchor_ids())
    res = CaptureResult()
    seq: Counter = Counter()
    first_last: dict[str, list[float]] = {}
    scans = []
    with open(capture, "rb") as fh:
        for lineno, raw in enumerate(fh, 1):
            if not raw.strip():
                continue
            res.lines += 1
            try:
                obj = json.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                res.reject("malformed", lineno, f"not a JSON line: {exc}")
                continue
            if not isinstance(obj, dict) or not all(k in obj for k in ("tst", "topic", "payload")):
                res.reject("schema", lineno, "expected an object with tst, topic and payload (mosquitto_sub -F %j)")
                continue
            topic = str(obj["topic"])
            if not under_base(topic):
                res.rejected["other_topic"] += 1
                continue
            try:
                t_s = parse_tst(obj["tst"])
            except (TypeError, ValueError) as exc:
                res.reject("schema", lineno, f"tst: {exc}")
                continue
            try:
                r = parse(topic, _payload_bytes(obj["payload"]))
            except error as exc:
                res.reject(exc.reason_code, lineno, exc.detail)
                continue
            anchor, target = ids(r)
            if device is not None and target != device:
                res.rejected["other_device"] += 1
                continue
            if anchor not in anchors:
                res.reject("unknown_anchor", lineno, f"{anchor!r} is not an anchor of site {site.site_id!r}")
                continue
            scans.append(scan(r, t_s, seq[anchor]))
            seq[anchor] += 1
            res.devices[target] += 1
            fl = first_last.setdefault(target, [t_s, t_s])
            fl[0], fl[1] = min(fl[0], t_s), max(fl[1], t_s)
    res.scans = len(scans)
    if not scans:
        return res
    scans.sort(key=lambda s: s.t_s)
    meta = {"source_file": capture.name, "format": "mosquitto_sub -F %j", **meta, "rejected": dict(res.rejected)}
    with RecordingWriter(out, site_id=site.site_id, description=description, meta=meta) as w:
        if truth_xyz is not None:
            for dev, (t0, t1) in sorted(first_last.items()):
                for t in sorted({t0, t1}):
                    w.write_truth(dev, t, truth_xyz[0], truth_xyz[1], truth_xyz[2] if len(truth_xyz) > 2 else None)
        for sc in scans:
            w.write_scan(sc)
    return res


def parse_truth(prog: str, text: str | None):
    """``--truth X,Y[,Z]`` -> a tuple, None without it; raises SystemExit(2) with a message when bad."""
    if not text:
        return None
    try:
        truth = tuple(float(v) for v in text.split(","))
        if len(truth) not in (2, 3):
            raise ValueError
    except ValueError:
        print(f"{prog}: error: --truth {text!r}: give X,Y or X,Y,Z in m", file=sys.stderr)
        raise SystemExit(2) from None
    return truth


def report(prog: str, out: Path, res: CaptureResult, truth_text: str | None, what: str) -> int:
    """Print what a conversion did; 0 when it wrote scans, 1 when nothing converted (no file written)."""
    if res.scans:
        print(f"wrote {out}: {res.scans} scans of {len(res.devices)} device(s) "
              f"({', '.join(f'{d} {n}' for d, n in res.devices.most_common(5))}) from {res.lines} lines"
              + (f"; truth ({truth_text}) for each device" if truth_text else ""))
    else:
        print(f"{prog}: nothing converted from {res.lines} lines, so no {out} written: the capture holds no "
              f"valid {what} of an anchor of the site (the lines below say why)", file=sys.stderr)
    if res.rejected:
        stream = sys.stdout if res.scans else sys.stderr
        print("lines not converted: " + ", ".join(f"{r} {n}" for r, n in res.rejected.most_common()), file=stream)
        for reason, ex in res.examples.items():
            print(f"  {reason}: {ex}", file=stream)
    return 0 if res.scans else 1


def main(argv: list[str] | None = None) -> int:
    """``blepos import espresense-capture CAPTURE --site SITE --out REC [--truth X,Y,Z]``."""
    from blepos.runtime import espresense

    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos import espresense-capture",
        description="Convert a captured ESPresense MQTT stream (JSON lines of `mosquitto_sub -v -F %j`) into a "
                    "blepos recording of gateway scans with the capture's timestamps, for `blepos eval` and "
                    "`blepos replay`. Bad lines are counted and reported with their reason.")
    p.add_argument("capture", type=Path, help="capture file: one JSON object a line with tst, topic, payload")
    p.add_argument("--site", type=Path, required=True, help="site file (from `blepos import espresense`)")
    p.add_argument("--out", type=Path, required=True, help="recording to write (.jsonl or .jsonl.gz)")
    p.add_argument("--truth", help="x,y[,z] in m: a static truth pose of each device (it stood still)")
    p.add_argument("--device", help="keep only this device id (default: every device)")
    p.add_argument("--base-topic", default=None, help="the nodes' MQTT base topic (default espresense/devices)")
    p.add_argument("--reference", choices=espresense.REFERENCES, default="rssi@1m",
                   help="refer each RSSI to the node's rssi@1m calibration, use the node's distance, or take the "
                        "RSSI as sent: as ingest's --espresense-reference (default %(default)s)")
    args = p.parse_args(argv)
    truth = parse_truth(p.prog, args.truth)
    try:
        site = load_site(args.site)
        res = convert_capture(args.capture, site, args.out, truth_xyz=truth, base=args.base_topic,
                              device=args.device, reference=args.reference)
    except (SiteError, OSError) as exc:
        print(f"blepos import espresense-capture: error: {exc}", file=sys.stderr)
        return 2
    return report(p.prog, args.out, res, args.truth, "device message")
