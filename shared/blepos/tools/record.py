"""`blepos record` and `blepos mark`: the live bus into a recording; the truth a person marks while walking.

`blepos record --site SITE --out REC` writes every scan (``scan/**``), every
truth position (``truth/**``) and every calibration batch (``calib/**``) of
the site that crosses the bus into a recording, as it arrives, until Ctrl-C
or ``--duration-s``. A message that does not decode is counted by reason and
not written. The result is what `blepos train`, `blepos eval` and `blepos
replay` read (docs/calibrate.md).

`blepos mark X,Y --target T --site SITE` publishes one truth position of T,
stamped with this machine's clock (``truth/{T}``, source "mark"): where the
person carrying T stands now. With ``--waypoints FILE`` it walks through a
list instead, one position per Enter. Between two marks the recording's
truth is interpolated in time, so mark where the path turns, walk straight
and steadily between marks, and mark twice (on arrival and on leaving) where
you stand still.
"""

from __future__ import annotations

import argparse
import csv
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from blepos.wire import codec
from blepos.runtime.bundles import sample_items
from blepos.wire.keys import Keys
from blepos.wire.recording import RecordingWriter
from blepos.tools.replay import _add_connect_args, _stop_on_signals, connect_tool, wait_for_subscriber
from blepos.wire.schemas import CalibBatch, ScanReport, TruthPosition
from blepos.runtime.settings import DEFAULT_ROUTER_ENDPOINT
from blepos.wire.site import SiteError, load_site
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = ["Recorder", "mark_main", "read_waypoints", "record_main"]

PROGRESS_S = 5.0  # seconds between progress lines while recording


class Recorder:
    """Zenoh samples of scan/**, truth/**, calib/** -> recording lines, thread-safe; counts by kind and by
    rejection reason (with an example each)."""

    KINDS = {"scan": ScanReport, "truth": TruthPosition, "calib": CalibBatch}

    def __init__(self, writer: RecordingWriter, keys: Keys):
        self.writer = writer
        self.keys = keys
        self.lock = threading.Lock()
        self.counts: Counter = Counter()
        self.readings = 0
        self.sources: set[str] = set()
        self.targets: set[str] = set()
        self.rejected: Counter = Counter()
        self.examples: dict[str, str] = {}
        self.closed = False

    def callback(self, kind: str):
        tp = self.KINDS[kind]

        def on_sample(sample: zenoh.Sample) -> None:
            key, enc = str(sample.key_expr), str(sample.encoding)
            try:
                items = sample_items(key, sample.payload.to_bytes())
            except codec.DecodeError as exc:
                self._reject(exc.reason_code, key, f"bundle: {exc.detail}")
                return
            for k, payload in items:
                try:
                    msg = codec.decode(tp, payload, enc if k == key else codec.ENCODING_MSGPACK)
                except codec.DecodeError as exc:
                    self._reject(exc.reason_code, k, exc.detail)
                    continue
                self._write(kind, msg)

        return on_sample

    def _reject(self, reason: str, key: str, detail: str) -> None:
        with self.lock:
            self.rejected[reason] += 1
            self.examples.setdefault(reason, f"{key}: {detail}"[:300])

    def _write(self, kind: str, msg) -> None:
        with self.lock:
            if self.closed:
                return
            if kind == "scan":
                self.writer.write_scan(msg)
                self.readings += len(msg.readings)
                self.sources.add(msg.source_id)
            elif kind == "truth":
                self.writer.write_truth(msg.target_id, msg.t_s, msg.x_m, msg.y_m, msg.z_m)
                self.targets.add(msg.target_id)
            else:
                self.writer.write_calib(msg)
            self.counts[kind] += 1

    def close(self) -> None:
        with self.lock:
            self.closed = True
            self.writer.close()

    def summary(self) -> str:
        with self.lock:
            text = (f"{self.counts['scan']} scans ({self.readings} readings) from {len(self.sources)} source(s), "
                    f"{self.counts['truth']} truth positions of {len(self.targets)} target(s)"
                    + (f" ({', '.join(sorted(self.targets)[:5])})" if self.targets else "")
                    + f", {self.counts['calib']} calibration batches")
            if self.rejected:
                text += "; rejected " + ", ".join(f"{r} {n}" for r, n in self.rejected.most_common())
            return text


