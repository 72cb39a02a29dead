"""Bundles: the obs (los) that one handler call makes for several targets leave in one put, as columns.

:func:`plan_puts` turns what a handler returns into puts
(:class:`~blepos.wire.schemas.Columns` on :meth:`~blepos.wire.keys.Keys.bundle`);
a receiving handler takes bundles apart first (:func:`unbundle`), tools use
:func:`sample_items`. A put costs each process it passes a fixed amount of CPU,
whatever it carries (docs/architecture.md, "Zenoh rules").
"""

from __future__ import annotations

from blepos.runtime.messages import Incoming, Outgoing
from blepos.wire import codec
from blepos.wire.keys import BUNDLE_KINDS, Keys, bundle_head, valid_chunk
from blepos.wire.schemas import Message

BUNDLE_MAX_BYTES = 1 << 20
"""A bundle is closed once its items reach this many bytes (a quarter of what a receiver decodes)."""


_ROW_BYTES = 64  # a row's share of a Columns bundle besides its ids and curves, bytes (about)


def _same_bundle(first: Message, msg: Message) -> bool:
    """Whether ``msg`` may join the Columns bundle that ``first`` opened (los: one grid and model)."""
    a, b = first.__dict__, msg.__dict__
    ga, gb = a.get("distance_grid"), b.get("distance_grid")
    return (ga is gb or ga == gb) and a.get("model_version") == b.get("model_version")


def plan_puts(out: list[Outgoing], keys: Keys, instance_id: str,
              max_items: int) -> list[tuple[str, Message | bytes, int]]:
    """The puts that publish ``out``: ``(key, message or bytes, messages carried)``, in its order.

    The obs (or los) of several targets go in bundles of up to ``max_items``
    (:class:`~blepos.wire.schemas.Columns` on :meth:`Keys.bundle`), each where the
    first of its kind was (los of another distance grid or model version open
    a new one); one alone, and every other message, goes on its own key.
    ``max_items`` 1 bundles nothing.
    """
    if max_items <= 1 or len(out) < 2:
        return [(o.key, o.message, 1) for o in out]
    slots: list[Outgoing | str] = []  # a message, or the kind of a bundle group at its first message
    groups: dict[str, list[tuple[str, Message]]] = {}
    for o in out:
        kind = o.message.key_kind
        if kind in BUNDLE_KINDS:
            head = f"{keys.base}/{kind}/"
            target = o.key[len(head):]
            if o.key.startswith(head) and "/" not in target:
                g = groups.get(kind)
                if g is None:
                    g = groups[kind] = []
                    slots.append(kind)
                g.append((target, o.message))
                continue
        slots.append(o)
    puts: list[tuple[str, Message | bytes, int]] = []
    for slot in slots:
        if not isinstance(slot, str):
            puts.append((slot.key, slot.message, 1))
            continue
        group = groups[slot]
        if len(group) == 1:
            target, msg = group[0]
            puts.append((keys.key(slot, target), msg, 1))
            continue
        key = keys.bundle(slot, instance_id)
        rows: list[Message] = []
        size = 0
        for _, msg in group:
            d = msg.__dict__
            b = _ROW_BYTES + 40 * (len(d["anchor_ids"]) + len(d["source_ids"])) + len(d.get("los_curves", b""))
            if rows and (len(rows) >= max_items or size + b > BUNDLE_MAX_BYTES or not _same_bundle(rows[0], msg)):
                puts.append((key, codec.encode_columns(rows), len(rows)))
                rows, size = [], 0
            rows.append(msg)
            size += b
        puts.append((key, codec.encode_columns(rows), len(rows)))
    return puts


def unbundle(batch: list[Incoming], keys: Keys) -> tuple[list[Incoming], list[tuple[Incoming, codec.DecodeError]]]:
    """``batch`` with every bundle replaced by its messages, each an :class:`Incoming` as if it had
    come alone on ``{kind}/{target}`` (the bundle's receive time), in order; and the bundles that
    could not be read, with the reason (to reject). A row of a :class:`~blepos.wire.schemas.Columns`
    bundle is built when read (``Incoming.row``, :func:`decode_incoming`: its message, or the
    reason it is none); an item of a :class:`~blepos.wire.schemas.Bundle` carries its bytes. A batch
    without bundles is returned as it is."""
    items: list[Incoming] | None = None
    bad: list[tuple[Incoming, codec.DecodeError]] = []
    for n, inc in enumerate(batch):
        # a row already taken apart that had no target id to put in a key keeps the bundle's key
        kind = keys.bundle_kind(inc.key) if inc.row is None else None
        if kind is None:
            if items is not None:
                items.append(inc)
            continue
        if items is None:
            items = batch[:n]
        try:
            items += _bundle_incoming(f"{keys.base}/{kind}/", kind, inc)
        except codec.DecodeError as exc:
            bad.append((inc, exc))
    return (batch if items is None else items), bad


def _bundle_incoming(head: str, kind: str, inc: Incoming) -> list[Incoming]:
    # a bundle is msgpack whatever encoding it came with (JSON has no bytes)
    rows = codec.read_bundle(inc.payload, kind)
    t, m = inc.t_recv_s, codec.ENCODING_MSGPACK
    if isinstance(rows, codec.ColumnRows):
        # a row whose target id cannot be in a key comes on the bundle's key (and is refused when read)
        return [Incoming(head + tid if valid_chunk(tid) else inc.key, b"", m, t, (rows, i))
                for i, tid in enumerate(rows.target_ids)]
    return [Incoming(head + target, payload, m, t) for target, payload in rows]


def sample_items(key: str, payload: bytes) -> list[tuple[str, bytes]]:
    """``(key, payload)`` of each message a received sample carries: the messages of a bundle under
    their own keys (a Columns row as msgpack: its message, or the plain map of one that is not
    valid), or the sample itself. For subscribers outside the services (tools, tests): raises
    :class:`~blepos.wire.codec.DecodeError` for a bundle that cannot be read."""
    head = bundle_head(key)
    if head is None:
        return [(key, payload)]
    rows = codec.read_bundle(payload, head.rstrip("/").rpartition("/")[2])
    if isinstance(rows, codec.ColumnRows):
        out = []
        for i in range(len(rows)):
            r = rows.row(i)
            out.append((head + str(r.target_id),
                        codec.encode(r.message) if r.message is not None else codec.encode_plain(r.raw)))
        return out
    return [(head + t, p) for t, p in rows]

