"""`blepos bench fuzz`: random and mutated input against the real ingest process.

A real router and `blepos ingest` (receiver-mode site, beacons b00..b09)
receive, for ``--seconds``, a stream in which valid scans are interleaved
with inputs from a set of mutators: random bytes, byte flips and truncations
of valid scans, wrong types, NaN/inf/huge numbers, ids with key characters or
non-ASCII, unknown beacons, other sites, timestamps far ahead, duplicates,
oversized batches and deeply nested JSON. At the end the fuzzer asks ingest
for its counters and checks, from what it sent:

- ingest is alive and received every sample (nothing overflowed);
- readings received == accepted + rejected, scans likewise;
- every valid reading of the valid scans reached obs (sum of obs counts is at
  least their number: mutated scans may keep valid readings too, so the check
  is exact on the scans the fuzzer kept valid and >= on the total).

Prints the inputs tried per mutator, the rejections by reason, and a verdict.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import msgpack


def _scan(source: str, seq: int, t_s: float, readings, **extra) -> dict:
    return {"schema_version": 1, "source_id": source, "kind": "receiver", "t_s": t_s, "seq": seq,
            "readings": [{"id": i, "rssi_dbm": r} for i, r in readings], **extra}


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


WEIRD_IDS = ["a/b", "*", "**", "$*", "a?b", "#", "@x", "", " ", "tag\u00e4", "\u2603", "x" * 200, "\x00", "a b"]
WEIRD_NUMBERS = [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 2**64 - 1, -(2**63), 50.0, -300.0, True, None]


class Fuzzer:
    """Makes the next sample: (mutator name, key, payload, number of valid readings it must yield or None)."""

    def __init__(self, keys, anchors: list[str], seed: int):
        self.keys, self.anchors, self.r = keys, anchors, random.Random(seed)
        self.seq: Counter = Counter()
        self.t0 = time.time() - 60.0

    def valid(self, source: str | None = None):
        r = self.r
        source = source or f"p{r.randrange(20)}"
        self.seq[source] += 1
        readings = [(r.choice(self.anchors), float(r.randint(-100, -40))) for _ in range(r.randint(1, 8))]
        t_s = self.t0 + self.seq[source] * 0.1
        return _scan(source, self.seq[source], t_s, readings), len(readings)

    def next(self):
        r = self.r
        if r.random() < 0.4:
            msg, n = self.valid()
            return "valid", self.keys.scan(msg["source_id"]), _pack(msg), n
        kind = r.choice(["random_bytes", "byte_flips", "truncated", "wrong_type", "bad_number", "weird_id",
                         "weird_source", "unknown_beacon", "other_site", "future", "duplicate", "oversized",
                         "nested_json", "json_garbage", "extra_field", "negative_seq"])
        msg, _ = self.valid()
        key = self.keys.scan(msg["source_id"])
        if kind == "random_bytes":
            return kind, key, os.urandom(r.randint(0, 400)), None
        if kind in ("byte_flips", "truncated"):
            b = bytearray(_pack(msg))
            if kind == "byte_flips":
                for _ in range(r.randint(1, 6)):
                    b[r.randrange(len(b))] = r.randrange(256)
            else:
                b = b[: r.randrange(len(b))]
            return kind, key, bytes(b), None
        if kind == "wrong_type":
            field = r.choice(["t_s", "seq", "kind", "readings", "source_id", "site_id"])
            msg[field] = r.choice(["x", [1, 2], {"a": 1}, -1, 3.5, None, b"\x00"])
        elif kind == "bad_number":
            for rd in msg["readings"]:
                if r.random() < 0.5:
                    rd["rssi_dbm"] = r.choice(WEIRD_NUMBERS)
            if r.random() < 0.3:
                msg["t_s"] = r.choice(WEIRD_NUMBERS)
        elif kind == "weird_id":
            msg["readings"][0]["id"] = r.choice(WEIRD_IDS)
        elif kind == "weird_source":
            msg["source_id"] = r.choice(WEIRD_IDS)
        elif kind == "unknown_beacon":
            msg["readings"].append({"id": f"zz{r.randrange(100)}", "rssi_dbm": -70.0})
        elif kind == "other_site":
            msg["site_id"] = "another-site"
        elif kind == "future":
            msg["t_s"] = time.time() + r.choice([1e3, 1e6, 1e9])
        elif kind == "duplicate":
            return kind, key, _pack({**msg, "seq": 1, "t_s": self.t0 + 0.1}), None
        elif kind == "oversized":
            msg["readings"] = [{"id": self.anchors[0], "rssi_dbm": -70.0}] * r.choice([4097, 20_000, 100_000])
        elif kind == "nested_json":
            depth = r.choice([100, 10_000])
            return kind, key, ("[" * depth + "]" * depth).encode(), None
        elif kind == "json_garbage":
            return kind, key, r.choice([b"{", b'{"a":', b"null", b"[]", b'"x"', b"{}", b'{"readings": [1]}']), None
        elif kind == "extra_field":
            msg["surprise"] = 1
        elif kind == "negative_seq":
            msg["seq"] = -r.randint(1, 10)
        return kind, key, _pack(msg), None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="blepos bench fuzz", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="how long to fuzz, s")
    p.add_argument("--rate", type=float, default=500.0, help="samples/s offered")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write the result to this file")
    args = p.parse_args(argv)

    import zenoh

    from blepos.wire import codec
    from blepos.runtime.bundles import sample_items
    from blepos.runtime.session import zenoh_config
    from blepos.tools.demo import Processes, free_port, wait_alive
    from blepos.wire.keys import Keys
    from blepos.wire.schemas import Observations, ServiceStats
    from blepos.wire.site import save_site

    from blepos.tools.bench.pipeline import bench_site

    site = bench_site()
    keys = Keys(site.site_id)
    log_dir = Path(tempfile.mkdtemp(prefix="blepos-bench-fuzz-"))
    save_site(site, log_dir / "site.json")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Processes(log_dir)
    procs.start("router", ["router", "--listen", endpoint, "--log-format", "json"])
    procs.start("ingest", ["ingest", "--site", str(log_dir / "site.json"), "--connect", endpoint,
                           "--log-format", "json", "--stats-interval-s", "0"])
    fz = Fuzzer(keys, [a.id for a in site.anchors], args.seed)
    tried: Counter = Counter()
    valid_readings = 0
    obs_readings = [0]
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731

    def stats(session) -> dict:
        for reply in session.get(keys.stats("ingest", "*"), timeout=5.0):
            if reply.ok is not None:
                return codec.decode(ServiceStats, reply.ok.payload.to_bytes()).counters
        raise RuntimeError("ingest did not answer its stats query")

    def on_obs(s):
        for _, p in sample_items(str(s.key_expr), s.payload.to_bytes()):  # a bundle carries several
            obs_readings[0] += sum(codec.decode(Observations, p).counts)

    result: dict = {}
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as session:
            sub = session.declare_subscriber(keys.obs_all(), on_obs)
            wait_alive(session, keys, ["ingest"], procs)
            say(f"[fuzz] {args.seconds:g} s at {args.rate:g} samples/s against ingest; logs in {log_dir}")
            t_end = time.perf_counter() + args.seconds
            n = 0
            start = time.perf_counter()
            while time.perf_counter() < t_end:
                name, key, payload, n_valid = fz.next()
                session.put(key, payload)
                tried[name] += 1
                valid_readings += n_valid or 0
                n += 1
                delay = start + n / args.rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                if n % 2000 == 0:
                    procs.check()
            deadline = time.monotonic() + 60
            while stats(session)["scans_received"] < n and time.monotonic() < deadline:
                time.sleep(0.2)
            deadline = time.monotonic() + 30
            while stats(session)["pending"] and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(1.0)
            c = stats(session)
            sub.undeclare()
            procs.check()
    finally:
        codes = procs.stop()
    checks = {
        "ingest alive to the end and stopped cleanly": codes.get("ingest") == 0,
        "every sample received (no overflow)": c["scans_received"] == n and c["queue_overflow"] == 0,
        "readings received == accepted + rejected": c["readings_received"] == c["readings_accepted"] + c["readings_rejected"],
        "scans received == accepted + rejected": c["scans_received"] == c["scans_accepted"] + c["scans_rejected"],
        "obs carry exactly the accepted readings": obs_readings[0] == c["readings_accepted"],
        "every valid scan's readings reached obs": obs_readings[0] >= valid_readings,
        "no internal errors": c.get("readings_dropped_internal", 0) == 0 and "internal" not in c["rejected_by_reason"],
    }
    lines = [f"blepos bench fuzz: {n:,} samples in {args.seconds:g} s (seed {args.seed})", "",
             "| input | samples |", "|---|---:|"]
    lines += [f"| {k} | {v:,} |" for k, v in sorted(tried.items())]
    lines += ["", "| rejected by reason | count |", "|---|---:|"]
    lines += [f"| {k} | {v:,} |" for k, v in sorted(c["rejected_by_reason"].items())]
    lines += ["", f"readings: {c['readings_received']:,} received = {c['readings_accepted']:,} accepted + "
              f"{c['readings_rejected']:,} rejected; {obs_readings[0]:,} in obs; {valid_readings:,} from the valid scans",
              ""]
    lines += [f"- [{'x' if ok else ' '}] {k}" for k, ok in checks.items()]
    passed = all(checks.values())
    lines += ["", "PASSED" if passed else "FAILED"]
    print("\n".join(lines))
    result = {"samples": n, "tried": dict(tried), "counters": c, "obs_readings": obs_readings[0],
              "valid_readings": valid_readings, "checks": checks, "exit_codes": codes}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    return 0 if passed else 1
