"""`blepos import theengs-capture`: a captured OpenMQTTGateway / Theengs Gateway MQTT stream -> a recording.

The capture is what ``mosquitto_sub -v -F %j -t 'home/+/BTtoMQTT/+'`` prints (or ``%J``), one
JSON object a line with ``tst`` (ISO 8601 time of arrival), ``topic`` and ``payload``, as for
`blepos import espresense-capture` (:mod:`blepos.tools.datasets.espresense_capture`)::

    {"tst":"2026-12-20T18:02:11.123456+0100","topic":"home/kitchen_pi/BTtoMQTT/D4A1C37F0E25","qos":0,
     "retain":0,"payloadlen":44,"payload":"{\\"id\\":\\"D4:A1:C3:7F:0E:25\\",\\"rssi\\":-67}"}

Each advertisement becomes the gateway scan that ingest's MQTT input makes of it
(:func:`blepos.runtime.theengs.parse_message` and ``site_scan``: gateway = source, the
payload's ``id`` = the reading's id, the RSSI as ``--reference`` says), with ``t_s`` the
line's ``tst`` and ``seq`` counting per gateway; ``--truth X,Y[,Z]`` adds a static truth pose
of each tag. Lines that cannot become a scan are counted by reason (``malformed``,
``schema``, ``too_large``, ``out_of_range``, ``unknown_anchor``; other topics, such as a
gateway's ``LWT`` or ``SYStoMQTT``, as ``other_topic``) and reported; every valid
advertisement heard by an anchor of the site is written. A capture of which nothing
converts writes no file (exit 1).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from blepos.runtime.helpfmt import DefaultsHelpFormatter
from blepos.tools.datasets.espresense_capture import CaptureResult, convert_stream, parse_truth, report
from blepos.wire.site import SiteError, load_site

__all__ = ["convert_theengs_capture", "main"]


def convert_theengs_capture(capture: Path, site, out: Path, *, truth_xyz=None, base: str | None = None,
                            device: str | None = None, reference: str = "none") -> CaptureResult:
    """Convert ``capture`` (JSON lines, see the module docstring) into the recording ``out`` (not written
    when nothing converts)."""
    from blepos.runtime import theengs

    base = theengs.DEFAULT_BASE if base is None else base
    head = base.rstrip("/") + "/"

    def under_base(topic: str) -> bool:  # what ingest subscribes: {base}/+/BTtoMQTT/+
        parts = topic[len(head):].split("/") if topic.startswith(head) else []
        return len(parts) == 3 and parts[1] == theengs.LEVEL

    return convert_stream(
        capture, site, out, under_base=under_base,
        parse=lambda topic, payload: theengs.parse_message(topic, payload, base),
        ids=lambda r: (r.gateway_id, r.target_id), error=theengs.TheengsError,
        scan=lambda r, t_s, seq: theengs.site_scan(r, t_s, seq, site, reference, site.site_id),
        truth_xyz=truth_xyz, device=device, description="OpenMQTTGateway / Theengs Gateway MQTT capture",
        meta={"base_topic": base, "reference": reference})


def main(argv: list[str] | None = None) -> int:
    """``blepos import theengs-capture CAPTURE --site SITE --out REC [--truth X,Y,Z]``."""
    from blepos.runtime import theengs

    p = argparse.ArgumentParser(
        formatter_class=DefaultsHelpFormatter, prog="blepos import theengs-capture",
        description="Convert a captured OpenMQTTGateway / Theengs Gateway MQTT stream (JSON lines of "
                    "`mosquitto_sub -v -F %j -t 'home/+/BTtoMQTT/+'`) into a blepos recording of gateway scans "
                    "with the capture's timestamps, for `blepos eval` and `blepos replay`. Bad lines are counted "
                    "and reported with their reason. See docs/gateways.md.")
    p.add_argument("capture", type=Path, help="capture file: one JSON object a line with tst, topic, payload")
    p.add_argument("--site", type=Path, required=True,
                   help="gateway-mode site file whose anchors are the gateways (by the name in their topic)")
    p.add_argument("--out", type=Path, required=True, help="recording to write (.jsonl or .jsonl.gz)")
    p.add_argument("--truth", help="x,y[,z] in m: a static truth pose of each tag (it stood still)")
    p.add_argument("--device", help="keep only this tag id (default: every tag)")
    p.add_argument("--base-topic", default=theengs.DEFAULT_BASE, help="the gateways' MQTT base topic")
    p.add_argument("--reference", choices=theengs.REFERENCES, default="none",
                   help="the RSSI as heard, referred to the tag's advertised RSSI at 1 m (txpower), or the "
                        "gateway's distance: as ingest's --theengs-reference")
    args = p.parse_args(argv)
    truth = parse_truth(p.prog, args.truth)
    try:
        site = load_site(args.site)
        res = convert_theengs_capture(args.capture, site, args.out, truth_xyz=truth, base=args.base_topic,
                                      device=args.device, reference=args.reference)
    except (SiteError, OSError) as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    return report(p.prog, args.out, res, args.truth, "advertisement")


if __name__ == "__main__":
    raise SystemExit(main())
