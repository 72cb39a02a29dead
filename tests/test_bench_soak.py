"""`blepos bench soak` end to end at a rate any machine holds, and its memory verdict.

The real router and services (the same commands as docker-compose), a real
publisher process; the rate is low (200 scans/s over 20 phones) so that the
run must pass: a loss, an overflow or an unclassified pose fails it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import pytest

from blepos.tools.bench.soak import growth_pct, rebase_memory, verdict


def test_memory_is_judged_from_the_end_of_the_settling():
    res = SimpleNamespace(why_not="", rss_mb={
        "localizer": {"start": 100.0, "end": 118.0, "max": 118.0, "series": [100.0, 112.0, 115.0, 118.0]},
        "router": {"start": 50.0, "end": 50.5, "max": 50.5, "series": [50.0, 50.2, 50.4, 50.5]}})
    passed, why = verdict(res, 10.0)
    assert not passed and "localizer memory grew 18.0 %" in why[0]
    rebase_memory(res, settle_s=1.0)  # the baseline is the sample 1 s in: 112 MB
    assert res.rss_mb["localizer"]["at_go"] == 100.0 and res.rss_mb["localizer"]["start"] == 112.0
    assert growth_pct(112.0, 118.0) < 10.0 and verdict(res, 10.0) == (True, [])


def test_a_short_soak_passes_and_reports_every_figure(tmp_path):
    out = tmp_path / "soak.json"
    p = subprocess.run([sys.executable, "-m", "blepos.tools.cli", "bench", "soak", "--seconds", "4", "--settle-s", "2",
                        "--rate", "200", "--targets", "20", "--warm-rate", "100", "--speed-scans", "400",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    for row in ("| scans published", "| poses matched | 1,200 |", "| scans without pose | 0 |",
                "| queue overflows | 0 |", "| latency p50 / p99 / max |", "RSS after settling",
                "handlers in one process before the run", "the phones publishing every 10 ms", "PASSED"):
        assert row in p.stdout, (row, p.stdout)
    r = json.loads(out.read_text())
    assert r["passed"] and r["result"]["scans"] == 1200 and r["result"]["poses"] == 1200
    assert set(r["result"]["rss_mb"]) == {"router", "ingest", "classifier", "localizer"}
    assert all(len(m["series"]) >= 5 for m in r["result"]["rss_mb"].values())
    assert set(r["result"]["handler_us_per_scan"]["after"]) == {"ingest", "classifier", "localizer"}


def test_the_benchmark_phones_write_what_the_codec_writes():
    from blepos.wire import codec
    from blepos.tools.bench.pipeline import scan_payload
    from blepos.wire.schemas import ScanReading, ScanReport

    ids, rssi = ["b00", "b03", "b07"], [-61.0, -77.0, -90.0]
    msg = ScanReport(source_id="phone0042", kind="receiver", t_s=1797499083.347, seq=12, site_id="bench",
                     readings=tuple(ScanReading(id=a, rssi_dbm=r) for a, r in zip(ids, rssi)))
    assert scan_payload("phone0042", 1797499083.347, 12, "bench", ids, rssi) == codec.encode(msg)
    assert codec.decode(ScanReport, scan_payload("phone0042", 1797499083.347, 12, "bench", ids, rssi)) == msg


@pytest.mark.parametrize("seq", [0, 127, 128, 65536, 2**40])
def test_the_phones_spliced_scans_are_scan_payload_byte_for_byte(seq):
    # the phones pack each scan's readings before the run and splice in the time and the seq
    from blepos.tools.bench.pipeline import ScanBytes, scan_payload

    ids, rssi = ["b00", "b03", "b07"], [-61.0, -77.0, -90.0]
    sb = ScanBytes("phone0042", "bench")
    for t_s in (1797499083.347, 0.0, 1e-9):
        assert sb.payload(t_s, seq, sb.tail(ids, rssi)) == scan_payload("phone0042", t_s, seq, "bench", ids, rssi)
    assert sb.payload(1.0, seq, sb.tail([], [])) == scan_payload("phone0042", 1.0, seq, "bench", [], [])


def test_bench_handlers_compares_two_checkouts_interleaved():
    # the repository against itself: both columns come from real measurements of the three handlers
    # (fresh subprocesses, each importing the tree it measures), and the ratio column is their quotient
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-m", "blepos.tools.cli", "bench", "handlers", "--scans", "300",
                           "--rounds", "1", "--repeat", "1", "--batch", "20", "--against", str(root)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in done.stdout.splitlines() if line.startswith("| ") and not line.startswith("| batch")}
    assert set(rows) == {"ingest", "classifier", "localizer", "total"}, done.stdout
    for name, (this, other, ratio) in rows.items():
        a, b = float(this.split("/")[0]), float(other.split("/")[0])
        assert a > 0 and b > 0 and abs(float(ratio.split(",")[0]) - a / b) < 0.01, (name, this, other, ratio)
    # a folder that is no checkout is refused with a reason
    bad = subprocess.run([sys.executable, "-m", "blepos.tools.cli", "bench", "handlers", "--against", str(root / "docs")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "not a blepos checkout" in bad.stderr
