"""Columns bundles: the obs (or los) of several targets as arrays, each row checked as its own message.

The reference for every row is pydantic's validation of that row alone, as the message it would be
on ``{kind}/{target}`` (``codec.decode`` of its plain map), built here from the rows the test made,
not from the columns: a row is accepted by the column checks exactly when it is by that, with the
same message, and refused with the same reason. The handlers fed a bundle with bad rows keep the
others and count each bad one (count in = count out + rejected).
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blepos.wire import codec
from blepos.runtime.bundles import plan_puts, sample_items, unbundle
from blepos.runtime.messages import Incoming, Outgoing, decode_incoming
from blepos.wire.codec import ColumnRow, DecodeError, decode_columns, encode_columns, encode_plain
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.engine.model import LosModel
from blepos.wire.schemas import DistanceGrid, LosObservations, Observations, trusted
from blepos.wire.site import load_site

KEYS = Keys("lab")
GRID = DistanceGrid(start_m=0.0, stop_m=4.0, n=5)


def _obs(target: str, t_s: float = 1.0, k: int = 3) -> Observations:
    return Observations(target_id=target, t_s=t_s, anchor_ids=tuple(f"a{i}" for i in range(k)),
                        rssi_dbm=tuple(-60.0 - i for i in range(k)), counts=tuple(1 + i for i in range(k)),
                        range_m=tuple(2.0 + i for i in range(k)), source_ids=(target, "gw1")[: 1 + k % 2])


def _los(target: str, t_s: float = 1.0, k: int = 3, version: str = "v1") -> LosObservations:
    curves = np.linspace(0.0, 1.0, k * GRID.n).reshape(k, GRID.n)
    return LosObservations.from_observations(_obs(target, t_s, k), curves, GRID, version)


def _columns(kind: str, rows: list[dict], /, **extra) -> bytes:
    """A Columns bundle from plain rows, values as given (this test's own encoder of the format,
    with struct, not the codec's numpy)."""
    def binary(fmt: str, values: list) -> bytes:
        return struct.pack(f"<{len(values)}{fmt}", *values)

    readings = [x for r in rows for x in zip(r["anchor_ids"], r["rssi_dbm"], r["counts"], r["range_m"])]
    cols = {"schema_version": 1, "kind": kind, "target_ids": [r["target_id"] for r in rows],
            "t_s": binary("d", [r["t_s"] for r in rows]),
            "n_readings": binary("I", [len(r["anchor_ids"]) for r in rows]),
            "n_sources": binary("I", [len(r["source_ids"]) for r in rows]),
            "anchor_ids": [a for a, _, _, _ in readings], "rssi_dbm": binary("d", [v for _, v, _, _ in readings]),
            "counts": binary("q", [c for _, _, c, _ in readings]), "range_m": binary("d", [z for _, _, _, z in readings]),
            "source_ids": [x for r in rows for x in r["source_ids"]]}
    if kind == "los":
        cols.update(los_curves=b"".join(r["los_curves"] for r in rows), distance_grid=GRID.model_dump(),
                    model_version="v1")
    cols.update(extra)
    return encode_plain(cols)


def _alone(kind: str, row: dict):
    """The reference: the row validated as the message it would be alone (message, or the reason)."""
    cls = Observations if kind == "obs" else LosObservations
    msg = {"schema_version": 1, **row}
    if kind == "los":
        msg.update(distance_grid=GRID.model_dump(), model_version="v1")
    try:
        return codec.decode(cls, encode_plain(msg)), None
    except DecodeError as exc:
        return None, exc


# --------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("kind", ["obs", "los"])
def test_columns_give_back_equal_messages(kind):
    msgs = [(_obs if kind == "obs" else _los)(f"t{i}", t_s=1.0 + i, k=1 + i % 4) for i in range(7)]
    rows = decode_columns(encode_columns(msgs), kind)
    assert [r.message for r in rows] == msgs
    assert all(type(r.message) is type(m) and r.error is None for r, m in zip(rows, msgs))
    # each row encodes to the bytes its message has alone
    assert [codec.encode(r.message) for r in rows] == [codec.encode(m) for m in msgs]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_a_rows_curves_from_the_bundle_are_its_messages_curves_exactly(dtype):
    msgs = [_los(f"t{i}", k=1 + i % 4) for i in range(5)]
    rows = codec.read_bundle(encode_columns(msgs), "los")
    for i, m in enumerate(msgs):
        c = rows.curves(i, dtype)
        assert c.dtype == dtype and np.array_equal(c, m.curves_array(dtype)) and not c.flags.writeable
    assert codec.read_bundle(encode_columns([_obs("t0"), _obs("t1")]), "obs").curves(0, dtype) is None


def test_a_row_without_readings_and_one_with_many_sources_travel_too():
    empty = Observations(target_id="t0", t_s=0.0, source_ids=())
    many = _obs("t1", k=4).model_copy(update={"source_ids": tuple(f"s{i}" for i in range(9))})
    rows = decode_columns(encode_columns([empty, many, _obs("t2")]), "obs")
    assert [r.message for r in rows] == [empty, many, _obs("t2")]


def test_los_of_another_model_or_grid_go_in_another_bundle():
    out = [_los("t0"), _los("t1"), _los("t2", version="v2"), _los("t3", version="v2")]
    puts = plan_puts([Outgoing(m.key_expr(KEYS), m) for m in out], KEYS, "c1", 64)
    assert [n for _, _, n in puts] == [2, 2]
    got = [codec.decode(LosObservations, p) for k, b, _ in puts for _, p in sample_items(k, b)]
    assert got == out
    with pytest.raises(ValueError, match="one distance_grid and model_version"):
        encode_columns(out)
    with pytest.raises(TypeError, match="one type"):
        encode_columns([_obs("t0"), _los("t1")])


# --------------------------------------------------------------------------- rows checked as messages

_IDS = st.sampled_from(["a1", "a2", "a3", "phone7", "a/b", "", "*", "@x", "é", "x" * 129])
_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                    st.sampled_from([-127.0, 20.0, -127.5, 20.5, 0.0, -0.0, 1e-300, 5.0]))
_COUNTS = st.one_of(st.integers(-3, 5), st.sampled_from([2**62]))