def _keys_and_session(prog: str, args, stop: threading.Event) -> tuple[Keys | None, zenoh.Session | None, int]:
    """The site's keys (--site or --site-id) and the session, or (..., None, exit status)."""
    site_id = args.site_id
    if args.site is not None:
        try:
            site_id = load_site(args.site).site_id
        except SiteError as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return None, None, 2
    if not site_id:
        print(f"{prog}: give --site FILE (or --site-id ID)", file=sys.stderr)
        return None, None, 2
    keys = Keys(site_id, args.prefix)
    session, code = connect_tool(prog, args, stop)
    return keys, session, code


def record_main(argv=None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos record",
        description="Write the live bus of one site (scans, truth positions, calibration batches) into a "
                    "recording for `blepos train`, `blepos eval` and `blepos replay`, until Ctrl-C or "
                    "--duration-s. Undecodable messages are counted by reason, not written. See docs/calibrate.md.",
        epilog="Exit status: 0 when stopped (Ctrl-C, SIGTERM or --duration-s); 1 when no router answers within "
               "--connect-timeout-s; 2 on bad arguments.")
    p.add_argument("--out", type=Path, required=True, help="recording to write (.jsonl or .jsonl.gz); required")
    p.add_argument("--site", type=Path, help="site file: whose messages to record (or --site-id)")
    p.add_argument("--site-id", help="site id, instead of --site")
    p.add_argument("--prefix", default="blepos", help="key prefix (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=0.0,
                   help="stop after this many seconds (default %(default)s: until Ctrl-C)")
    _add_connect_args(p)
    args = p.parse_args(argv)
    stop = threading.Event()
    _stop_on_signals(stop)
    keys, session, code = _keys_and_session("blepos record", args, stop)
    if session is None:
        return code
    site_id = keys.site
    try:
        writer = RecordingWriter(args.out, site_id=site_id, description="recorded live by `blepos record`",
                                 meta={"recorded_from": args.connect or [DEFAULT_ROUTER_ENDPOINT]})
    except OSError as exc:
        session.close()
        print(f"blepos record: cannot write {args.out}: {exc}", file=sys.stderr)
        return 2
    rec = Recorder(writer, keys)
    with session:
        subs = [session.declare_subscriber(keys.all(kind), rec.callback(kind)) for kind in Recorder.KINDS]
        print(f"blepos record: recording {keys.base}/scan|truth|calib/** into {args.out}; Ctrl-C to stop",
              file=sys.stderr, flush=True)
        start = next_progress = time.monotonic()
        while not stop.wait(0.2):
            now = time.monotonic()
            if args.duration_s and now - start >= args.duration_s:
                break
            if now >= next_progress + PROGRESS_S:
                next_progress = now
                print(f"  {now - start:.0f} s: {rec.summary()}", file=sys.stderr, flush=True)
        for s in subs:
            s.undeclare()
    rec.close()
    print(f"wrote {args.out}: {rec.summary()}", file=sys.stderr)
    for reason, example in rec.examples.items():
        print(f"  {reason}: e.g. {example}", file=sys.stderr)
    return 0


def read_waypoints(path: Path) -> list[tuple[float, float, float | None, str]]:
    """Waypoints file: one ``x,y[,z][,name]`` per line (m); blank lines and ``#`` comments skipped."""
    out = []
    with open(path, newline="", encoding="utf-8") as fh:
        for n, row in enumerate(csv.reader(fh), 1):
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            try:
                x, y = float(row[0]), float(row[1])
                z = float(row[2]) if len(row) > 2 and row[2].strip() else None
            except (ValueError, IndexError) as exc:
                raise ValueError(f"{path}:{n}: expected x,y[,z][,name] in m, got {','.join(row)!r}") from exc
            out.append((x, y, z, row[3].strip() if len(row) > 3 else f"P{len(out) + 1}"))
    if not out:
        raise ValueError(f"{path}: no waypoints")
    return out


def _point(text: str) -> tuple[float, float, float | None]:
    try:
        v = [float(c) for c in text.split(",")]
    except ValueError:
        v = []
    if len(v) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{text!r}: give X,Y or X,Y,Z in m")
    return v[0], v[1], (v[2] if len(v) == 3 else None)


