"""The wire contract: one frozen, versioned pydantic model per message.

Every message has ``schema_version`` (now 1), forbids unknown fields, carries
units in its field names and rejects non-finite numbers. Ids are
:data:`~blepos.wire.keys.KeyChunk` so they can always be put in a key. The key a
message travels on is named beside it: ``msg.key_expr(keys)`` for publishing,
``Model.key_all(keys)`` for subscribing (see :mod:`blepos.wire.keys`).

Only :mod:`blepos.wire.codec` turns these models into bytes and back.

Which id is which (docs/architecture.md, "Words"): in *receiver* mode the target is
a phone/robot that hears beacons, so a scan's ``source_id`` is the target and
each reading's ``id`` is an anchor (beacon). In *gateway* mode the anchors are
fixed gateways that hear tags, so ``source_id`` is an anchor (gateway) and each
reading's ``id`` is a target (tag). From ``obs`` on, messages are per target
and readings always name the anchor.
"""

from __future__ import annotations

import functools
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, GetCoreSchemaHandler, GetPydanticSchema, ValidationError,
                      ValidationInfo, field_validator, model_validator)
from pydantic_core import PydanticCustomError, core_schema

from blepos.core.pathloss import PathLoss
from blepos.wire.keys import KeyChunk, KeyChunks, Keys

__all__ = [
    "CURVE_LEVELS",
    "HEALTH_STATUSES",
    "MAX_READINGS",
    "REASON_CODES",
    "RSSI_MAX_DBM",
    "RSSI_MIN_DBM",
    "UNCLASSIFIED",
    "MAX_BUNDLE_ITEMS",
    "BeaconHealth",
    "Bundle",
    "CalibBatch",
    "CalibReading",
    "ClassifierModelInfo",
    "SelfCalEstimate",
    "Columns",
    "DistanceGrid",
    "ErrorReport",
    "ServiceStats",
    "GpHyperparameters",
    "KeyChunk",
    "LosObservations",
    "Message",
    "ObsReading",
    "Observations",
    "WirePathLoss",
    "PoseEstimate",
    "RssiGrid",
    "ScanReading",
    "ScanReport",
    "TruthPosition",
    "quantise_curves",
    "trusted",
]

RSSI_MIN_DBM = -127.0
RSSI_MAX_DBM = 20.0
MAX_READINGS = 4096
MAX_GRID_N = 1024
MAX_CALIB_READINGS = 65536
MAX_DETAIL_LEN = 500
MAX_KEY_LEN = 1024
MAX_BUNDLE_ITEMS = 4096

UNCLASSIFIED = "unclassified"
"""``PoseEstimate.classifier_version`` when the localizer fell back to plain obs."""

REASON_CODES = (
    "malformed",  # bytes that are not msgpack/JSON
    "schema",  # decodes, but violates the schema (types, bounds, extra fields)
    "too_large",  # payload above the size limit
    "unknown_anchor",  # id not in the site file
    "unknown_target",  # tag not in a gateway site's allowlist
    "out_of_range",  # a value outside its bounds (one reading of a salvaged scan)
    "duplicate",  # same (source, seq) seen again
    "wrong_site",  # site_id differs from the service's site
    "stale",  # too old for the re-ordering window
    "internal",  # the service failed on valid input (a bug)
)
"""Reason codes in use; ``ErrorReport.reason_code`` accepts any ``[a-z][a-z0-9_]*`` up to 32."""

RssiDbm = Annotated[
    float,
    Field(ge=RSSI_MIN_DBM, le=RSSI_MAX_DBM, description="received signal strength, dBm, in [-127, 20]"),
]
TimeS = Annotated[float, Field(ge=0.0, description="time, s (unix epoch or session epoch, one clock per site)")]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Version = Annotated[KeyChunk, Field(description="model version label (a key chunk)")]


M = TypeVar("M", bound=BaseModel)


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Message(_Frozen):
    """Base of every top-level message: ``schema_version`` and the key it travels on."""

    schema_version: Literal[1] = 1
    key_kind: ClassVar[str] = ""

    def key_id(self) -> tuple[str, ...]:
        """The chunk(s) after the kind in this message's key."""
        raise NotImplementedError

    def key_expr(self, keys: Keys) -> str:
        """The concrete key to publish this message on."""
        return keys.key(self.key_kind, *self.key_id())

    @classmethod
    def key_all(cls, keys: Keys) -> str:
        """The ``**`` key expression that subscribes to every message of this type."""
        return keys.all(cls.key_kind)


