"""Bad input through the real ingest process, mixed with valid scans.

A real Zenoh router and the real `blepos ingest` process (started as
`blepos demo` starts it) with a receiver-mode site (the paper's set-up: a
phone hears beacons; the `blepos bench pipeline` site, beacons b00..b09). The test publishes one stream that interleaves valid scans with
every kind of bad input issue 7 lists, then asks ingest for its counters
(its ``stats`` queryable) and records everything on obs/** and errors/**.

Checked, from quantities the test knows by construction (which readings it
made valid), not from ingest's own output alone:
- every valid reading reaches obs: sum of obs reading counts == the number
  of valid readings published (none lost, none invented);
- ingest's books balance: readings received == accepted + rejected, scans
  received == accepted + rejected == samples published;
- each bad input is rejected with its reason on errors/ingest;
- the service is still alive afterwards and stops cleanly on SIGTERM.
"""

from __future__ import annotations

import os
import time
from collections import Counter

import msgpack
import pytest
import zenoh
from zenoh_helpers import (  # noqa: F401 - router is a fixture
    BusRecorder, client_config, router, service_output, start_cli, stop_service, wait_alive, wait_for, wait_matching)

from blepos.wire import codec
from blepos.tools.bench.pipeline import bench_site
from blepos.wire.keys import Keys
from blepos.wire.schemas import ServiceStats
from blepos.wire.site import load_site, save_site

pytestmark = pytest.mark.integration

ANCHORS = ("b00", "b01", "b02", "b03", "b04", "b05")


def _scan(source, seq, t_s, readings, **extra):
    return {"schema_version": 1, "source_id": source, "kind": "receiver", "t_s": t_s, "seq": seq,
            "readings": [{"id": i, "rssi_dbm": r} for i, r in readings], **extra}


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _stats(session, keys) -> dict:
    for reply in session.get(keys.stats("ingest", "*"), timeout=5.0):
        if reply.ok is not None:
            return codec.decode(ServiceStats, reply.ok.payload.to_bytes()).counters
    raise AssertionError("ingest did not answer its stats query")


