"""Scale-out: two localizer instances share the targets on one router, and hand over on death.

A real router, the real ingest and two real localizer processes (instance ids
loc-a and loc-b) with the synthetic receiver-mode site of `blepos bench
pipeline`. Thirty phones publish one scan each per round. Ownership is by
rendezvous hashing over the live localizer tokens (services/localizer), so
the test checks what is observable on the bus, not the hash:
- while both run: every scan epoch of every phone gets exactly one pose (a
  target tracked by both would get two, by none zero), and both instances
  track some of the targets;
- after loc-a is killed with SIGKILL: loc-b learns it from the liveliness
  token and every phone's epochs get exactly one pose again, all from loc-b.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pytest
import zenoh
from zenoh_helpers import (
    client_config, free_port, service_output, start_cli, start_router, stop_service, wait_for, wait_matching)

from blepos.wire import codec
from blepos.tools.bench.pipeline import Phones, bench_site
from blepos.runtime.session import Publisher
from blepos.wire.keys import Keys
from blepos.wire.schemas import PoseEstimate, ScanReading, ScanReport, ServiceStats
from blepos.wire.site import save_site

pytestmark = pytest.mark.integration

N_PHONES = 30
ROUNDS = 12


def _stats(session, keys, service, instance) -> dict | None:
    for r in session.get(keys.stats(service, instance), timeout=3.0):
        if r.ok is not None:
            return codec.decode(ServiceStats, r.ok.payload.to_bytes()).counters
    return None


def test_two_localizers_share_targets_and_hand_over(tmp_path):
    site = bench_site()
    site_path = tmp_path / "site.json"
    save_site(site, site_path)
    keys = Keys(site.site_id)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint, cli=True)
    common = ["--site", str(site_path), "--connect", endpoint, "--log-format", "text", "--stats-interval-s", "0"]
    procs = {"ingest": start_cli(["ingest", *common, "--reorder-s", "0"], name="ingest")}
    for inst in ("loc-a", "loc-b"):
        procs[inst] = start_cli(["localizer", *common, "--spec", "PFG", "--instance-id", inst,
                                 "--fallback-timeout-s", "0.05", "--seed", "1"], name=inst)
    phones = Phones(site, N_PHONES, np.random.default_rng(0))
    names = [f"phone{i:02d}" for i in range(N_PHONES)]
    ids = site.anchor_ids()
    seq = Counter()
    poses: list[bytes] = []
    codes = {}
    try:
        with zenoh.open(client_config(endpoint)) as session:
            session.declare_subscriber(keys.pose_all(), lambda s: poses.append(s.payload.to_bytes()))
            pub = Publisher(session)

            def instances(inst):
                c = _stats(session, keys, "localizer", inst)
                return None if c is None else c["instances"]

            killed: set[str] = set()

            def check():
                for n, p in procs.items():
                    if n not in killed and p.poll() is not None:
                        raise AssertionError(f"{n} exited with {p.returncode}:\n{service_output(p)}")

            assert wait_for(lambda: check() or (instances("loc-a") == 2 and instances("loc-b") == 2), 60), \
                {n: service_output(p)[-1500:] for n, p in procs.items()}
            assert wait_for(lambda: _stats(session, keys, "ingest", "*") is not None, 30)
            probe = session.declare_publisher(keys.scan(names[0]))
            wait_matching(probe)  # this session knows ingest's subscription (unmatched puts are dropped)
            probe.undeclare()

            def run_rounds(t_rel0: float) -> set:
                epochs = set()
                for k in range(ROUNDS):
                    t_rel = np.full(N_PHONES, t_rel0 + 0.2 * k)
                    _, order, rssi, kk = phones.scans(np.arange(N_PHONES), t_rel)
                    t_s = time.time()
                    for i in range(N_PHONES):
                        seq[i] += 1
                        rd = tuple(ScanReading(id=ids[b], rssi_dbm=float(r)) for b, r in
                                   zip(order[i, :kk[i]], rssi[i, :kk[i]]))
                        pub.put(keys.scan(names[i]), ScanReport(source_id=names[i], kind="receiver", t_s=t_s,
                                                                seq=seq[i], readings=rd))
                        epochs.add((names[i], t_s))
                    time.sleep(0.2)
                return epochs

            def poses_of(epochs) -> Counter:
                got = Counter((p.target_id, p.t_s) for p in map(lambda b: codec.decode(PoseEstimate, b), list(poses)))
                return Counter({e: got[e] for e in epochs})

            e1 = run_rounds(0.0)
            assert wait_for(lambda: check() or sum(poses_of(e1).values()) >= len(e1), 60), \
                (sum(poses_of(e1).values()), len(e1))
            time.sleep(1.0)  # a second pose for an epoch (a target tracked twice) would be here by now
            c1 = poses_of(e1)
            assert set(c1.values()) == {1}, Counter(c1.values())
            ta, tb = (_stats(session, keys, "localizer", i)["targets"] for i in ("loc-a", "loc-b"))
            assert ta > 0 and tb > 0 and ta + tb == N_PHONES, (ta, tb)

            procs["loc-a"].kill()
            procs["loc-a"].wait(15)
            killed.add("loc-a")
            assert wait_for(lambda: check() or instances("loc-b") == 1, 30)
            e2 = run_rounds(10.0)
            assert wait_for(lambda: check() or sum(poses_of(e2).values()) >= len(e2), 60), \
                (sum(poses_of(e2).values()), len(e2))
            time.sleep(1.0)
            c2 = poses_of(e2)
            assert set(c2.values()) == {1}, Counter(c2.values())
            sb = _stats(session, keys, "localizer", "loc-b")
            assert sb["targets"] == N_PHONES and sb["handed_over"] == 0
            pub.close()
            print(f"\nloc-a {ta} + loc-b {tb} targets; after the kill loc-b tracks {sb['targets']}")
    finally:
        for n, p in procs.items():
            codes[n] = stop_service(p)
        codes["router"] = stop_service(router)
    assert codes["loc-a"] == -9 and all(c == 0 for n, c in codes.items() if n != "loc-a"), codes
