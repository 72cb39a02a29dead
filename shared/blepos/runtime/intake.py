"""How samples reach a service's worker: one bounded queue, fed from Zenoh's FIFO channels or callbacks.

Samples wait in Zenoh's own FIFO channels, which the one worker empties into
its bounded queue between handler calls (no second Python thread fighting the
worker for the GIL); overflow is counted and reported, never silent
(docs/architecture.md, "Zenoh rules"). A bundle is taken apart as it enters
the queue, so the queue's bound and the counts are in messages, not puts.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import zenoh

from blepos.runtime.bundles import unbundle
from blepos.runtime.messages import LIVELINESS_DELETE, LIVELINESS_PUT, Incoming
from blepos.wire.keys import Keys


def sample_incoming(sample: zenoh.Sample, t_recv_s: float) -> Incoming:
    """``sample`` copied out of Zenoh, received at ``t_recv_s``."""
    return Incoming(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), t_recv_s)


class Intake:
    """The worker's queue of at most ``capacity`` :class:`Incoming` items, and what feeds it.

    How samples reach the queue is ``mode`` (``BusSettings.intake``):

    - ``"channel"`` (default): each subscription has a Zenoh FIFO channel of
      ``capacity`` samples, which the worker empties into its queue
      (:meth:`take`) before every handler call, so samples are counted
      (queued, or dropped as overflow) between calls, not as they arrive.
      Idle, the worker looks again after a tenth of the time it has been idle
      (0.25-20 ms, :meth:`wait`). Only a handler stuck for a whole channel's
      worth of samples pushes back on Zenoh.
    - ``"callback"``: Zenoh's callback thread queues each sample as it arrives:
      more CPU per scan and a higher latency than ``"channel"``, because that
      thread and the worker take the GIL in turns.

    Inputs from outside Zenoh, query replies and liveliness changes enter
    through :meth:`submit` and :meth:`on_alive`. ``received``,
    ``overflow`` and ``bundles_received`` count what entered, what did not fit
    and the bundles taken apart.
    """

    POLL_MIN_S = 0.00025  # the idle worker's shortest and longest look at its channels, s
    POLL_MAX_S = 0.02

    def __init__(self, keys: Keys, capacity: int, mode: str = "channel"):
        self.keys = keys
        self.capacity = capacity
        self.mode = mode
        self.queue: deque[Incoming] = deque()  # bounded by capacity in _accept
        self.wake = threading.Event()  # set by submit: the worker stops waiting
        self._lock = threading.Lock()  # the queue's bound and the counts, shared with callback threads
        self._channels: list[Any] = []  # subscribers with a FIFO channel (mode "channel")
        self.received = 0
        self.overflow = 0
        self.bundles_received = 0  # bundles taken apart on intake (received counts their messages)

    def on_sample(self, sample: zenoh.Sample) -> None:
        # never block here: copy out and hand over
        self._accept(self.expand(sample_incoming(sample, time.time())))
        self.wake.set()

    def expand(self, inc: Incoming) -> list[Incoming]:
        """A sample as the messages it carries: a bundle's items in its place (so the queue's bound
        and ``batch_max`` count messages, not puts), anything else as it is. A bundle that cannot be
        read stays whole: the handler's :func:`~blepos.runtime.bundles.unbundle` rejects it with the
        reason."""
        if self.keys.bundle_kind(inc.key) is None:
            return [inc]
        items, bad = unbundle([inc], self.keys)
        if bad:
            return [inc]
        self.bundles_received += 1
        return items

    def submit(self, item: Incoming) -> bool:
        """Queue an input that did not come through a subscription (see
        :class:`~blepos.runtime.messages.Input`); never blocks.

        Counted as received, or as overflow (returns False) when the queue is full.
        """
        accepted = self._accept([item]) == 1
        self.wake.set()
        return accepted

    def on_alive(self, sample: zenoh.Sample) -> None:
        """A liveliness token that appeared or went away, queued as an :class:`Incoming` with an empty
        payload and the encoding ``LIVELINESS_PUT`` or ``LIVELINESS_DELETE``."""
        kind = LIVELINESS_DELETE if sample.kind == zenoh.SampleKind.DELETE else LIVELINESS_PUT
        self.submit(Incoming(str(sample.key_expr), b"", kind, time.time()))

    def _accept(self, items: list[Incoming]) -> int:
        """Queue what fits under the capacity, count the rest as overflow; returns how many were queued."""
        with self._lock:
            n = min(len(items), max(0, self.capacity - len(self.queue)))
            self.queue.extend(items if n == len(items) else items[:n])
            self.received += n
            self.overflow += len(items) - n
        return n

    def subscribe(self, session: zenoh.Session, key: str, on_demand: bool = False) -> Any:
        """Declare a subscriber on ``key`` that feeds the queue; ``on_demand``: one the handler asked for."""
        if self.mode == "callback":
            return session.declare_subscriber(key, self.on_sample)
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.capacity))
        # the channels are emptied one after another, on-demand ones first: they carry what the fixed
        # ones are computed from (the localizer's obs/**, whose los/** the classifier publishes later),
        # so a take keeps the order in which the two were published
        if on_demand:
            self._channels.insert(0, sub)
        else:
            self._channels.append(sub)
        return sub

    def unsubscribe(self, sub: Any) -> None:
        """Undeclare ``sub`` (any declared entity), its channel emptied into the queue first."""
        if sub in self._channels:
            self.take()
            self._channels.remove(sub)
        sub.undeclare()

    def take(self) -> int:
        """Move what the Zenoh channels hold into the queue (mode "channel"); returns how many moved."""
        moved = 0
        now = time.time()
        for sub in self._channels:
            items: list[Incoming] = []
            # at most one channel's worth: a channel filling as fast as it is emptied cannot hold the worker
            for _ in range(self.capacity):
                sample = sub.try_recv()
                if sample is None:
                    break
                items += self.expand(sample_incoming(sample, now))
            if items:
                self._accept(items)
                moved += len(items)
        return moved

    def next_batch(self, max_items: int) -> list[Incoming]:
        """The oldest ``max_items`` queued items (fewer if fewer are queued), out of the queue."""
        q = self.queue
        with self._lock:
            return [q.popleft() for _ in range(min(len(q), max_items))]

    def wait(self, timeout_s: float, stop: threading.Event, t_input: float) -> bool:
        """Wait up to ``timeout_s`` (or until ``stop`` is set) for input; True if some is queued.
        ``t_input``: when the worker last handled input (an idle worker looks at its channels less often)."""
        self.wake.clear()
        if self.take() or self.queue:
            return True
        if not self._channels:
            self.wake.wait(timeout_s)
            return bool(self.queue)
        # Zenoh's channels cannot wake us: look again after a tenth of the time idle so far
        t_end = time.time() + timeout_s
        while not stop.is_set():
            now = time.time()
            if now >= t_end:
                return False
            poll_s = min(max(0.1 * (now - t_input), self.POLL_MIN_S), self.POLL_MAX_S, t_end - now)
            if self.wake.wait(poll_s) or self.take():
                return bool(self.queue)
        return False