HOLD_MARK_EVERY_S = 1.0
"""How often ``blepos mark --hold-s`` marks the point it holds: the truth stays put between the marks."""


def _hold(pub, first: TruthPosition, hold_s: float, stop: threading.Event) -> None:
    """Mark ``first``'s point again every HOLD_MARK_EVERY_S until hold_s after it (or a stop), the last
    mark at its end, with a countdown on a terminal."""
    end = first.t_s + hold_s
    tty = sys.stderr.isatty()
    while not stop.is_set():
        left = end - time.time()
        if left <= 0:
            break
        if tty:
            print(f"\r  holding: {left:5.0f} s left ", end="", file=sys.stderr, flush=True)
        stop.wait(min(HOLD_MARK_EVERY_S, left))
        t = min(time.time(), end)
        pub.put(codec.encode(first.model_copy(update={"t_s": t})))
    if tty:
        print("", file=sys.stderr)


def mark_main(argv=None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos mark",
        description="Publish where a target is now (truth/{target}, this machine's clock): one point, or "
                    "each waypoint of --waypoints at an Enter. `blepos record` keeps them as the recording's "
                    "truth; the map draws them. See docs/calibrate.md.",
        epilog="Exit status: 0 when done or stopped; 1 when no router answers within --connect-timeout-s; "
               "2 on bad arguments.")
    p.add_argument("point", nargs="?", type=_point, help="X,Y[,Z] in m (or --waypoints)")
    p.add_argument("--target", required=True, help="the target's id (the phone, tag or watch carried); required")
    p.add_argument("--waypoints", type=Path, help="file of x,y[,z][,name] lines, marked one per Enter")
    p.add_argument("--hold-s", type=float, default=0.0,
                   help="a static survey: stay at each point this long, s; the point is marked again every "
                        f"{HOLD_MARK_EVERY_S:g} s until then (0: one mark)")
    p.add_argument("--site", type=Path, help="site file (or --site-id)")
    p.add_argument("--site-id", help="site id, instead of --site")
    p.add_argument("--prefix", default="blepos", help="key prefix (default %(default)s)")
    _add_connect_args(p)
    args = p.parse_args(argv)
    if (args.point is None) == (args.waypoints is None):
        p.error("give one point X,Y or --waypoints FILE")
    if not (args.hold_s >= 0.0):
        p.error(f"--hold-s must be >= 0, got {args.hold_s}")
    try:
        points = ([(*args.point, "here")] if args.point is not None else read_waypoints(args.waypoints))
    except (OSError, ValueError) as exc:
        print(f"blepos mark: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    _stop_on_signals(stop)
    keys, session, code = _keys_and_session("blepos mark", args, stop)
    if session is None:
        return code
    with session:
        if not wait_for_subscriber(session, keys.truth(args.target), stop):
            print(f"blepos mark: nobody subscribes {keys.truth(args.target)} (is `blepos record` or the map "
                  "running?); marking anyway", file=sys.stderr)
        pub = session.declare_publisher(keys.truth(args.target), encoding=codec.ENCODING_MSGPACK)
        try:
            for k, (x, y, z, name) in enumerate(points):
                if args.waypoints is not None:
                    print(f"[{k + 1}/{len(points)}] go to {name} ({x:g}, {y:g}) and press Enter", file=sys.stderr,
                          flush=True)
                    if not sys.stdin.readline() or stop.is_set():
                        break
                msg = TruthPosition(target_id=args.target, t_s=time.time(), x_m=x, y_m=y, z_m=z, source="mark")
                pub.put(codec.encode(msg))
                print(f"marked {args.target} at ({x:g}, {y:g}) t_s {msg.t_s:.3f}", file=sys.stderr, flush=True)
                if args.hold_s > 0:
                    _hold(pub, msg, args.hold_s, stop)
                    if stop.is_set():
                        break
                    print(f"held {args.hold_s:g} s at {name}" + (": move on" if k + 1 < len(points) else ""),
                          file=sys.stderr, flush=True)
        finally:
            time.sleep(0.2)  # let the last put leave before the session closes
            pub.undeclare()
    return 0

