"""`blepos replay` and `blepos tail`: put a recording on the bus; print what is on it."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from blepos.wire import codec
from blepos.runtime.bundles import sample_items
from blepos.runtime.session import Publisher, open_until, zenoh_config
from blepos.wire.keys import Keys
from blepos.wire.recording import Recording, read_recording
from blepos.wire.schemas import (
    CalibBatch,
    ClassifierModelInfo,
    ErrorReport,
    LosObservations,
    Observations,
    PoseEstimate,
    ScanReport,
    SelfCalEstimate,
    TruthPosition,
)
from blepos.runtime.settings import DEFAULT_ROUTER_ENDPOINT
from blepos.runtime.signals import on_signals
from blepos.runtime.helpfmt import DefaultsHelpFormatter


def replay(
    session: zenoh.Session,
    keys: Keys,
    rec: Recording,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    on_publish: Callable[[ScanReport, float], None] | None = None,
    t_offset_s: float = 0.0,
    truth: bool = True,
) -> int:
    """Publish the recording's scans paced by their t_s / speed (speed <= 0: as fast as possible), and
    with ``truth`` its ground truth on ``truth/{target}`` (each truth line at its time, source "replay").

    t_offset_s is added to every t_s (``--restamp`` uses it to make a recording look live).
    on_publish(scan, wall_time) is called after each scan's put. Returns the number of scans published.
    """
    pub = Publisher(session)
    scans = rec.scans
    if not scans:
        return 0
    events: list[tuple[float, int, object]] = [(s.t_s, 1, s) for s in scans]
    t0, t_end = scans[0].t_s, max(s.t_s for s in scans)
    if truth:  # the truth over the scans' span (the lines either side of it too, for interpolation)
        for target, tr in rec.truth.items():
            ts = tr.t_s.tolist()
            lo = max(0, int(np.searchsorted(tr.t_s, t0, "right")) - 1)
            hi = min(len(ts), int(np.searchsorted(tr.t_s, t_end, "left")) + 1)
            for i in range(lo, hi):
                z = float(tr.z_m[i])
                events.append((ts[i], 0, TruthPosition(target_id=target, t_s=ts[i], x_m=float(tr.x_m[i]),
                                                       y_m=float(tr.y_m[i]), z_m=None if z != z else z,
                                                       source="replay")))
        events.sort(key=lambda e: (e[0], e[1]))  # stable: scans keep their file order
    start = time.perf_counter()
    n = 0
    try:
        for t, is_scan, msg in events:
            if stop is not None and stop.is_set():
                break
            t = min(max(t, t0), t_end)  # truth just outside the scans' span: published at its edge
            if speed > 0:
                delay = (t - t0) / speed - (time.perf_counter() - start)
                if delay > 0:
                    if stop is None:
                        time.sleep(delay)
                    elif stop.wait(delay):  # a gap in the recording must not delay a stop
                        break
            if t_offset_s:
                msg = msg.model_copy(update={"t_s": msg.t_s + t_offset_s})
            if is_scan:
                pub.put(keys.scan(msg.source_id), msg)
                n += 1
                if on_publish is not None:
                    on_publish(msg, time.time())
            else:
                pub.put(keys.truth(msg.target_id), msg)
    finally:
        pub.close()
    return n


CONNECT_TIMEOUT_S = 5.0
STOP_GRACE_S = 1.5

_EXIT_STATUS = ("Exit status: 0 {done} or stopped by Ctrl-C or SIGTERM (at any time, while connecting too); "
                "1 when no router answers within --connect-timeout-s; 2 on bad arguments.")


class ConnectFailed(Exception):
    """No session: the message is for stderr, ``code`` the exit status."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def _timeout_s(text: str) -> float:
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more seconds, not {text}")
    return value


def _add_connect_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=None,
                   help=f"router endpoint, repeatable (default {DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--connect-timeout-s", type=_timeout_s, default=CONNECT_TIMEOUT_S, metavar="S",
                   help=f"give up when no router answers within S s (default {CONNECT_TIMEOUT_S:g}; 0: try once)")


