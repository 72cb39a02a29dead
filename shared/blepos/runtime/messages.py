"""What a service's handler takes and returns, without Zenoh.

A service is a *handler* (pure: decoded input -> messages to publish, testable
without Zenoh; the :class:`Handler` protocol) run by
:class:`blepos.runtime.service.ServiceRuntime`, which owns the session, the
liveliness token, signals, counters and error reports. The handler gets
:class:`Incoming` samples (a bundle's rows among them, read with
:func:`decode_incoming`), returns :class:`Outgoing` messages and reports what
it rejects through :class:`Rejections`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from blepos.wire import codec
from blepos.wire.keys import Keys
from blepos.wire.schemas import ErrorReport, Message

LIVELINESS_PUT = "blepos/liveliness-put"
"""``Incoming.encoding`` of a liveliness token that appeared (see ``ServiceRuntime(liveliness=...)``)."""
LIVELINESS_DELETE = "blepos/liveliness-delete"
"""``Incoming.encoding`` of a liveliness token that went away."""


class Incoming(NamedTuple):
    """A received sample, copied out of Zenoh.

    ``t_recv_s``: when the worker took it from Zenoh's channel (the default intake, at most one
    batch interval and one handler call after it arrived) or when the callback queued it.
    A named tuple: one is made for every sample and every bundle row, in a third of a frozen
    dataclass's time.
    """

    key: str
    payload: bytes
    encoding: str
    t_recv_s: float
    row: Any = None
    """Row ``i`` of a :class:`~blepos.wire.schemas.Columns` bundle, ``(codec.ColumnRows, i)``, built when
    read (:func:`decode_incoming`; ``payload`` is empty)."""


def decode_incoming(tp: type, inc: Incoming) -> Any:
    """The ``tp`` message ``inc`` carries: a bundle row's (built and checked now), or its payload
    decoded (:func:`blepos.wire.codec.decode`). Raises :class:`~blepos.wire.codec.DecodeError`."""
    if inc.row is None:
        return codec.decode(tp, inc.payload, inc.encoding)
    rows, i = inc.row
    r = rows.row(i)
    if r.error is not None:
        raise r.error
    if type(r.message) is not tp:
        raise codec.DecodeError("schema", f"a {type(r.message).__name__} where a {tp.__name__} belongs")
    return r.message


def incoming_error(inc: Incoming) -> codec.DecodeError | None:
    """Why the bundle row ``inc`` carries is not a valid message (None: it is, or ``inc`` is no row)."""
    return None if inc.row is None else inc.row[0].row(inc.row[1]).error


def incoming_curves(inc: Incoming, dtype: Any) -> Any:
    """The LOS curves of the los bundle row ``inc`` carries, as its message's ``curves_array(dtype)``
    would give them (converted once for the whole bundle); None when ``inc`` is no such row."""
    return None if inc.row is None else inc.row[0].curves(inc.row[1], dtype)


def peek_incoming_t_s(inc: Incoming) -> float | None:
    """``t_s`` of what ``inc`` carries without decoding it (:func:`blepos.wire.codec.peek_t_s`), or None."""
    if inc.row is None:
        return codec.peek_t_s(inc.payload, inc.encoding)
    rows, i = inc.row
    return rows.t_s_of(i)


@dataclass
class Outgoing:
    key: str
    message: Message


class Handler(Protocol):
    """What a service implements; no Zenoh inside, so it is unit-testable.

    Optional attribute ``linger_s``: how long the runtime's worker, woken from
    idle by one sample, waits for more before calling ``handle`` (default: the
    runtime's ``linger_s``, 0).
    """

    def handle(self, batch: list[Incoming], now_s: float) -> list[Outgoing]: ...

    def tick(self, now_s: float) -> list[Outgoing]: ...

    def counters(self) -> dict[str, Any]: ...


class Input(Protocol):
    """An input from outside Zenoh (e.g. an MQTT subscription) that feeds a service's queue.

    ``start(submit)`` begins delivering :class:`Incoming` items through ``submit``
    (which never blocks and returns False when the queue was full) and returns
    once the input is ready or gave up waiting; ``stop()`` ends delivery. Both
    run on the runtime's thread: ``start`` before the liveliness token is
    declared, ``stop`` before the final drain, so nothing it accepted is lost.
    """

    def start(self, submit: Callable[[Incoming], bool]) -> None: ...

    def stop(self) -> None: ...


@dataclass
class Rejections:
    """Counts rejected input by reason and builds the ErrorReport for each one."""

    service: str
    keys: Keys
    by_reason: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def reject(self, reason: str, detail: str, key: str, now_s: float, source_id: str | None = None,
               count: int = 1) -> Outgoing:
        self.by_reason[reason] = self.by_reason.get(reason, 0) + count
        rep = ErrorReport(service=self.service, t_s=max(now_s, 0.0), reason_code=reason, detail=detail,
                          key=key, source_id=source_id, count_rejected_total=self.total)
        return Outgoing(rep.key_expr(self.keys), rep)
