"""The one place that turns messages into bytes and back.

Wire format: msgpack of ``model.model_dump(mode="json")`` (maps with string
keys, arrays, UTF-8 strings, floats, ints, bools, nil), published with the
Zenoh encoding ``application/msgpack``. JSON (``application/json``) is accepted
too, so a phone can publish scans as plain JSON.

Telling the two apart (:func:`detect_format`): the encoding string, as
``str(sample.encoding)`` gives it (parameters after ``;`` are ignored):
``application/json`` and ``text/json`` mean JSON; ``application/msgpack`` and
``application/x-msgpack`` mean msgpack. Any other or no encoding (Zenoh's
default ``zenoh/bytes``, say) is sniffed: a payload whose first non-blank byte
is ``{`` is JSON, anything else msgpack. The sniff is unambiguous for valid
messages: every message is a map, a msgpack map starts with a byte in
0x80-0x8F, 0xDE or 0xDF, while ``{`` (0x7B) and blanks are msgpack integers.

Decoding is strict and bounded. Payloads above ``max_bytes`` are refused before
parsing; msgpack is unpacked with ``raw=False``, ``strict_map_key=True``, no
extension types and container/string limits no larger than the payload;
validation runs in pydantic strict mode (no string-to-number coercion; an int
is accepted where a float is expected). Every failure raises
:class:`DecodeError` with a reason code: ``too_large``, ``malformed`` (bytes
that are not msgpack/JSON) or ``schema`` (decodes, but is not the message).

Bundles (the obs or los of several targets in one put) travel as columns,
:class:`~blepos.wire.schemas.Columns`: :func:`encode_columns` writes one,
:class:`ColumnRows` checks its columns with numpy and builds each row's
message when it is read, refusing a bad row with the reason pydantic gives
that message alone (:func:`decode_columns` reads them all).
"""

from __future__ import annotations

import json
import math
import threading
from functools import lru_cache
from typing import Any, Literal, NamedTuple, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, TypeAdapter, ValidationError

from blepos.core.pathloss import PathLoss
from blepos.wire.keys import valid_chunk, valid_chunks

from blepos.wire.schemas import (
    CURVE_LEVELS,
    MAX_READINGS,
    Bundle,
    RSSI_MAX_DBM,
    RSSI_MIN_DBM,
    Columns,
    LosObservations,
    Observations,
    ScanReading,
    ScanReport,
    trusted,
)

__all__ = [
    "DEFAULT_MAX_BYTES",
    "ENCODING_JSON",
    "ENCODING_MSGPACK",
    "ColumnRow",
    "ColumnRows",
    "DecodeError",
    "RejectedReading",
    "decode",
    "decode_columns",
    "decode_scan_partial",
    "detect_format",
    "encode",
    "encode_columns",
    "encode_plain",
    "read_bundle",
    "format_validation_error",
]

ENCODING_MSGPACK = "application/msgpack"
ENCODING_JSON = "application/json"
_JSON_ENCODINGS = frozenset({"application/json", "text/json"})
_MSGPACK_ENCODINGS = frozenset({"application/msgpack", "application/x-msgpack"})

DEFAULT_MAX_BYTES = 4 * 1024 * 1024
"""Largest payload decoded by default; a 200 x 200 classifier surface is about 0.4 MB."""

_DETAIL_LEN = 500
_BOUND_ERRORS = frozenset({"greater_than", "greater_than_equal", "less_than", "less_than_equal"})

T = TypeVar("T")


class DecodeError(ValueError):
    """A payload that could not be decoded into the expected message.

    ``reason_code`` is ``"too_large"``, ``"malformed"`` or ``"schema"`` (the
    same codes an :class:`~blepos.wire.schemas.ErrorReport` carries); ``detail`` is
    a short human-readable explanation (at most 500 characters).
    """

    def __init__(self, reason_code: str, detail: str) -> None:
        self.reason_code = reason_code
        self.detail = detail if len(detail) <= _DETAIL_LEN else detail[: _DETAIL_LEN - 3] + "..."
        super().__init__(f"{reason_code}: {self.detail}")