@st.composite
def _row(draw, kind: str):
    k = draw(st.integers(0, 4))
    row = {"target_id": draw(_IDS), "t_s": draw(_FLOATS),
           "anchor_ids": tuple(draw(st.lists(_IDS, min_size=k, max_size=k))),
           "rssi_dbm": tuple(draw(st.lists(_FLOATS, min_size=k, max_size=k))),
           "counts": tuple(draw(st.lists(_COUNTS, min_size=k, max_size=k))),
           "range_m": tuple(draw(st.lists(_FLOATS, min_size=k, max_size=k))),
           "source_ids": tuple(draw(st.lists(_IDS, max_size=3)))}
    if kind == "los":
        row["los_curves"] = draw(st.binary(min_size=2 * k * GRID.n, max_size=2 * k * GRID.n))
    return row


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["obs", "los"]).flatmap(lambda kind: st.tuples(
    st.just(kind), st.lists(_row(kind), min_size=1, max_size=6))))
def test_each_row_is_accepted_or_refused_as_its_message_alone(case):
    kind, rows = case
    payload = _columns(kind, rows)
    for fast in (True, False):
        got = decode_columns(payload, kind, fast=fast)
        assert len(got) == len(rows)
        for g, row in zip(got, rows):
            want, why = _alone(kind, row)
            assert isinstance(g, ColumnRow)
            if want is None:
                assert g.message is None and g.error.reason_code == why.reason_code
                assert g.error.detail == why.detail
            else:
                assert g.error is None and g.message == want
                assert codec.encode(g.message) == codec.encode(want)


