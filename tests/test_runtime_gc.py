"""The runtime's garbage-collector setting (BusSettings.gc_threshold) and its counters.

A real ServiceRuntime in a thread of this process behind a real router; its handler leaves cyclic
garbage behind (objects only the cyclic collector frees). While it runs, Python's generation-0
threshold is the setting's, the collector's runs are counted in ``counters()["gc"]``, and the
garbage is freed without an explicit ``gc.collect()`` (weak references to it die).
"""

from __future__ import annotations

import gc
import weakref

import pytest
from zenoh_helpers import ProbeHandler, probe_runtime, router, wait_for  # noqa: F401 - fixture

pytestmark = pytest.mark.integration


class _Node:
    def __init__(self) -> None:
        self.me = self  # a reference cycle: reference counting alone never frees it


class _CycleHandler(ProbeHandler):
    def __init__(self) -> None:
        self.refs: list[weakref.ref] = []
        self.threshold_seen: int | None = None

    def handle(self, batch, now_s):
        self.threshold_seen = gc.get_threshold()[0]
        for _ in batch:
            nodes = [_Node() for _ in range(300)]
            self.refs.append(weakref.ref(nodes[0]))
        self.handled += len(batch)
        return []


def test_the_runtime_sets_the_gc_threshold_and_counts_the_collections(router):  # noqa: F811 - fixture
    before = gc.get_threshold()
    h = _CycleHandler()
    try:
        with probe_runtime(router, h, gc_threshold=5000) as (rt, pub):
            for i in range(100):  # 100 x 300 cyclic objects: several generation-0 runs at 5,000
                pub.put(b"sample %d" % i)
            assert wait_for(lambda: h.handled == 100, 30), rt.counters()
            assert h.threshold_seen == 5000
            c = rt.counters()["gc"]
            assert c["collections"] >= 3 and c["s"] >= 0.0, c
            # the collector still runs on its own: all but the last few thousand objects are freed already
            assert sum(r() is None for r in h.refs) >= 80, sum(r() is None for r in h.refs)
    finally:
        gc.set_threshold(*before)