class RejectedReading(NamedTuple):
    """A reading dropped by :func:`decode_scan_partial`: its index in the scan, why, and its id if readable."""

    index: int
    reason_code: str
    detail: str
    id: str | None


@lru_cache(maxsize=None)
def _adapter(tp: Any) -> TypeAdapter:
    return TypeAdapter(tp)


def _as_bytes(payload: Any) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes, without importing zenoh
    if callable(to_bytes):
        return to_bytes()
    raise DecodeError("malformed", f"payload must be bytes, got {type(payload).__name__}")


def _short(value: Any, n: int = 40) -> str:
    r = repr(value)
    return r if len(r) <= n else r[: n - 3] + "..."


def format_validation_error(err: ValidationError, max_errors: int = 5) -> str:
    """``"readings.0.rssi_dbm: Input should be ... (got 50.0); ..."`` for the first errors."""
    parts = []
    for e in err.errors()[:max_errors]:
        loc = ".".join(str(x) for x in e["loc"]) or "<root>"
        got = f" (got {_short(e['input'])})" if e["type"] not in ("missing", "json_invalid", "value_error") else ""
        parts.append(f"{loc}: {e['msg']}{got}")
    more = err.error_count() - max_errors
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)


def _is_json_error(err: ValidationError) -> bool:
    return any(e["type"] in ("json_invalid", "json_type") for e in err.errors())


def _mime(encoding: Any) -> str:
    return str(encoding).split(";", 1)[0].strip().lower() if encoding else ""


def detect_format(payload: bytes, encoding: str | None = None) -> Literal["json", "msgpack"]:
    """Which parser a payload needs, from its encoding string or, failing that, its first byte."""
    mime = _mime(encoding)
    if mime in _JSON_ENCODINGS:
        return "json"
    if mime in _MSGPACK_ENCODINGS:
        return "msgpack"
    return "json" if payload.lstrip(b" \t\r\n")[:1] == b"{" else "msgpack"


@lru_cache(maxsize=None)
def _plain(cls: type[BaseModel]) -> bool:
    """Whether ``model_dump(mode="python")`` of ``cls`` is its field values as they are: no custom or
    computed serialisation and no extra fields. Then the values themselves can be packed: the same
    bytes, without the cost of building the dump."""
    dec = cls.__pydantic_decorators__
    return (not dec.field_serializers and not dec.model_serializers and not cls.model_computed_fields
            and cls.model_config.get("extra") != "allow")


_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's msgpack packer (``packb`` builds a new one per call, a good part of a small
    message's encoding; one per thread, for query replies are encoded on Zenoh's threads while the
    worker encodes too)."""
    p = getattr(_local, "packer", None)
    if p is None:
        p = _local.packer = msgpack.Packer(use_bin_type=True, default=_fields)
    return p


def _fields(obj: Any) -> Any:
    """msgpack's hook for what it cannot pack itself: a nested model or path-loss model, as its dump would give
    it."""
    if isinstance(obj, BaseModel):
        return obj.__dict__ if _plain(type(obj)) else obj.model_dump(mode="python")
    if isinstance(obj, PathLoss):  # a WirePathLoss field (schemas): its serializer's dict
        return obj.to_dict()
    raise TypeError(f"cannot encode a {type(obj).__name__}")


def encode(model: BaseModel, encoding: str = ENCODING_MSGPACK) -> bytes:
    """Serialise a message: msgpack by default, or JSON (UTF-8, compact) with ``ENCODING_JSON``."""
    if not isinstance(model, BaseModel):
        raise TypeError(f"encode takes a pydantic model, got {type(model).__name__}")
    mime = _mime(encoding)
    if mime in _JSON_ENCODINGS:
        return model.model_dump_json().encode("utf-8")
    if mime in _MSGPACK_ENCODINGS:
        # python mode: bytes fields (the los curves) stay bytes and travel as msgpack bin; JSON mode
        # would have made them base64 text, a third larger and decoded once more
        packer = _packer()
        return packer.pack(model.__dict__ if _plain(type(model)) else model.model_dump(mode="python"))
    raise ValueError(f"unknown encoding {encoding!r}; use {ENCODING_MSGPACK!r} or {ENCODING_JSON!r}")


def encode_plain(obj: Any) -> bytes:
    """msgpack of plain values (maps, tuples, strings, numbers, bytes), as a message's fields travel."""
    return _packer().pack(obj)