def test_valid_values_at_their_bounds_pass_the_column_checks():
    row = {"target_id": "t", "t_s": 0.0, "anchor_ids": ("a1", "a2"), "rssi_dbm": (-127.0, 20.0),
           "counts": (1, 2**62), "range_m": (5e-324, 1e308), "source_ids": ()}
    (g,) = decode_columns(_columns("obs", [row]), "obs")
    assert g.raw is None  # the fast way: no row was built as a plain map
    assert g.message == _alone("obs", row)[0]


@pytest.mark.parametrize("change, reason", [
    ({"t_s": math.nan}, "t_s"),
    ({"rssi_dbm": (-60.0, 21.0)}, "rssi_dbm.1"),
    ({"counts": (1, 0)}, "counts.1"),
    ({"range_m": (1.0, 0.0)}, "range_m.1"),
    ({"anchor_ids": ("a1", "a1")}, "duplicate anchor 'a1'"),
    ({"anchor_ids": ("a1", "a/2")}, "invalid id 'a/2' at index 1"),
    ({"target_id": "bad*id"}, "target_id"),
])
def test_one_bad_row_is_refused_with_its_reason_and_the_others_kept(change, reason):
    good = {"target_id": "t0", "t_s": 1.0, "anchor_ids": ("a1", "a2"), "rssi_dbm": (-60.0, -61.0),
            "counts": (1, 1), "range_m": (1.0, 2.0), "source_ids": ("t0",)}
    bad = {**good, "target_id": "t1", **change}
    got = decode_columns(_columns("obs", [good, bad, {**good, "target_id": "t2"}]), "obs")
    assert [g.message.target_id for g in (got[0], got[2])] == ["t0", "t2"]
    assert got[1].message is None and got[1].error.reason_code == "schema" and reason in got[1].error.detail


@pytest.mark.parametrize("extra, match", [
    ({"n_readings": np.array([3], "<u4").tobytes()}, "anchor_ids"),  # rows of 3 readings, 2 anchor ids
    ({"rssi_dbm": np.array([-60.0], "<f8").tobytes()}, "rssi_dbm: 8 bytes"),
    ({"t_s": b"\x00" * 7}, "t_s: 7 bytes"),
    ({"kind": "los"}, "los_curves"),  # a los bundle without its curves
    ({"los_curves": b"\x00\x00"}, "belong to los"),
    ({"target_ids": []}, "target_ids"),
    ({"extra": 1}, "extra"),
])
def test_columns_that_do_not_fit_together_refuse_the_bundle(extra, match):
    row = {"target_id": "t0", "t_s": 1.0, "anchor_ids": ("a1", "a2"), "rssi_dbm": (-60.0, -61.0),
           "counts": (1, 1), "range_m": (1.0, 2.0), "source_ids": ()}
    with pytest.raises(DecodeError, match=match) as exc:
        decode_columns(_columns("obs", [row], **extra))
    assert exc.value.reason_code == "schema"


def test_a_bundle_of_one_kind_on_the_other_kinds_key_is_refused():
    inc = Incoming(KEYS.bundle("los", "c1"), encode_columns([_obs("t0"), _obs("t1")]), codec.ENCODING_MSGPACK, 0.0)
    items, bad = unbundle([inc], KEYS)
    assert items == [] and bad[0][1].reason_code == "schema" and "a bundle of obs on a los key" in bad[0][1].detail


def test_trusted_needs_every_field_and_no_other():
    fields = dict(_obs("t0").__dict__)
    assert trusted(Observations, dict(fields)) == _obs("t0")
    with pytest.raises(TypeError, match="fields"):
        trusted(Observations, {k: v for k, v in fields.items() if k != "source_ids"})
    with pytest.raises(TypeError, match="fields"):
        trusted(Observations, {**fields, "los_curves": b""})


# --------------------------------------------------------------------------- handlers