# --------------------------------------------------------------------------- scan


class ScanReading(_Frozen):
    """One heard device: its id and RSSI."""

    id: KeyChunk = Field(description="heard device: the beacon (receiver mode) or the tag (gateway mode)")
    rssi_dbm: RssiDbm


class ScanReport(Message):
    """What a phone or a gateway publishes on ``scan/{source}``."""

    key_kind: ClassVar[str] = "scan"

    source_id: KeyChunk = Field(description="the publishing phone/robot (receiver) or gateway")
    kind: Literal["receiver", "gateway"] = Field(
        description="receiver: source hears beacons; gateway: source (an anchor) hears tags"
    )
    t_s: TimeS
    seq: int = Field(ge=0, le=2**63 - 1, description="per-source sequence number, increasing")
    readings: tuple[ScanReading, ...] = Field(default=(), max_length=MAX_READINGS)
    site_id: KeyChunk | None = Field(default=None, description="site the source believes it is in")

    def key_id(self) -> tuple[str, ...]:
        return (self.source_id,)


# --------------------------------------------------------------------------- obs / los


class ObsReading(_Frozen):
    """One anchor's aggregate for one target over the ingest window (one row of an Observations)."""

    anchor_id: KeyChunk
    rssi_dbm: RssiDbm = Field(description="median RSSI over the window, dBm")
    count: int = Field(ge=1, description="number of raw readings aggregated")
    range_m: float = Field(gt=0.0, description="range from the path-loss model, m")


Count = Annotated[int, Field(ge=1)]
RangeM = Annotated[float, Field(gt=0.0)]
_COLUMNS = ("anchor_ids", "rssi_dbm", "counts", "range_m")
_ROW_FIELDS = ("anchor_id", "rssi_dbm", "count", "range_m")


class _PerAnchor(Message):
    """A target's aggregated readings as columns, one entry per anchor (Observations, LosObservations).

    Columns, not a map per reading: the K readings of a window travel as four arrays, which msgpack
    unpacks and pydantic checks in less than half the time of K small maps (docs/protocol.md), and
    which the classifier and the localizer use as arrays anyway. Input may still
    give ``readings`` as a list of ``{anchor_id, rssi_dbm, count, range_m}`` (the form before
    0.2, kept for old recordings and hand-written messages); it becomes the columns.
    """

    target_id: KeyChunk
    t_s: TimeS = Field(description="end of the aggregation window, s")
    anchor_ids: KeyChunks = Field(default=(), max_length=MAX_READINGS,
                                             description="anchor of each reading, each at most once")
    rssi_dbm: tuple[RssiDbm, ...] = Field(default=(), max_length=MAX_READINGS,
                                          description="median RSSI over the window, dBm, per anchor")
    counts: tuple[Count, ...] = Field(default=(), max_length=MAX_READINGS,
                                      description="number of raw readings aggregated, per anchor")
    range_m: tuple[RangeM, ...] = Field(default=(), max_length=MAX_READINGS,
                                        description="range from the path-loss model, m, per anchor")
    source_ids: KeyChunks = Field(default=(), max_length=MAX_READINGS)

    @model_validator(mode="before")
    @classmethod
    def _rows_in(cls, data: Any, info: ValidationInfo) -> Any:
        if not isinstance(data, dict):
            return data
        if info.mode == "json":
            # a before-validator hands the fields on as Python input, where strict mode wants tuples
            data = {k: tuple(v) if type(v) is list else v for k, v in data.items()}
        if "readings" not in data:
            return data
        clash = [c for c in _COLUMNS if c in data]
        if clash:
            raise ValueError(f"give the readings either as rows (readings) or as columns ({', '.join(clash)}), "
                             "not both")
        rows = data["readings"]
        if not isinstance(rows, (list, tuple)):
            raise ValueError(f"readings: a list of readings (got {type(rows).__name__})")
        if len(rows) > MAX_READINGS:
            raise ValueError(f"readings: {len(rows)} readings, at most {MAX_READINGS}")
        parsed = []
        for i, r in enumerate(rows):
            try:
                parsed.append(ObsReading.model_validate(r, strict=True))
            except ValidationError as exc:
                first = exc.errors()[0]
                loc = ".".join(str(x) for x in first["loc"])
                raise ValueError(f"readings.{i}.{loc}: {first['msg']}") from None
        cols = {c: tuple(getattr(r, f) for r in parsed) for c, f in zip(_COLUMNS, _ROW_FIELDS)}
        return {**{k: v for k, v in data.items() if k != "readings"}, **cols}

    @model_validator(mode="after")
    def _columns_agree(self) -> Any:
        k = len(self.anchor_ids)
        if not len(self.rssi_dbm) == len(self.counts) == len(self.range_m) == k:
            raise ValueError(f"anchor_ids, rssi_dbm, counts and range_m must have one entry per reading: "
                             f"lengths {k}, {len(self.rssi_dbm)}, {len(self.counts)}, {len(self.range_m)}")
        if len(set(self.anchor_ids)) != k:
            seen: set[str] = set()
            for i, a in enumerate(self.anchor_ids):
                if a in seen:
                    raise ValueError(f"duplicate anchor {a!r} at anchor_ids.{i}: one entry per anchor")
                seen.add(a)
        return self

    @property
    def readings(self) -> tuple[ObsReading, ...]:
        """The readings as rows (built on each call; the services use the columns)."""
        return tuple(ObsReading.model_construct(anchor_id=a, rssi_dbm=r, count=c, range_m=z)
                     for a, r, c, z in zip(self.anchor_ids, self.rssi_dbm, self.counts, self.range_m))

    def columns(self) -> dict[str, tuple]:
        """The per-anchor columns and the sources, as keyword arguments for another message."""
        return {"target_id": self.target_id, "t_s": self.t_s, "anchor_ids": self.anchor_ids,
                "rssi_dbm": self.rssi_dbm, "counts": self.counts, "range_m": self.range_m,
                "source_ids": self.source_ids}

    def key_id(self) -> tuple[str, ...]:
        return (self.target_id,)


