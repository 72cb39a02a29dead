"""The runtime's batch interval: a busy worker gathers inputs, an idle one handles them as they come.

``ServiceRuntime.batch_wait_s`` scales ``BusSettings.batch_interval_s`` by the worker's busy share
(whole at half the time busy or more). Checked directly, then live: a real runtime in a thread of
this process behind a real router, fed one sample every 10 ms. A handler that returns at once is
called for nearly every sample; one that takes 6 ms a call (busy ~30 %) with an interval of 0.2 s
gets them in a few large batches; the same handler without an interval again nearly one by one.
"""

from __future__ import annotations

import time

import pytest
from zenoh_helpers import ProbeHandler, probe_runtime, router, wait_for  # noqa: F401 - fixture

from blepos.runtime.service import ServiceRuntime
from blepos.wire.keys import Keys
from blepos.runtime.settings import BusSettings

N = 150


class _Handler(ProbeHandler):
    def __init__(self, work_s: float) -> None:
        self.work_s = work_s
        self.sizes: list[int] = []

    def handle(self, batch, now_s):
        if self.work_s:
            time.sleep(self.work_s)
        self.sizes.append(len(batch))
        self.handled += len(batch)
        return []


def test_the_wait_is_the_interval_scaled_by_the_busy_share():
    keys = Keys("lab")
    rt = ServiceRuntime("probe", BusSettings(batch_interval_s=0.02), keys, _Handler(0.0), [])
    for busy, wait in ((0.0, 0.0), (0.1, 0.004), (0.25, 0.01), (0.5, 0.02), (0.9, 0.02)):
        rt.busy = busy
        assert rt.batch_wait_s() == pytest.approx(wait), busy
    assert ServiceRuntime("probe", BusSettings(batch_interval_s=0.0), keys, _Handler(0.0), []).batch_wait_s() == 0.0


def _batch_sizes(router_ep: str, work_s: float, interval_s: float) -> list[int]:
    h = _Handler(work_s)
    with probe_runtime(router_ep, h, batch_interval_s=interval_s) as (rt, pub):
        t0 = time.perf_counter()
        for i in range(N):
            time.sleep(max(0.0, t0 + i * 0.01 - time.perf_counter()))
            pub.put(b"sample %d" % i)
        assert wait_for(lambda: h.handled == N, 30), rt.counters()
    return h.sizes


@pytest.mark.integration
def test_an_idle_worker_handles_inputs_as_they_come_and_a_busy_one_gathers_them(router):  # noqa: F811
    quick = _batch_sizes(router, 0.0, 0.2)
    busy = _batch_sizes(router, 0.006, 0.2)
    busy_no_interval = _batch_sizes(router, 0.006, 0.0)
    assert len(quick) >= 0.6 * N, quick
    assert len(busy) <= 0.4 * N and max(busy) >= 5, busy
    assert len(busy_no_interval) >= 0.6 * N, busy_no_interval
