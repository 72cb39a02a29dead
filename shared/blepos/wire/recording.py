"""Recordings: JSON Lines of timestamped scans with optional ground truth.

Any data set converted to this format can be replayed on the bus and scored.
One JSON object per line (UTF-8), gzip-compressed when the file starts with
the gzip magic bytes (write ``*.jsonl.gz`` to get that):

- line 1: ``{"type": "header", "format": "blepos-recording", "version": 1,
  "site_id": ..., "attribution": ..., "description": ..., "meta": {...}}``
- ``{"type": "scan", "scan": <ScanReport>}``
- ``{"type": "truth", "t_s": ..., "target_id": ..., "x_m": ..., "y_m": ..., "z_m": ...}``
- ``{"type": "calib", "calib": <CalibBatch>}``

Blank lines are ignored. Lines keep file order; scans and truth share the
clock of ``t_s``. Full description with examples: docs/formats.md.
"""

from __future__ import annotations

import gzip
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Annotated, Any, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, JsonValue

from blepos.wire.codec import ENCODING_JSON, DecodeError, decode, encode
from blepos.wire.keys import KeyChunk
from blepos.wire.schemas import CalibBatch, ScanReport

__all__ = [
    "FORMAT",
    "VERSION",
    "CalibLine",
    "Recording",
    "RecordingError",
    "RecordingHeader",
    "RecordingWriter",
    "ScanLine",
    "TruthPose",
    "TruthTrack",
    "iter_recording",
    "read_recording",
]

FORMAT = "blepos-recording"
VERSION = 1
_MAX_LINE_BYTES = 16 * 1024 * 1024
_GZIP_MAGIC = b"\x1f\x8b"


class _Line(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class RecordingHeader(_Line):
    """First line of a recording."""

    type: Literal["header"] = "header"
    format: Literal["blepos-recording"] = FORMAT
    version: Literal[1] = VERSION
    site_id: KeyChunk | None = None
    attribution: str | None = Field(default=None, description="source of the data and its licence")
    description: str | None = None
    meta: dict[str, JsonValue] = Field(default_factory=dict, description="free-form, e.g. importer settings")


class ScanLine(_Line):
    type: Literal["scan"] = "scan"
    scan: ScanReport


class TruthPose(_Line):
    """Ground-truth position of a target at a time."""

    type: Literal["truth"] = "truth"
    t_s: float = Field(ge=0.0)
    target_id: KeyChunk
    x_m: float
    y_m: float
    z_m: float | None = None


class CalibLine(_Line):
    type: Literal["calib"] = "calib"
    calib: CalibBatch


_Body = Annotated[Union[ScanLine, TruthPose, CalibLine], Field(discriminator="type")]


class RecordingError(ValueError):
    """A recording that cannot be read; the message names the file and the line."""


@dataclass(frozen=True)
class TruthTrack:
    """One target's ground truth, sorted by time: t_s (n,), x_m (n,), y_m (n,), z_m (n,) (NaN where absent)."""

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray

    def at(self, t_s) -> np.ndarray:
        """Linearly interpolated (x, y), m: t_s (...) -> (..., 2); NaN outside [t_s[0], t_s[-1]]."""
        t = np.asarray(t_s, dtype=float)
        x = np.interp(t, self.t_s, self.x_m)
        y = np.interp(t, self.t_s, self.y_m)
        out = np.stack([x, y], axis=-1)
        outside = (t < self.t_s[0]) | (t > self.t_s[-1])
        out[outside] = np.nan
        return out

    def z_at(self, t_s) -> np.ndarray:
        """Linearly interpolated height z, m: t_s (...) -> (...); NaN outside the span or where z is absent."""
        t = np.asarray(t_s, dtype=float)
        out = np.interp(t, self.t_s, self.z_m)
        return np.where((t < self.t_s[0]) | (t > self.t_s[-1]), np.nan, out)


@dataclass(frozen=True)
class Recording:
    """A whole recording in memory. ``truth`` maps target id -> :class:`TruthTrack`."""

    header: RecordingHeader
    scans: list[ScanReport] = field(default_factory=list)
    truth: dict[str, TruthTrack] = field(default_factory=dict)
    calib: list[CalibBatch] = field(default_factory=list)

    def truth_at(self, target_id: str, t_s) -> np.ndarray:
        """Ground-truth (x, y) of a target by linear interpolation: t_s (...) -> (..., 2), m.

        NaN outside the target's truth time span (no extrapolation). KeyError
        for a target without truth.
        """
        return self.truth[target_id].at(t_s)

    def targets(self) -> tuple[str, ...]:
        """Targets with ground truth."""
        return tuple(self.truth)


def iter_recording(path: str | Path) -> Iterator[RecordingHeader | ScanReport | TruthPose | CalibBatch]:
    """Stream a recording: the header first, then each line's content in file order.

    Yields :class:`RecordingHeader`, then :class:`~blepos.wire.schemas.ScanReport`,
    :class:`TruthPose` or :class:`~blepos.wire.schemas.CalibBatch` per line.
    Raises :class:`RecordingError` ("file:line: reason") on the first bad line.
    """
    path = Path(path)
    try:
        raw = path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc}") from exc
    with raw:
        magic = raw.read(2)
        raw.seek(0)
        stream: IO[bytes] = gzip.GzipFile(fileobj=raw, mode="rb") if magic == _GZIP_MAGIC else raw
        header_seen = False
        lineno = 0
        try:
            for lineno, line in enumerate(stream, start=1):
                if len(line) > _MAX_LINE_BYTES:
                    raise RecordingError(f"{path}:{lineno}: line longer than {_MAX_LINE_BYTES} bytes")
                if not line.strip():
                    continue
                if not header_seen:
                    header = _decode_line(RecordingHeader, line, path, lineno, first=True)
                    header_seen = True
                    yield header
                    continue
                body = _decode_line(_Body, line, path, lineno)
                if isinstance(body, ScanLine):
                    yield body.scan
                elif isinstance(body, CalibLine):
                    yield body.calib
                else:
                    yield body
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise RecordingError(f"{path}:{lineno + 1}: cannot read: {exc}") from exc
        if not header_seen:
            raise RecordingError(f"{path}: empty recording (no header line)")