_new = object.__new__
_set = object.__setattr__


@functools.lru_cache(maxsize=None)
def _field_names(cls: type[BaseModel]) -> frozenset[str]:
    return frozenset(cls.model_fields)


def trusted(cls: type[M], fields: dict[str, Any]) -> M:
    """A message of ``cls`` from ``fields`` (every field, by name) without validating them, in a fifth
    of ``model_construct``'s time: for values its maker already holds to the schema (a service's own
    output from validated input). Whoever receives it validates it as any message
    (:func:`blepos.wire.codec.decode`, :func:`blepos.wire.codec.decode_columns`)."""
    names = _field_names(cls)
    if fields.keys() != names:
        raise TypeError(f"trusted {cls.__name__}: fields {sorted(fields)} are not {sorted(names)}")
    m = _new(cls)
    _set(m, "__dict__", fields)
    _set(m, "__pydantic_fields_set__", set(names))
    _set(m, "__pydantic_extra__", None)
    _set(m, "__pydantic_private__", None)
    return m


class Observations(_PerAnchor):
    """Per-target aggregated readings, published by ingest on ``obs/{target}``."""

    key_kind: ClassVar[str] = "obs"


class DistanceGrid(_Frozen):
    """Regular grid ``linspace(start_m, stop_m, n)`` of distances."""

    start_m: float = Field(ge=0.0)
    stop_m: float = Field(gt=0.0)
    n: int = Field(ge=2, le=MAX_GRID_N)

    @model_validator(mode="after")
    def _ordered(self) -> DistanceGrid:
        if not self.stop_m > self.start_m:
            raise ValueError(f"stop_m ({self.stop_m}) must be greater than start_m ({self.start_m})")
        return self

    def values(self) -> np.ndarray:
        """Grid points, m: (n,)."""
        return np.linspace(self.start_m, self.stop_m, self.n)


class RssiGrid(_Frozen):
    """Regular grid ``linspace(start_dbm, stop_dbm, n)`` of RSSI values."""

    start_dbm: float = Field(ge=RSSI_MIN_DBM, le=RSSI_MAX_DBM)
    stop_dbm: float = Field(ge=RSSI_MIN_DBM, le=RSSI_MAX_DBM)
    n: int = Field(ge=2, le=MAX_GRID_N)

    @model_validator(mode="after")
    def _ordered(self) -> RssiGrid:
        if not self.stop_dbm > self.start_dbm:
            raise ValueError(f"stop_dbm ({self.stop_dbm}) must be greater than start_dbm ({self.start_dbm})")
        return self

    def values(self) -> np.ndarray:
        """Grid points, dBm: (n,)."""
        return np.linspace(self.start_dbm, self.stop_dbm, self.n)


