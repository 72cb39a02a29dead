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
import zenoh
from zenoh_helpers import client_config, router, wait_alive, wait_for, wait_matching  # noqa: F401 - fixture

from blepos.bus import ServiceRuntime
from blepos.keys import Keys
from blepos.settings import BusSettings

pytestmark = pytest.mark.integration

N_SAMPLES = 200
CAPACITY = 20


class _BlockedHandler:
    """Holds the worker in its first handle() call until ``gate`` is set."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.handled = 0
        self.calls = 0

    def handle(self, batch, now_s):
        self.calls += 1
        self.gate.wait(60)
        self.handled += len(batch)
        return []

    def tick(self, now_s):
        return []

    def counters(self):
        return {"handled": self.handled}


@pytest.mark.parametrize("intake", ["channel", "callback"])
def test_a_full_queue_counts_every_sample_it_drops(router, intake):  # noqa: F811 - pytest fixture
    keys = Keys("lab")
    h = _BlockedHandler()
    settings = BusSettings(connect=[router], queue_capacity=CAPACITY, stats_interval_s=0, intake=intake)
    rt = ServiceRuntime("probe", settings, keys, h, [keys.obs_all()])
    worker = threading.Thread(target=rt.run, name="probe-runtime", daemon=True)
    worker.start()
    try:
        with zenoh.open(client_config(router)) as session:
            wait_alive(session, keys, "probe")
            pub = session.declare_publisher(keys.obs("t1"), congestion_control=zenoh.CongestionControl.BLOCK)
            wait_matching(pub)
            pub.put(b"first")  # wakes the worker, which then blocks in handle()
            assert wait_for(lambda: h.calls == 1, 30)
            for i in range(N_SAMPLES - 1):
                pub.put(b"sample %d" % i)
            if intake == "callback":
                # Zenoh's callback thread counts each sample as it arrives, while the handler is blocked
                assert wait_for(lambda: rt.received + rt.overflow == N_SAMPLES, 30), rt.counters()
                c = rt.counters()
                # the worker holds the first sample, the queue at most its capacity; the rest were dropped
                assert c["received"] <= 1 + CAPACITY and c["queue_depth"] <= CAPACITY, c
                assert c["queue_overflow"] == N_SAMPLES - c["received"] > 0, c
            else:
                # the samples wait in Zenoh (20 in the channel, the rest in the transport's buffers)
                # until the worker is back: none is counted yet, none is dropped
                assert wait_for(lambda: h.calls == 1 and rt.received == 1 and rt.overflow == 0, 5)
            h.gate.set()
            assert wait_for(lambda: rt.received + rt.overflow == N_SAMPLES, 30), rt.counters()
            assert wait_for(lambda: h.handled == rt.received, 30), (h.handled, rt.counters())
    finally:
        h.gate.set()
        rt.stop()
        worker.join(20)
    assert not worker.is_alive()
    assert h.handled == rt.received and rt.received + rt.overflow == N_SAMPLES
    assert rt.counters()["queue_depth"] == 0
