"""`blepos replay` and `blepos tail`: put a recording on the bus; print what is on it."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from . import codec
from .bus import Publisher, sample_items, zenoh_config
from .keys import Keys
from .recording import Recording, read_recording
from .schemas import (
    CalibBatch,
    ClassifierModelInfo,
    ErrorReport,
    LosObservations,
    Observations,
    PoseEstimate,
    ScanReport,
)
from .settings import DEFAULT_ROUTER_ENDPOINT
from .signals import on_signals


def replay(
    session: zenoh.Session,
    keys: Keys,
    rec: Recording,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    on_publish: Callable[[ScanReport, float], None] | None = None,
    t_offset_s: float = 0.0,
) -> int:
    """Publish the recording's scans paced by their t_s / speed (speed <= 0: as fast as possible).

    t_offset_s is added to every scan's t_s (``--restamp`` uses it to make a
    recording look live). on_publish(scan, wall_time) is called after each put.
    Returns the number of scans published.
    """
    pub = Publisher(session)
    scans = rec.scans
    if not scans:
        return 0
    t0 = scans[0].t_s
    start = time.perf_counter()
    n = 0
    try:
        for scan in scans:
            if stop is not None and stop.is_set():
                break
            if speed > 0:
                delay = (scan.t_s - t0) / speed - (time.perf_counter() - start)
                if delay > 0:
                    time.sleep(delay)
            if t_offset_s:
                scan = scan.model_copy(update={"t_s": scan.t_s + t_offset_s})
            pub.put(keys.scan(scan.source_id), scan)
            n += 1
            if on_publish is not None:
                on_publish(scan, time.time())
    finally:
        pub.close()
    return n


def _client(connect: list[str]) -> zenoh.Session:
    return zenoh.open(zenoh_config("client", connect))


def replay_main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="blepos replay",
                                description="Publish a recording's scans on {prefix}/{site}/scan/{source}, "
                                            "paced by their timestamps (real time, or --speed X faster).")
    p.add_argument("recording", type=Path)
    p.add_argument("--speed", type=float, default=1.0, help="time factor; 0 = as fast as possible")
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument("--restamp", action="store_true",
                   help="shift timestamps so the first scan is 'now' (live-looking t_s); each loop again")
    p.add_argument("--site-id", help="site id for the keys (default: the recording's)")
    p.add_argument("--prefix", default="blepos")
    p.add_argument("--connect", action="append", default=None, help=f"router endpoint (default {DEFAULT_ROUTER_ENDPOINT})")
    args = p.parse_args(argv)
    try:
        rec = read_recording(args.recording)
    except (OSError, ValueError) as exc:
        print(f"blepos replay: {exc}", file=sys.stderr)
        return 2
    site_id = args.site_id or rec.header.site_id
    if not site_id:
        print("blepos replay: the recording names no site; give --site-id", file=sys.stderr)
        return 2
    keys = Keys(site_id, args.prefix)
    stop = threading.Event()
    on_signals(stop.set)
    total = 0
    with _client(args.connect or [DEFAULT_ROUTER_ENDPOINT]) as session:
        while not stop.is_set():
            offset = (time.time() - rec.scans[0].t_s) if args.restamp and rec.scans else 0.0
            n = replay(session, keys, rec, speed=args.speed, stop=stop, t_offset_s=offset)
            total += n
            print(f"replayed {n} scans of {args.recording} on {keys.scan_all()}", file=sys.stderr)
            if not args.loop:
                break
    print(f"published {total} scans", file=sys.stderr)
    return 0


TAIL_KINDS = {
    "scan": ScanReport, "obs": Observations, "los": LosObservations, "pose": PoseEstimate,
    "errors": ErrorReport, "model": ClassifierModelInfo, "calib": CalibBatch,
}


def tail_main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="blepos tail",
                                description="Print live messages of one kind as JSON lines (decoded and validated).")
    p.add_argument("kind", choices=sorted(TAIL_KINDS) + ["alive"])
    p.add_argument("--site-id", default="*", help="site id (default: every site)")
    p.add_argument("--prefix", default="blepos")
    p.add_argument("--connect", action="append", default=None, help=f"router endpoint (default {DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--count", type=int, default=0, help="exit after N messages (0: run until Ctrl-C)")
    p.add_argument("--brief", action="store_true", help="shorten LOS curves and surfaces")
    args = p.parse_args(argv)
    stop = threading.Event()
    on_signals(stop.set)
    lock = threading.Lock()
    seen = [0]

    def emit(obj: dict) -> None:
        with lock:
            print(json.dumps(obj), flush=True)
            seen[0] += 1
            if args.count and seen[0] >= args.count:
                stop.set()

    base = f"{args.prefix}/{args.site_id}"
    with _client(args.connect or [DEFAULT_ROUTER_ENDPOINT]) as session:
        if args.kind == "alive":
            def on_alive(s: zenoh.Sample) -> None:
                emit({"key": str(s.key_expr), "alive": s.kind == zenoh.SampleKind.PUT})

            sub = session.liveliness().declare_subscriber(f"{base}/alive/**", on_alive, history=True)
        else:
            tp = TAIL_KINDS[args.kind]

            def on_sample(s: zenoh.Sample) -> None:
                key, enc = str(s.key_expr), str(s.encoding)
                try:
                    items = sample_items(key, s.payload.to_bytes())  # a bundle: each of its messages
                except codec.DecodeError as exc:
                    emit({"key": key, "error": exc.reason_code, "detail": f"bundle: {exc.detail}"})
                    return
                for k, payload in items:
                    try:
                        msg = codec.decode(tp, payload, enc if k == key else codec.ENCODING_MSGPACK)
                        d = msg.model_dump(mode="json")
                        if args.brief:
                            if "los_curves" in d:
                                d["los_curves"] = f"<{len(msg.anchor_ids)} curves of {msg.distance_grid.n}>"
                            if "surface" in d:
                                d["surface"] = f"<{len(d['surface'])} rows>"
                        emit({"key": k, "msg": d})
                    except codec.DecodeError as exc:
                        emit({"key": k, "error": exc.reason_code, "detail": exc.detail})

            sub = session.declare_subscriber(f"{base}/{args.kind}/**", on_sample)
        while not stop.wait(0.2):
            pass
        sub.undeclare()
    return 0