def _decode_line(tp: Any, line: bytes, path: Path, lineno: int, first: bool = False) -> Any:
    try:
        return decode(tp, line, ENCODING_JSON, max_bytes=_MAX_LINE_BYTES)
    except DecodeError as exc:
        what = "header" if first else "line"
        hint = ""
        if first and '"header"' not in line.decode("utf-8", "replace")[:200]:
            hint = ' (the first line must be {"type": "header", "format": "blepos-recording", "version": 1, ...})'
        raise RecordingError(f"{path}:{lineno}: bad {what}: {exc}{hint}") from exc


def read_recording(path: str | Path) -> Recording:
    """Read a whole recording (plain or gzip). Raises :class:`RecordingError`."""
    it = iter_recording(path)
    header = next(it)
    scans: list[ScanReport] = []
    calib: list[CalibBatch] = []
    poses: dict[str, list[tuple[float, float, float, float]]] = {}
    for item in it:
        if isinstance(item, ScanReport):
            scans.append(item)
        elif isinstance(item, TruthPose):
            z = np.nan if item.z_m is None else item.z_m
            poses.setdefault(item.target_id, []).append((item.t_s, item.x_m, item.y_m, z))
        elif isinstance(item, CalibBatch):
            calib.append(item)
    truth = {}
    for target, rows in poses.items():
        a = np.asarray(rows, dtype=float)
        a = a[np.argsort(a[:, 0], kind="stable")]
        truth[target] = TruthTrack(t_s=a[:, 0], x_m=a[:, 1], y_m=a[:, 2], z_m=a[:, 3])
    assert isinstance(header, RecordingHeader)
    return Recording(header=header, scans=scans, truth=truth, calib=calib)


class RecordingWriter:
    """Write a recording line by line; gzip when the path ends in ``.gz``.

    >>> with RecordingWriter("run.jsonl", site_id="lab") as w:   # doctest: +SKIP
    ...     w.write_scan(scan)
    ...     w.write_truth("phone1", t_s=12.5, x_m=3.0, y_m=4.2)
    """

    def __init__(
        self,
        path: str | Path,
        header: RecordingHeader | None = None,
        *,
        site_id: str | None = None,
        attribution: str | None = None,
        description: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        if header is None:
            header = RecordingHeader(site_id=site_id, attribution=attribution, description=description, meta=meta or {})
        elif site_id or attribution or description or meta:
            raise ValueError("give either header or its fields, not both")
        self.header = header
        self._f: IO[bytes] = gzip.open(self.path, "wb") if self.path.suffix == ".gz" else self.path.open("wb")
        self._write(header)

    def _write(self, line: BaseModel) -> None:
        if self._f.closed:
            raise ValueError(f"{self.path}: writer is closed")
        self._f.write(encode(line, ENCODING_JSON) + b"\n")

    def write_scan(self, scan: ScanReport) -> None:
        self._write(ScanLine(scan=scan))

    def write_truth(self, target_id: str, t_s: float, x_m: float, y_m: float, z_m: float | None = None) -> None:
        self._write(TruthPose(target_id=target_id, t_s=t_s, x_m=x_m, y_m=y_m, z_m=z_m))

    def write_calib(self, batch: CalibBatch) -> None:
        self._write(CalibLine(calib=batch))

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

