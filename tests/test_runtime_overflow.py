"""The runtime's bounded input queue under a handler that cannot keep up.

A real ServiceRuntime (in a thread of this process, with a real Zenoh session) behind a real router;
its handler blocks until the test lets it go while 200 samples arrive (queue capacity 20). Every
sample must be counted exactly once: queued (``received``) or dropped (``queue_overflow``), never
lost silently and never queued beyond the bound; everything queued is handled once the handler runs
again, and the runtime stops cleanly. With the callback intake the samples are counted as they
arrive, so the queue fills and overflows while the handler is blocked; with the channel intake (the
default) they wait in Zenoh until the worker empties its channels again.
"""

from __future__ import annotations

import threading

import pytest
from zenoh_helpers import ProbeHandler, probe_runtime, router, wait_for  # noqa: F401 - fixture

pytestmark = pytest.mark.integration

N_SAMPLES = 200
CAPACITY = 20


class _BlockedHandler(ProbeHandler):
    """Holds the worker in its first handle() call until ``gate`` is set."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.calls = 0

    def handle(self, batch, now_s):
        self.calls += 1
        self.gate.wait(60)
        self.handled += len(batch)
        return []


@pytest.mark.parametrize("intake", ["channel", "callback"])
def test_a_full_queue_counts_every_sample_it_drops(router, intake):  # noqa: F811 - pytest fixture
    h = _BlockedHandler()
    with probe_runtime(router, h, queue_capacity=CAPACITY, intake=intake) as (rt, pub):
        try:
            pub.put(b"first")  # wakes the worker, which then blocks in handle()
            assert wait_for(lambda: h.calls == 1, 30)
            for i in range(N_SAMPLES - 1):
                pub.put(b"sample %d" % i)
            if intake == "callback":
                # Zenoh's callback thread counts each sample as it arrives, while the handler is blocked
                assert wait_for(lambda: rt.intake.received + rt.intake.overflow == N_SAMPLES, 30), rt.counters()
                c = rt.counters()
                # the worker holds the first sample, the queue at most its capacity; the rest were dropped
                assert c["received"] <= 1 + CAPACITY and c["queue_depth"] <= CAPACITY, c
                assert c["queue_overflow"] == N_SAMPLES - c["received"] > 0, c
            else:
                # the samples wait in Zenoh (20 in the channel, the rest in the transport's buffers)
                # until the worker is back: none is counted yet, none is dropped
                assert wait_for(lambda: h.calls == 1 and rt.intake.received == 1 and rt.intake.overflow == 0, 5)
            h.gate.set()
            assert wait_for(lambda: rt.intake.received + rt.intake.overflow == N_SAMPLES, 30), rt.counters()
            assert wait_for(lambda: h.handled == rt.intake.received, 30), (h.handled, rt.counters())
        finally:
            h.gate.set()  # before the runtime is stopped: a blocked handler would hold it
    assert h.handled == rt.intake.received and rt.intake.received + rt.intake.overflow == N_SAMPLES
    assert rt.counters()["queue_depth"] == 0
