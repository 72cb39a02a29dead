"""The runtime's garbage-collector setting (BusSettings.gc_threshold) and its counters.

A real ServiceRuntime in a thread of this process behind a real router; its handler leaves cyclic
garbage behind (objects only the cyclic collector frees). While it runs, Python's generation-0
threshold is the setting's, the collector's runs are counted in ``counters()["gc"]``, and the
garbage is freed without an explicit ``gc.collect()`` (weak references to it die).
"""

from __future__ import annotations

import gc
import threading
import weakref

import pytest
import zenoh
from zenoh_helpers import client_config, router, wait_alive, wait_for, wait_matching  # noqa: F401 - fixture

from blepos.bus import ServiceRuntime
from blepos.keys import Keys
from blepos.settings import BusSettings

pytestmark = pytest.mark.integration


class _Node:
    def __init__(self) -> None:
        self.me = self  # a reference cycle: reference counting alone never frees it


class _CycleHandler:
    def __init__(self) -> None:
        self.handled = 0
        self.refs: list[weakref.ref] = []
        self.threshold_seen: int | None = None

    def handle(self, batch, now_s):
        self.threshold_seen = gc.get_threshold()[0]
        for _ in batch:
            nodes = [_Node() for _ in range(300)]
            self.refs.append(weakref.ref(nodes[0]))
        self.handled += len(batch)
        return []

    def tick(self, now_s):
        return []

    def counters(self):
        return {"handled": self.handled}


def test_the_runtime_sets_the_gc_threshold_and_counts_the_collections(router):  # noqa: F811 - fixture
    before = gc.get_threshold()
    keys = Keys("lab")
    h = _CycleHandler()
    settings = BusSettings(connect=[router], stats_interval_s=0, gc_threshold=5000)
    rt = ServiceRuntime("probe", settings, keys, h, [keys.obs_all()])
    worker = threading.Thread(target=rt.run, name="probe-runtime", daemon=True)
    worker.start()
    try:
        with zenoh.open(client_config(router)) as session:
            wait_alive(session, keys, "probe")
            pub = session.declare_publisher(keys.obs("t1"), congestion_control=zenoh.CongestionControl.BLOCK)
            wait_matching(pub)
            for i in range(100):  # 100 x 300 cyclic objects: several generation-0 runs at 5,000
                pub.put(b"sample %d" % i)
            assert wait_for(lambda: h.handled == 100, 30), rt.counters()
        assert h.threshold_seen == 5000
        c = rt.counters()["gc"]
        assert c["collections"] >= 3 and c["s"] >= 0.0, c
        # the collector still runs on its own: all but the last few thousand objects are freed already
        assert sum(r() is None for r in h.refs) >= 80, sum(r() is None for r in h.refs)
    finally:
        rt.stop()
        worker.join(10)
        gc.set_threshold(*before)
    assert not worker.is_alive()