def test_mixed_stream_of_bad_and_valid_scans(router, tmp_path):  # noqa: F811 - pytest fixture
    site_path = tmp_path / "site.json"
    save_site(bench_site(), site_path)
    keys = Keys(load_site(site_path).site_id)
    proc = start_cli(["ingest", "--site", str(site_path), "--connect", router, "--log-format", "text",
                      "--stats-interval-s", "0"], name="ingest")
    now = time.time()
    samples: list[tuple[str, bytes, str]] = []  # (key, payload, expected reason or "" for clean)
    valid_readings = 0
    seq = Counter()

    def good(source, n_readings, t_s, **extra):
        nonlocal valid_readings
        seq[source] += 1
        rd = [(ANCHORS[k % 6], -60.0 - k) for k in range(n_readings)]
        valid_readings += n_readings
        samples.append((keys.scan(source), _pack(_scan(source, seq[source], t_s, rd, **extra)), ""))

    def bad(key, payload, reason):
        samples.append((key, payload, reason))

    t = now - 30.0
    for k in range(5):
        good("t1", 4, t + k * 0.2)
    # random bytes and truncated msgpack
    bad(keys.scan("t1"), os.urandom(300), "malformed")
    whole = _pack(_scan("t1", 999, t + 1.1, [("b00", -70.0)]))
    bad(keys.scan("t1"), whole[: len(whole) // 2], "malformed")
    # wrong types, NaN, inf and out-of-range RSSI next to valid readings: those are kept
    seq["t1"] += 1
    mixed = [("b00", "strong"), ("b01", float("nan")), ("b02", float("inf")), ("b03", 50.0),
             ("b04", -300.0), ("b05", -71.0), ("b00", -72.0)]
    bad(keys.scan("t1"), _pack(_scan("t1", seq["t1"], t + 1.2, mixed)), "schema+out_of_range")
    valid_readings += 2
    # ids that are not key chunks: in a reading (salvaged scan) and as the source
    seq["t2"] += 1
    weird = [("a/1", -70.0), ("a*", -70.0), ("$a", -70.0), ("ä1", -70.0), ("b01", -65.0)]
    bad(keys.scan("t2"), _pack(_scan("t2", seq["t2"], t + 1.3, weird)), "schema")
    valid_readings += 1
    bad(keys.scan("t2"), _pack(_scan("t*2", 1, t + 1.3, [("b00", -70.0)])), "schema")
    bad(f"{keys.base}/scan/t\u00e4g", _pack(_scan("t\u00e4g", 1, t + 1.3, [("b00", -70.0)])), "schema")
    # unknown anchors (the rest of the scan kept), another site's scan
    seq["t2"] += 1
    bad(keys.scan("t2"), _pack(_scan("t2", seq["t2"], t + 1.4, [("zz", -70.0), ("b02", -66.0)])), "unknown_anchor")
    valid_readings += 1
    bad(keys.scan("t2"), _pack(_scan("t2", 77, t + 1.4, [("b00", -70.0)], site_id="some-other-site")), "wrong_site")
    # a timestamp far in the future; far in the past and running backwards are valid data (replays,
    # buffered gateways): processed (re-ordered, or sent as a late observation)
    bad(keys.scan("t3"), _pack(_scan("t3", 1, now + 1e6, [("b00", -70.0)])), "out_of_range")
    good("t3", 3, 1000.0)
    good("t1", 2, t + 0.1)
    # a duplicate (same source, seq and t_s), a batch of 10^5 readings
    dup = _pack(_scan("t1", 1, t, [(ANCHORS[k % 6], -60.0 - k) for k in range(4)]))
    bad(keys.scan("t1"), dup, "duplicate")
    big = _scan("t1", 5000, t + 2.0, [(ANCHORS[k % 6], -70.0) for k in range(100_000)])
    bad(keys.scan("t1"), _pack(big), "too_large")
    # JSON with wrong types, an empty payload
    bad(keys.scan("t1"), b'{"source_id": 5, "readings": "none"}', "schema")
    bad(keys.scan("t1"), b"", "malformed")
    for k in range(5):
        good("t2", 5, t + 3.0 + k * 0.2)

    try:
        with zenoh.open(client_config(router)) as session:
            bus = BusRecorder(session, keys)
            wait_alive(session, keys, "ingest", proc=proc)
            # its token can reach us before its subscription does; a client drops puts that match no
            # subscriber it knows of, so wait until one matches a scan key
            probe = session.declare_publisher(keys.scan("t1"))
            wait_matching(probe)
            probe.undeclare()
            # a put drops by default when the outgoing queue is full, and the burst holds payloads of
            # megabytes (10^5 readings): block instead, or the test loses samples on a busy machine
            # (7 of 25 in one CI dry run), not ingest
            for key, payload, _ in samples:
                session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            n_scans = len(samples)
            assert wait_for(lambda: _stats(session, keys)["scans_received"] >= n_scans, 60), \
                (_stats(session, keys), n_scans, service_output(proc))
            # idle flush (0.5 s of wall time) empties ingest's windows
            assert wait_for(lambda: _stats(session, keys)["pending"] == 0, 30), service_output(proc)
            assert wait_for(lambda: sum(r.count for o in bus.obs() for r in o.readings) >= valid_readings, 30), \
                str((sum(r.count for o in bus.obs() for r in o.readings), valid_readings, _stats(session, keys), [e.detail for e in bus.errors()][:6]))
            c = _stats(session, keys)
            time.sleep(0.5)  # anything beyond what was expected would have arrived by now
            obs, errors = bus.obs(), bus.errors()
            bus.close()
            assert proc.poll() is None, service_output(proc)
            assert wait_alive(session, keys, "ingest", timeout=5, proc=proc)
    finally:
        rc = stop_service(proc)
    assert rc == 0, service_output(proc)

    # every valid reading reached obs, nothing else did
    assert sum(r.count for o in obs for r in o.readings) == valid_readings
    assert c["readings_accepted"] == valid_readings
    assert c["readings_received"] == c["readings_accepted"] + c["readings_rejected"]
    assert c["scans_received"] == c["scans_accepted"] + c["scans_rejected"] == len(samples)
    assert c["queue_overflow"] == 0 and c["readings_dropped_internal"] == 0
    # the runtime's own numbers: every scan came in some handle() call, and the worker's busy share
    assert 1 <= c["batches"] <= c["received"] and 0.0 <= c["busy_share"] <= 1.0
    # (the scan that ran backwards is in the count above: re-ordered into place, or sent late)
    # each bad input has its reason on errors/ingest, and the reports add up to the counters
    reasons = Counter(e.reason_code for e in errors)
    expected = Counter()
    for _, _, r in samples:
        for part in filter(None, r.split("+")):
            expected[part] += 1
    for reason, n in expected.items():
        assert reasons[reason] >= n, (reason, reasons, expected)
    assert set(reasons) <= set(expected), reasons
    # the reports carry the running total the counters have
    assert max(e.count_rejected_total for e in errors) == sum(c["rejected_by_reason"].values())
