"""Ingest as a real process behind a real Zenoh router: valid readings reach obs, bad input reaches errors."""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter

import msgpack
import pytest
import zenoh
from zenoh_helpers import (  # noqa: F401 - router is a fixture
    client_config, messages, router, service_output, start_service, stop_service, wait_alive, wait_for, wait_matching,
)

from blepos.wire import codec
from blepos.wire.keys import Keys
from blepos.wire.schemas import ErrorReport, Observations
from blepos.wire.site import Anchor, Bounds, Site, save_site

pytestmark = pytest.mark.integration

MSGPACK, JSON = codec.ENCODING_MSGPACK, codec.ENCODING_JSON


def _scan(source, seq, t_s, readings, site_id=None) -> dict:
    d = {"schema_version": 1, "source_id": source, "kind": "receiver", "t_s": t_s, "seq": seq,
         "readings": [{"id": i, "rssi_dbm": r} for i, r in readings]}
    if site_id is not None:
        d["site_id"] = site_id
    return d


@pytest.fixture
def site_file(tmp_path):
    site = Site(
        site_id="itest",
        mode="receiver",
        anchors=tuple(Anchor(id=f"b{i}", x_m=float(i), y_m=1.0, z_m=2.0) for i in (1, 2, 3)),
        bounds=Bounds(xmin_m=0, xmax_m=5, ymin_m=0, ymax_m=5),
    )
    path = tmp_path / "site.json"
    save_site(site, path)
    return path


def test_ingest_end_to_end(router, site_file):  # noqa: F811 - pytest fixture
    keys = Keys("itest")
    proc = start_service(["blepos.services.ingest", "--site", str(site_file), "--connect", router,
                          "--log-format", "text", "--idle-flush-s", "0.2", "--stats-interval-s", "0"])
    lock = threading.Lock()
    received: list[tuple[str, bytes, str]] = []

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            received.append((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))

    try:
        with zenoh.open(client_config(router)) as session:
            subs = [session.declare_subscriber(keys.obs_all(), on_sample),
                    session.declare_subscriber(keys.errors_all(), on_sample)]
            wait_alive(session, keys, "ingest", proc=proc)
            pub = session.declare_publisher(keys.scan("p1"), encoding=MSGPACK)
            # the liveliness token is declared just before the subscriber: wait for the subscriber too
            wait_matching(pub)

            t0 = time.time()
            sent_valid = Counter()  # target -> valid readings sent
            for k in range(10):
                pub.put(msgpack.packb(_scan("p1", k, t0 + 0.05 * k, [("b1", -60 - k), ("b2", -70)])))
                sent_valid["p1"] += 2
            for k in range(5):
                session.put(keys.scan("p2"), json.dumps(_scan("p2", k, t0 + 0.05 * k, [("b1", -65), ("b3", -75)])),
                            encoding=JSON)
                sent_valid["p2"] += 2
            # bad input, each next to valid readings where a scan can carry them
            session.put(keys.scan("p3"), b"\xc1 not msgpack", encoding=MSGPACK)
            pub.put(msgpack.packb(_scan("p1", 3, t0 + 0.15, [("b1", -63), ("b2", -70)])))  # duplicate of seq 3
            pub.put(msgpack.packb(_scan("p1", 20, t0 + 1.0, [("nope", -60), ("b1", -200), ("b2", -61)])))
            sent_valid["p1"] += 1
            session.put(keys.scan("p2"), json.dumps(_scan("p2", 10, t0 + 1.0, [("b1", math.nan), ("b3", -70)])),
                        encoding=JSON)
            sent_valid["p2"] += 1
            session.put(keys.scan("p4"), msgpack.packb(_scan("p4", 0, t0, [("b1", -60)], site_id="mars")),
                        encoding=MSGPACK)
            expected_errors = Counter(["malformed", "duplicate", "unknown_anchor", "out_of_range", "schema",
                                       "wrong_site"])

            def decoded():
                with lock:
                    items = list(received)
                obs = [o for k, p, e in items if "/obs/" in k for o in messages(Observations, k, p, e)]
                errs = [codec.decode(ErrorReport, p, e) for k, p, e in items if "/errors/" in k]
                return obs, errs

            def done() -> bool:
                obs, errs = decoded()
                return sum(r.count for o in obs for r in o.readings) >= sum(sent_valid.values()) and len(errs) >= 6

            arrived = wait_for(done, timeout=30)
            obs, errs = decoded()
            assert arrived, f"obs {obs}\nerrors {errs}\n{service_output(proc)}"
            got = Counter()
            for o in obs:
                assert o.target_id in ("p1", "p2") and o.source_ids == (o.target_id,)
                got[o.target_id] += sum(r.count for r in o.readings)
                assert all(r.anchor_id in ("b1", "b2", "b3") and r.range_m > 0 for r in o.readings)
            assert got == sent_valid
            assert Counter(e.reason_code for e in errs) == expected_errors
            assert all(e.service == "ingest" and e.detail for e in errs)
            assert max(e.count_rejected_total for e in errs) == 6
            for s in subs:
                s.undeclare()
    finally:
        rc = stop_service(proc)
    assert rc == 0, f"ingest exit code {rc}\n{service_output(proc)}"
    assert "service stopped" in service_output(proc)