def _unpack(data: bytes) -> Any:
    n = len(data)
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=False,  # arrays -> tuples, as strict validation of tuple fields wants
            max_str_len=n,
            max_bin_len=n,
            max_array_len=n,
            max_map_len=n,
            max_ext_len=0,  # no extension types (timestamps included)
        )
    except Exception as exc:  # msgpack raises ValueError subclasses, StackError, TypeError
        raise DecodeError("malformed", f"not valid msgpack: {type(exc).__name__}: {exc}") from exc


def _load(data: bytes, fmt: str) -> Any:
    """Parse to plain Python objects (dict/list/...) for partial validation."""
    if fmt == "msgpack":
        return _unpack(data)
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise DecodeError("malformed", f"not valid JSON: {exc}") from exc


def _check_size(data: bytes, max_bytes: int) -> None:
    if len(data) > max_bytes:
        raise DecodeError("too_large", f"payload of {len(data)} bytes exceeds the limit of {max_bytes}")


def decode(
    tp: type[T],
    payload: Any,
    encoding: str | None = None,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> T:
    """Decode ``payload`` (bytes, or a zenoh ZBytes) into ``tp`` (a message class or any pydantic type).

    ``encoding`` is ``str(sample.encoding)`` or None (then the payload is sniffed).
    Raises :class:`DecodeError` on any failure.
    """
    data = _as_bytes(payload)
    _check_size(data, max_bytes)
    adapter = _adapter(tp)
    if detect_format(data, encoding) == "json":
        try:
            return adapter.validate_json(data, strict=True)
        except ValidationError as exc:
            code = "malformed" if _is_json_error(exc) else "schema"
            raise DecodeError(code, format_validation_error(exc)) from exc
        except RecursionError as exc:
            raise DecodeError("malformed", "JSON nested too deeply") from exc
    obj = _unpack(data)
    try:
        return adapter.validate_python(obj, strict=True)
    except ValidationError as exc:
        raise DecodeError("schema", format_validation_error(exc)) from exc


def _to_tuples(obj: Any) -> Any:
    if isinstance(obj, list):
        return tuple(_to_tuples(x) for x in obj)
    if isinstance(obj, dict):
        return {k: _to_tuples(v) for k, v in obj.items()}
    return obj


def peek_t_s(payload: Any, encoding: str | None = None, *, max_bytes: int = DEFAULT_MAX_BYTES) -> float | None:
    """The ``t_s`` of a msgpack message without validating the rest (finite and >= 0), or None when
    it cannot be read that cheaply (JSON, too large, not a map, no such number): then decode it.

    For a consumer that often drops a message by its time alone (the localizer's obs twins of los it
    already filtered); whatever it keeps it must still :func:`decode`.
    """
    data = payload if isinstance(payload, bytes) else None
    if data is None or len(data) > max_bytes or detect_format(data, encoding) != "msgpack":
        return None
    try:
        obj = _unpack(data)
    except DecodeError:  # let decode() name it
        return None
    t = obj.get("t_s") if isinstance(obj, dict) else None
    if type(t) not in (float, int) or not (0.0 <= t < math.inf):
        return None
    return float(t)


def decode_scan_partial(
    payload: Any,
    encoding: str | None = None,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> tuple[ScanReport, tuple[RejectedReading, ...]]:
    """Decode a scan, keeping its valid readings and listing the invalid ones.

    For ingest, whose valid readings must never be lost to one bad reading in
    the same scan. Readings are validated one by one (reason ``out_of_range``
    when only a bound is violated, e.g. RSSI above 20 dBm; ``schema``
    otherwise); the rest of the scan must be valid, or :class:`DecodeError`
    is raised as in :func:`decode`.
    """
    data = _as_bytes(payload)
    _check_size(data, max_bytes)
    fmt = detect_format(data, encoding)
    obj = _unpack(data) if fmt == "msgpack" else _to_tuples(_load(data, fmt))
    if not isinstance(obj, dict):
        raise DecodeError("schema", f"<root>: a scan must be a map/object (got {type(obj).__name__})")
    raw = obj.get("readings", ())
    rejected: list[RejectedReading] = []
    if isinstance(raw, tuple) and len(raw) > MAX_READINGS:
        # before validating 10^5 readings one by one only to refuse the scan
        raise DecodeError("too_large", f"readings: {len(raw)} readings in one scan, at most {MAX_READINGS}; "
                                       "split the batch into several scans")
    scans = _adapter(ScanReport)
    # the common case first: the whole scan is valid, one validation (cheaper than reading by reading)
    try:
        return scans.validate_python(obj, strict=True), ()
    except ValidationError:
        pass  # some part is invalid: the readings one by one, then the rest
    if isinstance(raw, tuple):
        good = []
        reading = _adapter(ScanReading)
        for i, r in enumerate(raw):
            try:
                good.append(reading.validate_python(r, strict=True))
            except ValidationError as exc:
                types = {e["type"] for e in exc.errors()}
                code = "out_of_range" if types <= _BOUND_ERRORS else "schema"
                rid = r.get("id") if isinstance(r, dict) and isinstance(r.get("id"), str) else None
                detail = f"readings.{i}: " + format_validation_error(exc)
                rejected.append(RejectedReading(i, code, detail, rid))
        obj = {**obj, "readings": tuple(good)}
    try:
        scan = scans.validate_python(obj, strict=True)
    except ValidationError as exc:
        raise DecodeError("schema", format_validation_error(exc)) from exc
    return scan, tuple(rejected)


# --------------------------------------------------------------------------- columns (bundles)

_COLUMN_TYPES = {"obs": Observations, "los": LosObservations}


def encode_columns(messages: list) -> bytes:
    """Several Observations (or LosObservations, all on one ``distance_grid`` and ``model_version``)
    as one :class:`~blepos.wire.schemas.Columns` bundle, msgpack. Each message's values as they are: the
    receiver gives back equal messages (:func:`decode_columns`)."""
    if not messages:
        raise ValueError("encode_columns takes at least one message")
    kind = messages[0].key_kind
    cls = _COLUMN_TYPES.get(kind)
    if cls is None or any(type(m) is not cls for m in messages):
        raise TypeError(f"encode_columns takes messages of one type, Observations or LosObservations; "
                        f"got {sorted({type(m).__name__ for m in messages})}")
    d = [m.__dict__ for m in messages]
    cols: dict[str, Any] = {
        "schema_version": 1, "kind": kind,
        "target_ids": [x["target_id"] for x in d],
        "t_s": np.array([x["t_s"] for x in d], "<f8").tobytes(),
        "n_readings": np.array([len(x["anchor_ids"]) for x in d], "<u4").tobytes(),
        "n_sources": np.array([len(x["source_ids"]) for x in d], "<u4").tobytes(),
        "anchor_ids": [a for x in d for a in x["anchor_ids"]],
        "rssi_dbm": np.array([v for x in d for v in x["rssi_dbm"]], "<f8").tobytes(),
        "counts": np.array([v for x in d for v in x["counts"]], "<i8").tobytes(),
        "range_m": np.array([v for x in d for v in x["range_m"]], "<f8").tobytes(),
        "source_ids": [a for x in d for a in x["source_ids"]],
    }
    if kind == "los":
        grid, version = d[0]["distance_grid"], d[0]["model_version"]
        if any((x["distance_grid"] is not grid and x["distance_grid"] != grid) or x["model_version"] != version
               for x in d):
            raise ValueError("the los of one Columns bundle share one distance_grid and model_version")
        cols.update(los_curves=b"".join(x["los_curves"] for x in d), distance_grid=grid.__dict__,
                    model_version=version)
    return _packer().pack(cols)


class ColumnRow(NamedTuple):
    """One row of a :class:`~blepos.wire.schemas.Columns` bundle: the message, or why it is not one.

    ``target_id`` as the bundle gave it (any type, for the rejection's key); ``message`` the
    validated message or None; ``error`` the :class:`DecodeError` when it is None; ``raw`` the
    row as the plain map its message would be made of (only for a row that went the slow way)."""

    target_id: Any
    message: Any
    error: DecodeError | None
    raw: dict | None


@lru_cache(maxsize=4096)
def _distinct_ids(ids: tuple[str, ...]) -> bool:
    """Every id a valid chunk, none twice: a row's anchors (the same few sets again and again)."""
    return valid_chunks(ids) and len(set(ids)) == len(ids)


def _column(b: bytes, dtype: str, n: int, name: str) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    if len(b) != n * size:
        raise DecodeError("schema", f"column {name}: {len(b)} bytes for {n} values of {size}")
    return np.frombuffer(b, dtype)


def decode_columns(payload: Any, kind: str | None = None, *, max_bytes: int = DEFAULT_MAX_BYTES,
                   fast: bool = True) -> list[ColumnRow]:
    """The rows of a :class:`~blepos.wire.schemas.Columns` bundle, each validated as its own message.

    A bundle whose columns do not fit together (lengths, a kind other than ``kind``) raises
    :class:`DecodeError`; a row that is not a valid message comes back with its error, and the
    others are kept. Each column is checked in one numpy call; when anything fails there (or with
    ``fast=False``) a row is built as a plain map and validated by pydantic as the message alone
    would be, so a row is accepted or refused, with the same reason, either way.
    """
    data = _as_bytes(payload)
    _check_size(data, max_bytes)
    rows = ColumnRows(_unpack(data), kind, fast)
    return [rows.row(i) for i in range(len(rows))]


def read_bundle(payload: Any, kind: str | None = None, *,
                max_bytes: int = DEFAULT_MAX_BYTES) -> ColumnRows | list[tuple[str, bytes]]:
    """A bundle of either form: a :class:`~blepos.wire.schemas.Columns` bundle, its columns checked and its
    rows built when asked (:class:`ColumnRows`), or the ``(target id, message bytes)`` items of a
    :class:`~blepos.wire.schemas.Bundle` (the form blepos 0.2 wrote). Raises :class:`DecodeError`."""
    data = _as_bytes(payload)
    _check_size(data, max_bytes)
    obj = _unpack(data)
    if isinstance(obj, dict) and "items" in obj:
        try:
            return list(_adapter(Bundle).validate_python(obj, strict=True).items)
        except ValidationError as exc:
            raise DecodeError("schema", format_validation_error(exc)) from exc
    return ColumnRows(obj, kind, True)


class ColumnRows:
    """The rows of one :class:`~blepos.wire.schemas.Columns` bundle: its columns checked together at once
    (raises :class:`DecodeError` when they do not fit), each row's message built when asked
    (:meth:`row`), so a receiver that skips a row (another localizer's target, an obs twin it
    does not need) pays little for it."""

    def __init__(self, obj: Any, kind: str | None = None, fast: bool = True) -> None:
        try:
            c = _adapter(Columns).validate_python(obj, strict=True)
        except ValidationError as exc:
            raise DecodeError("schema", format_validation_error(exc)) from exc
        if kind is not None and c.kind != kind:
            raise DecodeError("schema", f"a bundle of {c.kind} on a {kind} key")
        los = c.kind == "los"
        T = len(c.target_ids)
        t_s = _column(c.t_s, "<f8", T, "t_s")
        nk = _column(c.n_readings, "<u4", T, "n_readings").astype(np.int64)
        ns = _column(c.n_sources, "<u4", T, "n_sources").astype(np.int64)
        K, S = int(nk.sum()), int(ns.sum())
        if len(c.anchor_ids) != K or len(c.source_ids) != S:
            raise DecodeError("schema", f"{len(c.anchor_ids)} anchor_ids and {len(c.source_ids)} source_ids "
                                        f"for rows of {K} readings and {S} sources")
        rssi = _column(c.rssi_dbm, "<f8", K, "rssi_dbm")
        counts = _column(c.counts, "<i8", K, "counts")
        rng = _column(c.range_m, "<f8", K, "range_m")
        self.n = 0
        if los:
            if c.los_curves is None or c.distance_grid is None or c.model_version is None:
                raise DecodeError("schema", "a bundle of los needs los_curves, distance_grid and model_version")
            self.n = c.distance_grid.n
            if len(c.los_curves) != 2 * K * self.n:
                raise DecodeError("schema", f"los_curves of {len(c.los_curves)} bytes for {K} curves of {self.n}")
        elif c.los_curves is not None or c.distance_grid is not None or c.model_version is not None:
            raise DecodeError("schema", "los_curves, distance_grid and model_version belong to los bundles")
        self.c, self.los, self.cls = c, los, _COLUMN_TYPES[c.kind]
        self._curves: dict[Any, np.ndarray] = {}  # dtype -> every row's curves (see curves)
        self.target_ids = c.target_ids
        self.ends = [0, *np.cumsum(nk).tolist()]
        self.s_ends = [0, *np.cumsum(ns).tolist()]
        self.t_s = t_s.tolist()
        self.cols = (rssi.tolist(), counts.tolist(), rng.tolist())
        # the columns hold the schema's bounds (NaN fails every comparison): rows need only their ids checked
        self.ok = fast and bool(
            np.all(np.isfinite(t_s) & (t_s >= 0.0)) and np.all(nk <= MAX_READINGS) and np.all(ns <= MAX_READINGS)
            and np.all((rssi >= RSSI_MIN_DBM) & (rssi <= RSSI_MAX_DBM)) and np.all(counts >= 1)
            and np.all(np.isfinite(rng) & (rng > 0.0))) and (not los or valid_chunk(c.model_version))

    def __len__(self) -> int:
        return len(self.target_ids)

    def curves(self, i: int, dtype: Any = np.float64) -> np.ndarray | None:
        """Row ``i``'s LOS curves as p(LOS), (K, n), what its ``curves_array(dtype)`` gives, read-only:
        a view of the whole bundle's, converted once (None for obs)."""
        if not self.los:
            return None
        arr = self._curves.get(dtype)
        if arr is None:
            q = np.frombuffer(self.c.los_curves, "<u2").reshape(-1, self.n)
            arr = self._curves[dtype] = np.multiply(q, 1.0 / CURVE_LEVELS, dtype=dtype)
            arr.flags.writeable = False
        return arr[self.ends[i]:self.ends[i + 1]]

    def t_s_of(self, i: int) -> float | None:
        """Row ``i``'s ``t_s`` without building it, when it is a valid time; else None."""
        t = self.t_s[i]
        return t if 0.0 <= t < math.inf else None

    def row(self, i: int) -> ColumnRow:
        """Row ``i`` as its message, or the reason it is none."""
        c, lo, hi = self.c, self.ends[i], self.ends[i + 1]
        r_l, c_l, z_l = self.cols
        tid, a, src = c.target_ids[i], c.anchor_ids[lo:hi], c.source_ids[self.s_ends[i]:self.s_ends[i + 1]]
        fields = {"schema_version": 1, "target_id": tid, "t_s": self.t_s[i], "anchor_ids": a,
                  "rssi_dbm": tuple(r_l[lo:hi]), "counts": tuple(c_l[lo:hi]), "range_m": tuple(z_l[lo:hi]),
                  "source_ids": src}
        if self.los:
            n = self.n
            fields["los_curves"] = c.los_curves[2 * lo * n:2 * hi * n]
            fields["distance_grid"] = c.distance_grid
            fields["model_version"] = c.model_version
        if self.ok and valid_chunk(tid) and _distinct_ids(a) and valid_chunks(src):
            return ColumnRow(tid, trusted(self.cls, fields), None, None)
        raw = {**fields, "distance_grid": c.distance_grid.__dict__} if self.los else fields
        try:
            return ColumnRow(tid, _adapter(self.cls).validate_python(raw, strict=True), None, raw)
        except ValidationError as exc:
            return ColumnRow(tid, None, DecodeError("schema", format_validation_error(exc)), raw)