def _site_and_model():
    return load_site(bundled("site")), LosModel.load(bundled("model"))


def test_the_classifier_keeps_the_good_rows_of_a_bundle_and_counts_each_bad_one():
    from blepos.runtime.classifier import ClassifierHandler

    site, model = _site_and_model()
    keys = Keys(site.site_id)
    ids = site.anchor_ids()
    good = [{"target_id": f"t{i}", "t_s": 1.0 + i, "anchor_ids": tuple(ids[:3]), "rssi_dbm": (-60.0, -70.0, -80.0),
             "counts": (1, 1, 1), "range_m": (1.0, 2.0, 3.0), "source_ids": (f"t{i}",)} for i in range(5)]
    rows = good[:2] + [{**good[2], "rssi_dbm": (-60.0, math.inf, -80.0)}] + good[3:]
    h = ClassifierHandler(model, site, keys)
    inc = Incoming(keys.bundle("obs", "ingest1"), _columns("obs", rows), codec.ENCODING_MSGPACK, 0.0)
    out = h.handle(unbundle([inc], keys)[0], 0.0)
    los = [o.message for o in out if isinstance(o.message, LosObservations)]
    assert [m.target_id for m in los] == ["t0", "t1", "t3", "t4"]
    errors = [o.message for o in out if o.message.key_kind == "errors"]
    assert len(errors) == 1 and errors[0].reason_code == "schema" and "rssi_dbm.1" in errors[0].detail
    assert errors[0].key == keys.obs("t2")
    assert h.counters()["obs_received"] == 5 == len(los) + h.counters()["rejected"]
    # the los it made are what the localizer accepts: through a bundle of columns, and one alone
    puts = plan_puts(out, keys, "classifier1", 256)
    rows_back = [r for k, p, _ in puts if k == keys.bundle("los", "classifier1")
                 for r in decode_columns(p, "los", fast=False)]
    assert [r.message for r in rows_back] == los
    assert codec.decode(LosObservations, codec.encode(los[0])) == los[0]


def test_the_localizer_filters_the_good_rows_of_a_los_bundle_and_rejects_the_bad_one():
    from blepos.runtime.localizer import LocalizerHandler, LocalizerSettings

    site, _ = _site_and_model()
    keys = Keys(site.site_id)
    ids = site.anchor_ids()
    curve = np.full((3, GRID.n), 0.9)
    good = [LosObservations.from_observations(
        Observations(target_id=f"t{i}", t_s=1.0, anchor_ids=tuple(ids[:3]), rssi_dbm=(-60.0, -70.0, -80.0),
                     counts=(1, 1, 1), range_m=(1.0, 2.0, 3.0), source_ids=(f"t{i}",)), curve, GRID, "v1")
        for i in range(3)]
    rows = [{k: v for k, v in m.__dict__.items() if k not in ("schema_version", "distance_grid", "model_version")}
            for m in good]
    rows[1] = {**rows[1], "target_id": "t/1"}  # no key chunk: rejected on the bundle's key
    h = LocalizerHandler(site, keys, LocalizerSettings(seed=1))
    inc = Incoming(keys.bundle("los", "classifier1"), _columns("los", rows), codec.ENCODING_MSGPACK, 0.0)
    items, bad = unbundle([inc], keys)
    assert bad == [] and [i.key for i in items] == [keys.los("t0"), inc.key, keys.los("t2")]
    assert decode_incoming(LosObservations, items[0]) == good[0]
    with pytest.raises(DecodeError, match="target_id"):
        decode_incoming(LosObservations, items[1])
    out = h.handle(items, 0.0)
    poses = sorted(o.message.target_id for o in out if o.message.key_kind == "pose")
    errors = [o.message for o in out if o.message.key_kind == "errors"]
    assert poses == ["t0", "t2"]
    assert len(errors) == 1 and errors[0].key == inc.key and "target_id" in errors[0].detail