CURVE_LEVELS = 65535
"""LOS curves travel as p(LOS) quantised to uint16: q = round(p * 65535), at most 7.6e-6 off."""


def quantise_curves(curves: Any) -> bytes:
    """p(LOS) values (any shape, each in [0, 1]) -> little-endian uint16 bytes, row-major."""
    arr = np.asarray(curves, dtype=float)
    if arr.size and not (np.isfinite(arr).all() and arr.min() >= 0.0 and arr.max() <= 1.0):
        raise ValueError("LOS curve values must be finite and in [0, 1]")
    return np.rint(arr * CURVE_LEVELS).astype("<u2").tobytes()


class LosObservations(_PerAnchor):
    """Observations annotated by the classifier, on ``los/{target}``.

    ``los_curves`` holds, for every reading k and distance_grid point j,
    p(LOS | rssi_dbm of reading k, distance_grid[j]): the slice of the decision
    surface at that reading's RSSI, which the localizer interpolates at each
    particle's distance to anchor k. On the wire it is K x n little-endian
    uint16 (p * 65535, row-major; URL-safe base64 in JSON): 2 bytes a value against 9
    for msgpack floats, and read with one ``frombuffer`` (``curves_array``).
    Input may also give it as K lists of n numbers in [0, 1].
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, ser_json_bytes="base64")
    key_kind: ClassVar[str] = "los"

    los_curves: bytes = Field(
        default=b"", max_length=2 * MAX_READINGS * MAX_GRID_N,
        description="one curve per reading on distance_grid: uint16 p * 65535, K x n row-major little-endian "
        "(base64 in JSON; K lists of n numbers in [0, 1] accepted)")
    distance_grid: DistanceGrid
    model_version: Version

    @field_validator("los_curves", mode="before")
    @classmethod
    def _curves_in(cls, v: Any) -> Any:
        if isinstance(v, str):  # JSON: base64, the URL-safe alphabet pydantic writes, or the standard one
            import base64
            import binascii

            try:
                return base64.b64decode(v.replace("-", "+").replace("_", "/"), validate=True)
            except (binascii.Error, ValueError) as exc:
                raise ValueError(f"los_curves: not base64 ({exc})") from None
        if isinstance(v, np.ndarray):
            if v.ndim != 2:
                raise ValueError(f"los_curves as an array: (readings, distance_grid.n), got shape {v.shape}")
            v = v.tolist() if v.size == 0 else v
            if isinstance(v, np.ndarray):
                try:
                    return quantise_curves(v)
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"los_curves: {exc}") from None
        if isinstance(v, (list, tuple)):
            rows = [len(r) if isinstance(r, (list, tuple)) else -1 for r in v]
            if any(n < 0 for n in rows) or len(set(rows)) > 1:
                raise ValueError("los_curves as lists: one list of numbers per reading, all of one length")
            if len(v) > MAX_READINGS or (rows and rows[0] > MAX_GRID_N):
                raise ValueError(f"los_curves: at most {MAX_READINGS} curves of {MAX_GRID_N} values")
            try:
                return quantise_curves(v)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"los_curves: {exc}") from None
        return v

    @model_validator(mode="after")
    def _shapes(self) -> LosObservations:
        n, k = self.distance_grid.n, len(self.anchor_ids)
        if len(self.los_curves) != 2 * k * n:
            if len(self.los_curves) % (2 * n):
                raise ValueError(f"los_curves has {len(self.los_curves)} bytes: not whole curves of "
                                 f"distance_grid.n = {n} uint16 values")
            raise ValueError(f"los_curves holds {len(self.los_curves) // (2 * n)} curves for {k} readings")
        return self

    @classmethod
    def from_observations(
        cls,
        obs: Observations,
        los_curves: Any,
        distance_grid: DistanceGrid,
        model_version: str,
    ) -> LosObservations:
        """Annotate ``obs`` with ``los_curves``: array-like (K, n) in [0, 1]."""
        arr = np.asarray(los_curves, dtype=float).reshape(len(obs.anchor_ids), distance_grid.n)
        return cls(
            **obs.columns(),
            los_curves=arr,
            distance_grid=distance_grid,
            model_version=model_version,
        )

    def observations(self) -> Observations:
        """The plain Observations inside (what the fallback path would have seen)."""
        return Observations(**self.columns())

    def curves_array(self, dtype: Any = np.float64) -> np.ndarray:
        """LOS curves as an array of p(LOS): (K, n), float64 or (``dtype``) float32."""
        q = np.frombuffer(self.los_curves, dtype="<u2").reshape(len(self.anchor_ids), self.distance_grid.n)
        return np.multiply(q, 1.0 / CURVE_LEVELS, dtype=dtype)


# --------------------------------------------------------------------------- bundle


class Bundle(_Frozen):
    """Several obs (or los) of one handler call in one Zenoh put, on ``{kind}/bundle/{instance}``.

    Each item is a target id and the message's bytes exactly as they would travel alone on
    ``{kind}/{target}`` (msgpack): a receiver reads each as if it had come on that key, and may skip
    one it does not need (another localizer's target, an obs twin) without decoding it. The kind is
    the key's. A put costs the publisher, the router and each subscriber a fixed amount of CPU
    whatever it carries (docs/protocol.md, section "Bundle"). Bundles travel as msgpack only (JSON has no bytes).
    """

    schema_version: Literal[1] = 1
    items: tuple[tuple[KeyChunk, bytes], ...] = Field(
        min_length=1, max_length=MAX_BUNDLE_ITEMS,
        description="(target id, the message as published alone on {kind}/{target}) per target")


class Columns(_Frozen):
    """The obs (or los) of several targets as columns, in one Zenoh put on ``{kind}/bundle/{instance}``.

    What :class:`Bundle` carries as one message per target, this carries as arrays: row ``i`` is
    target ``target_ids[i]``, whose ``n_readings[i]`` readings come next in the per-reading
    columns and whose ``n_sources[i]`` sources come next in ``source_ids``. Numbers travel as
    little-endian binary (float64; uint32 counts of rows, int64 ``counts``), the LOS curves of
    every reading in one blob, on the one ``distance_grid`` and ``model_version`` of the bundle.
    A receiver checks each column in one numpy call instead of one message at a time
    (:func:`blepos.wire.codec.decode_columns`), and every row must hold what its message would alone
    on ``{kind}/{target}``; a row that does not is rejected with its reason, the others kept.
    Bundles travel as msgpack only (docs/protocol.md, section "Bundle").
    """

    schema_version: Literal[1] = 1
    kind: Literal["obs", "los"]
    target_ids: tuple[str, ...] = Field(min_length=1, max_length=MAX_BUNDLE_ITEMS)
    t_s: bytes = Field(description="float64 per row")
    n_readings: bytes = Field(description="uint32 per row")
    n_sources: bytes = Field(description="uint32 per row")
    anchor_ids: tuple[str, ...] = Field(max_length=MAX_BUNDLE_ITEMS * MAX_READINGS)
    rssi_dbm: bytes = Field(description="float64 per reading")
    counts: bytes = Field(description="int64 per reading")
    range_m: bytes = Field(description="float64 per reading")
    source_ids: tuple[str, ...] = Field(max_length=MAX_BUNDLE_ITEMS * MAX_READINGS)
    los_curves: bytes | None = Field(default=None, description="los: uint16 per reading and grid point")
    distance_grid: DistanceGrid | None = None
    model_version: str | None = None


# --------------------------------------------------------------------------- pose


Cov2 = tuple[tuple[float, float], tuple[float, float]]


class PoseEstimate(Message):
    """The localizer's estimate for one target, on ``pose/{target}``."""

    key_kind: ClassVar[str] = "pose"

    target_id: KeyChunk
    t_s: TimeS
    x_m: float
    y_m: float
    z_m: float | None = None
    cov_xy_m2: Cov2 = Field(description="2x2 covariance of (x, y), m^2; symmetric positive semi-definite")
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    n_eff: float = Field(ge=0.0, description="effective sample size of the particle set")
    anchors_used: KeyChunks = Field(default=(), max_length=MAX_READINGS)
    anchors_nlos: KeyChunks = Field(
        default=(), max_length=MAX_READINGS, description="anchors whose readings were judged NLOS"
    )
    classifier_version: Version = Field(description=f"model version used, or {UNCLASSIFIED!r} (obs fallback)")
    spec: KeyChunk = Field(description="the filter spec that made the pose, e.g. 'PFL+per-anchor+selfcal+tuned' "
                           "(its plain twin's for an unclassified epoch)")
    latency_ms: float | None = Field(default=None, ge=0.0, description="scan time to publish time, ms")
    room: str | None = Field(default=None, max_length=128, description="the site's room holding (x, y), if any")
    floor: str | None = Field(default=None, max_length=128, description="the site's floor id (sites with floors)")

    @field_validator("cov_xy_m2")
    @classmethod
    def _psd(cls, c: Cov2) -> Cov2:
        (a, b), (b2, d) = c
        scale = max(abs(a), abs(d), abs(b), abs(b2), 1e-300)
        if abs(b - b2) > 1e-9 * scale:
            raise ValueError(f"covariance must be symmetric, got off-diagonal {b} and {b2}")
        # PSD for a symmetric 2x2: non-negative diagonal and determinant
        if a < 0 or d < 0 or a * d - b * b2 < -1e-9 * max(a * d, b * b2, 1e-300):
            raise ValueError(f"covariance must be positive semi-definite, got {c}")
        return c

    def key_id(self) -> tuple[str, ...]:
        return (self.target_id,)

    def cov_array(self) -> np.ndarray:
        """Covariance as an array: (2, 2)."""
        return np.asarray(self.cov_xy_m2, dtype=float)


class TruthPosition(Message):
    """Where a target really is at a time, on ``truth/{target}``: a recording's ground truth replayed
    (`blepos replay`), or a waypoint a person marks while walking (`blepos mark`). Maps draw it next to
    the estimate; `blepos record` keeps it as the recording's truth."""

    key_kind: ClassVar[str] = "truth"

    target_id: KeyChunk
    t_s: TimeS
    x_m: float
    y_m: float
    z_m: float | None = None
    source: str = Field(default="", max_length=64, description="who says so, e.g. 'replay' or 'mark'")

    def key_id(self) -> tuple[str, ...]:
        return (self.target_id,)


# --------------------------------------------------------------------------- model


_TABLE_I = PathLoss()


class PathLossFields(_Frozen):
    """Log-distance path loss ``rssi = a_dbm - 10 gamma log10(d / d0_m) + N(0, sigma_db^2)`` on the wire: the
    fields and limits of :class:`blepos.core.pathloss.PathLoss` (whose defaults are Table I's, with 4.0 dB
    for sigma_db, a typical indoor BLE spread), validated here and made into one (:data:`WirePathLoss`)."""

    model_config = ConfigDict(title="PathLoss")

    a_dbm: float = Field(default=_TABLE_I.a_dbm, ge=RSSI_MIN_DBM, le=RSSI_MAX_DBM, description="RSSI at d0_m, dBm")
    gamma: float = Field(default=_TABLE_I.gamma, gt=0.0, le=10.0, description="path-loss exponent")
    d0_m: float = Field(default=_TABLE_I.d0_m, gt=0.0, description="reference distance, m")
    sigma_db: float = Field(default=_TABLE_I.sigma_db, gt=0.0, description="shadowing standard deviation, dB")


def _pathloss_input(value: Any) -> Any:
    """A PathLoss is checked by its fields (a per-anchor table, with array fields, is refused there)."""
    if isinstance(value, PathLoss):
        return value.to_dict()
    if not isinstance(value, dict):
        raise PydanticCustomError("model_type", "Input should be a valid dictionary or instance of PathLoss")
    return value


def _pathloss_schema(source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
    """A :class:`PathLoss` field: a mapping (or a PathLoss) checked as :class:`PathLossFields`, written as its
    ``to_dict``."""
    make = core_schema.no_info_after_validator_function(lambda f: PathLoss(f.a_dbm, f.gamma, f.sigma_db, f.d0_m),
                                                        handler.generate_schema(PathLossFields))
    return core_schema.no_info_before_validator_function(
        _pathloss_input, make, serialization=core_schema.plain_serializer_function_ser_schema(PathLoss.to_dict))


WirePathLoss = Annotated[PathLoss, GetPydanticSchema(_pathloss_schema)]
"""A :class:`blepos.core.pathloss.PathLoss` field of a message or a site file (one anchor's model, floats)."""


class GpHyperparameters(_Frozen):
    """GP classifier hyperparameters: constant mean, ARD lengthscales, signal std."""

    mean: float = Field(description="constant prior mean of the latent function")
    lengthscales: tuple[Annotated[float, Field(gt=0.0)], ...] = Field(
        min_length=1, max_length=8, description="one per input, in input order (rssi_dbm, distance_m)"
    )
    signal_std: float = Field(gt=0.0, description="latent signal standard deviation")


class ClassifierModelInfo(Message):
    """A trained classifier's metadata and decision surface, on ``model/classifier``.

    ``surface[i][j]`` is p(LOS | rssi_grid[i], distance_grid[j]).
    """

    key_kind: ClassVar[str] = "model"

    model_version: Version
    created_t_s: TimeS
    n_train: int = Field(ge=0, description="training points")
    hyperparameters: GpHyperparameters
    p_los: Probability = Field(
        description="threshold on p(LOS): a reading whose p(c|z,x) is not above it counts as NLOS "
        "(paper eqs. 3-4; Table I uses 0.4); chosen from the ROC at training"
    )
    auc: Probability | None = Field(default=None, description="held-out ROC AUC, when measured")
    rssi_grid: RssiGrid
    distance_grid: DistanceGrid
    surface: tuple[tuple[Probability, ...], ...] = Field(
        max_length=MAX_GRID_N, description="p(LOS) on rssi_grid x distance_grid, (rssi_grid.n, distance_grid.n)"
    )
    pathloss: WirePathLoss

    @model_validator(mode="after")
    def _shape(self) -> ClassifierModelInfo:
        if len(self.surface) != self.rssi_grid.n:
            raise ValueError(f"surface has {len(self.surface)} rows, rssi_grid.n is {self.rssi_grid.n}")
        for i, row in enumerate(self.surface):
            if len(row) != self.distance_grid.n:
                raise ValueError(f"surface.{i} has {len(row)} values, distance_grid.n is {self.distance_grid.n}")
        return self

    def key_id(self) -> tuple[str, ...]:
        return ("classifier",)

    def surface_array(self) -> np.ndarray:
        """Decision surface: (rssi_grid.n, distance_grid.n)."""
        return np.asarray(self.surface, dtype=float).reshape(self.rssi_grid.n, self.distance_grid.n)


# --------------------------------------------------------------------------- calib


class CalibReading(_Frozen):
    """One labelled reading. Give the true distance, or the true target position
    (x_m, y_m) from which the distance to the anchor follows."""

    anchor_id: KeyChunk
    rssi_dbm: RssiDbm
    t_s: TimeS | None = None
    distance_m: float | None = Field(default=None, gt=0.0, description="true anchor-target distance, m")
    x_m: float | None = Field(default=None, description="true target x, m")
    y_m: float | None = Field(default=None, description="true target y, m")
    los: bool | None = Field(default=None, description="LOS label; None: derive it from the site's walls")

    @model_validator(mode="after")
    def _has_truth(self) -> CalibReading:
        if (self.x_m is None) != (self.y_m is None):
            raise ValueError("give both x_m and y_m, or neither")
        if self.distance_m is None and self.x_m is None:
            raise ValueError("give distance_m or the true position (x_m, y_m)")
        return self


class CalibBatch(Message):
    """Labelled readings for (re)training, on ``calib/{target}``."""

    key_kind: ClassVar[str] = "calib"

    target_id: KeyChunk
    t_s: TimeS
    readings: tuple[CalibReading, ...] = Field(min_length=1, max_length=MAX_CALIB_READINGS)
    site_id: KeyChunk | None = None

    def key_id(self) -> tuple[str, ...]:
        return (self.target_id,)


# --------------------------------------------------------------------------- health

HEALTH_STATUSES = ("ok", "degraded", "silent", "drifting", "unknown")


class BeaconHealth(Message):
    """One anchor's health as the localizer sees it, on ``health/{anchor}`` (blepos.runtime.health)."""

    key_kind: ClassVar[str] = "health"

    anchor_id: KeyChunk
    t_s: TimeS = Field(description="time of the newest epoch behind these numbers, s")
    status: Literal["ok", "degraded", "silent", "drifting", "unknown"] = Field(
        description="silent: unheard where it should be heard; drifting: weaker than before at the places "
        "revisited; degraded: judged NLOS far more often than before at the places revisited; unknown: never "
        "heard nor expected")
    reasons: tuple[Annotated[str, Field(max_length=200)], ...] = Field(default=(), max_length=8)
    readings: int = Field(ge=0, description="readings seen from this anchor")
    last_seen_t_s: TimeS | None = None
    unheard_expected_s: float = Field(ge=0.0, description="unheard while the pose said it should be heard, s")
    los_rate: Probability | None = Field(default=None, description="share judged LOS (EWMA)")
    los_rate_baseline: Probability | None = None
    residual_db: float | None = Field(default=None, description="RSSI minus the predicted RSSI at the pose (EWMA), dB")
    residual_baseline_db: float | None = None
    revisit_residual_db: float | None = Field(
        default=None, description="median of (residual - the place's first residuals) at the places revisited "
        "lately, dB; None until enough places were revisited")
    revisit_los_change: float | None = Field(
        default=None, ge=-1.0, le=1.0, description="change of the LOS share at the places revisited lately")
    revisit_cells: int = Field(default=0, ge=0, description="places behind the revisit numbers")

    def key_id(self) -> tuple[str, ...]:
        return (self.anchor_id,)


class SelfCalEstimate(Message):
    """What a localizer's self-calibration (``+selfcal``, blepos.engine.selfcal) has learned of the
    building's radio from its own traffic, on ``selfcal/{instance}``: the offset of the reference power
    from the one the filter started with (the site file's, or the model's), the path-loss exponent in
    use, and each anchor's gain offset."""

    key_kind: ClassVar[str] = "selfcal"

    instance_id: KeyChunk
    t_s: TimeS = Field(description="time of the newest epoch learned from, s")
    spec: KeyChunk
    offset_db: float = Field(description="reference-power offset learned, dB (added to every anchor's a)")
    offset_sd_db: float = Field(ge=0.0, description="its posterior standard deviation, dB")
    gamma: float = Field(description="the path-loss exponent in use (the median anchor's)")
    gamma_delta: float = Field(description="its change from the exponent the filter started with")
    anchor_ids: KeyChunks = Field(max_length=MAX_READINGS)
    gains_db: tuple[float, ...] = Field(max_length=MAX_READINGS, description="each anchor's gain offset learned, dB")
    epoch_offset_sd_db: float = Field(ge=0.0, description="spread of one epoch's common offset about the "
                                      "learned one (a body, a tag's momentary power), dB")
    epochs: int = Field(ge=0, description="epochs learned from")

    @model_validator(mode="after")
    def _lengths(self) -> SelfCalEstimate:
        if len(self.gains_db) != len(self.anchor_ids):
            raise ValueError(f"{len(self.gains_db)} gains for {len(self.anchor_ids)} anchors")
        return self

    def key_id(self) -> tuple[str, ...]:
        return (self.instance_id,)


# --------------------------------------------------------------------------- errors


def _truncate(s: Any, n: int) -> Any:
    if isinstance(s, str) and len(s) > n:
        return s[: n - 3] + "..."
    return s


class ErrorReport(Message):
    """What a service rejected and why, on ``errors/{service}``.

    ``detail``, ``key`` and ``source_id`` are truncated (never rejected) when
    too long, so a report about bad input can always be built.
    """

    key_kind: ClassVar[str] = "errors"

    service: KeyChunk
    t_s: TimeS
    reason_code: str = Field(pattern=r"^[a-z][a-z0-9_]{0,31}$", description="short code, see REASON_CODES")
    detail: str = Field(default="", max_length=MAX_DETAIL_LEN)
    key: str = Field(default="", max_length=MAX_KEY_LEN, description="key expression the input came on")
    source_id: str | None = Field(default=None, max_length=MAX_KEY_LEN, description="as received; may be invalid")
    count_rejected_total: int = Field(default=0, ge=0, description="inputs this service rejected so far")

    @field_validator("detail", mode="before")
    @classmethod
    def _cut_detail(cls, v: Any) -> Any:
        return _truncate(v, MAX_DETAIL_LEN)

    @field_validator("key", "source_id", mode="before")
    @classmethod
    def _cut_key(cls, v: Any) -> Any:
        return _truncate(v, MAX_KEY_LEN)

    def key_id(self) -> tuple[str, ...]:
        return (self.service,)


CounterValue = int | float | str | bool | None | dict[str, int | float | str | None]


class ServiceStats(Message):
    """A service's counters, the reply of its ``stats/{service}/{instance}`` queryable.

    Same numbers as the service logs every ``--stats-interval-s`` and on stop:
    the runtime's (received, queue_overflow, published, ...) and the handler's
    (ingest: scans/readings received, accepted, rejected by reason, ...).
    """

    key_kind: ClassVar[str] = "stats"

    service: KeyChunk
    instance_id: KeyChunk
    t_s: TimeS
    uptime_s: float = Field(ge=0.0)
    counters: dict[str, CounterValue] = Field(default_factory=dict, max_length=256)

    def key_id(self) -> tuple[str, ...]:
        return (self.service, self.instance_id)