def _stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop``; a tool still running STOP_GRACE_S later exits 0 at once
    (a put or a print that blocks must not keep it alive)."""
    armed: list[threading.Timer] = []

    def on_stop() -> None:
        stop.set()
        if not armed:
            armed.append(threading.Timer(STOP_GRACE_S, os._exit, (0,)))
            armed[0].daemon = True
            armed[0].start()

    on_signals(on_stop)


def _connect(prog: str, endpoints: list[str], timeout_s: float, stop: threading.Event) -> zenoh.Session | None:
    """A client session, or None when ``stop`` is set first. Raises ConnectFailed when no router
    answers within ``timeout_s`` (zenoh's ``connect/timeout_ms``: it retries until then, then fails)."""
    where = ", ".join(endpoints)
    try:
        cfg = zenoh_config("client", endpoints)
    except zenoh.ZError as exc:
        raise ConnectFailed(f"{prog}: bad --connect endpoint in {where} (the form is PROTOCOL/ADDRESS, "
                            f"e.g. {DEFAULT_ROUTER_ENDPOINT})", 2) from exc
    cfg.insert_json5("connect/timeout_ms", json.dumps(round(timeout_s * 1000)))
    try:
        # zenoh gives up by itself; the bound here only guards against it not doing so
        return open_until(cfg, stop, timeout_s + 5.0)
    except (zenoh.ZError, TimeoutError) as exc:
        if isinstance(exc, TimeoutError) or "Unable to connect" in str(exc):
            raise ConnectFailed(f"{prog}: no Zenoh router at {where} after {timeout_s:g} s; "
                                "start one with `blepos router` or pass --connect", 1) from exc
        raise ConnectFailed(f"{prog}: cannot open a Zenoh session to {where}: {exc}", 1) from exc


MATCH_WAIT_S = 2.0
"""How long a tool that publishes waits for a subscriber of its first key after connecting: a client
only sends to subscribers it knows of, and it learns them from the router just after it connects."""


def wait_for_subscriber(session: zenoh.Session, key: str, stop: threading.Event,
                        timeout_s: float = MATCH_WAIT_S) -> bool:
    """Whether a subscriber of ``key`` became known to ``session`` within ``timeout_s`` (or a stop)."""
    probe = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            status = probe.matching_status  # a MatchingStatus (zenoh-python 1.x)
            if bool(getattr(status, "matching", status)):
                return True
            if time.monotonic() >= deadline or stop.wait(0.05):
                return False
    finally:
        probe.undeclare()


def connect_tool(prog: str, args: argparse.Namespace, stop: threading.Event) -> tuple[zenoh.Session | None, int]:
    """The session of a tool's ``--connect`` / ``--connect-timeout-s``, or (None, exit status): 0 when
    stopped while connecting, else the status of :class:`ConnectFailed` (its message printed)."""
    try:
        session = _connect(prog, args.connect or [DEFAULT_ROUTER_ENDPOINT], args.connect_timeout_s, stop)
    except ConnectFailed as exc:
        print(exc, file=sys.stderr)
        return None, exc.code
    return session, 0


def replay_main(argv=None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, prog="blepos replay",
                                description="Publish a recording's scans on {prefix}/{site}/scan/{source} and its "
                                            "ground truth on {prefix}/{site}/truth/{target}, paced by their "
                                            "timestamps (real time, or --speed X faster).",
                                epilog=_EXIT_STATUS.format(done="when done"))
    p.add_argument("recording", type=Path)
    p.add_argument("--speed", type=float, default=1.0, help="time factor; 0 = as fast as possible")
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument("--restamp", action="store_true",
                   help="shift timestamps so the first scan is 'now' (live-looking t_s); each loop again")
    p.add_argument("--site-id", help="site id for the keys (default: the recording's)")
    p.add_argument("--prefix", default="blepos")
    _add_connect_args(p)
    args = p.parse_args(argv)
    stop = threading.Event()
    _stop_on_signals(stop)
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
    session, code = connect_tool("blepos replay", args, stop)
    if session is None:
        return code
    total = 0
    with session:
        if rec.scans and not wait_for_subscriber(session, keys.scan(rec.scans[0].source_id), stop):
            print(f"blepos replay: nobody subscribes {keys.scan_all()} (is ingest running?); replaying anyway",
                  file=sys.stderr)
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
    "errors": ErrorReport, "model": ClassifierModelInfo, "calib": CalibBatch, "truth": TruthPosition,
    "selfcal": SelfCalEstimate,
}


def tail_main(argv=None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, prog="blepos tail",
                                description="Print live messages of one kind as JSON lines (decoded and validated).",
                                epilog=_EXIT_STATUS.format(done="after --count messages"))
    p.add_argument("kind", choices=sorted(TAIL_KINDS) + ["alive"])
    p.add_argument("--site-id", default="*", help="site id (default: every site)")
    p.add_argument("--prefix", default="blepos")
    _add_connect_args(p)
    p.add_argument("--count", type=int, default=0, metavar="N",
                   help="exit after N messages, each message of a bundle counted (0: run until Ctrl-C)")
    p.add_argument("--brief", action="store_true", help="shorten LOS curves and surfaces")
    args = p.parse_args(argv)
    stop = threading.Event()
    _stop_on_signals(stop)
    lock = threading.Lock()
    seen = [0]

    def emit(obj: dict) -> bool:
        """Print one message; False once no more are wanted (--count reached, stdout closed)."""
        with lock:
            if stop.is_set():
                return False
            try:
                print(json.dumps(obj), flush=True)
            except (BrokenPipeError, ValueError):  # the reader went away (`blepos tail pose | head`)
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                stop.set()
                return False
            seen[0] += 1
            if args.count and seen[0] >= args.count:
                stop.set()
            return not stop.is_set()

    base = f"{args.prefix}/{args.site_id}"
    session, code = connect_tool("blepos tail", args, stop)
    if session is None:
        return code
    with session:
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
                for k, payload in items:  # each counts for --count: stop in the middle of a bundle
                    if stop.is_set():
                        return
                    try:
                        msg = codec.decode(tp, payload, enc if k == key else codec.ENCODING_MSGPACK)
                    except codec.DecodeError as exc:
                        out = {"key": k, "error": exc.reason_code, "detail": exc.detail}
                    else:
                        d = msg.model_dump(mode="json")
                        if args.brief:
                            if "los_curves" in d:
                                d["los_curves"] = f"<{len(msg.anchor_ids)} curves of {msg.distance_grid.n}>"
                            if "surface" in d:
                                d["surface"] = f"<{len(d['surface'])} rows>"
                        out = {"key": k, "msg": d}
                    if not emit(out):
                        return

            sub = session.declare_subscriber(f"{base}/{args.kind}/**", on_sample)
        while not stop.wait(0.2):
            pass
        sub.undeclare()
    return 0
