"""Several routers meshed: one per building, a client of one reaches the services of another.

Two real `blepos router` processes, the second connecting to the first (how
buildings or sites join a fleet, docs/scaling.md). The ingest of site
``bench`` runs behind router B; a phone publishes scans through
router A and a subscriber on router A receives the obs ingest published on B.
"""

from __future__ import annotations

import time

import pytest
import zenoh
from zenoh_helpers import client_config, free_port, messages, service_output, start_cli, stop_service, wait_alive, wait_for, wait_matching

from blepos.wire import codec
from blepos.tools.bench.pipeline import bench_site
from blepos.wire.keys import Keys
from blepos.wire.schemas import Observations, ScanReading, ScanReport
from blepos.wire.site import save_site

pytestmark = pytest.mark.integration


def test_two_meshed_routers_carry_a_site_across(tmp_path):
    site = bench_site()
    save_site(site, tmp_path / "site.json")
    keys = Keys(site.site_id)
    ep_a, ep_b = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    procs = {"router-a": start_cli(["router", "--listen", ep_a, "--log-format", "text"], name="router-a")}
    procs["router-b"] = start_cli(["router", "--listen", ep_b, "--connect", ep_a, "--log-format", "text"],
                                  name="router-b")
    procs["ingest"] = start_cli(["ingest", "--site", str(tmp_path / "site.json"), "--connect", ep_b,
                                 "--log-format", "text", "--reorder-s", "0"], name="ingest")
    got: list[bytes] = []
    codes = {}
    try:
        with zenoh.open(client_config(ep_a)) as session:
            wait_alive(session, keys, "ingest", proc=procs["ingest"])  # its token crossed the mesh
            session.declare_subscriber(keys.obs_all(), lambda s: got.extend(
                messages(Observations, str(s.key_expr), s.payload.to_bytes())))
            probe = session.declare_publisher(keys.scan("phone1"))
            wait_matching(probe)  # ingest's subscription has crossed the mesh to this session
            probe.undeclare()
            ids = site.anchor_ids()
            for k in range(10):
                scan = ScanReport(source_id="phone1", kind="receiver", t_s=time.time(), seq=k + 1,
                                  readings=tuple(ScanReading(id=a, rssi_dbm=-60.0 - j) for j, a in enumerate(ids[:6])))
                session.put(keys.scan("phone1"), codec.encode(scan))
                time.sleep(0.05)
            assert wait_for(lambda: len(got) >= 10, 30), (len(got), service_output(procs["ingest"]))
        obs = got
        assert {o.target_id for o in obs} == {"phone1"} and all(len(o.readings) == 6 for o in obs)
    finally:
        for name in ("ingest", "router-b", "router-a"):
            codes[name] = stop_service(procs[name])
    # a service that had to be killed shows where its shutdown stopped (its log's last lines)
    assert all(c == 0 for c in codes.values()), (codes, {n: service_output(procs[n])[-3000:]
                                                         for n, c in codes.items() if c != 0})
