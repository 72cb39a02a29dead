"""Recordings: write/read round trips (plain and gzip), truth interpolation, errors with line numbers."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blepos.wire.recording import (
    Recording,
    RecordingError,
    RecordingHeader,
    RecordingWriter,
    TruthPose,
    iter_recording,
    read_recording,
)
from blepos.wire.schemas import CalibBatch, CalibReading, ScanReading, ScanReport

ids = st.text(alphabet="abcXYZ019-_.:~", min_size=1, max_size=8)
scan_reports = st.builds(
    ScanReport,
    source_id=ids,
    kind=st.sampled_from(["receiver", "gateway"]),
    t_s=st.floats(0.0, 4e9),
    seq=st.integers(0, 2**63 - 1),
    readings=st.lists(st.builds(ScanReading, id=ids, rssi_dbm=st.floats(-127.0, 20.0)), max_size=6).map(tuple),
    site_id=st.none() | ids,
)


def scan(t, seq, source="phone1"):
    return ScanReport(
        source_id=source, kind="receiver", t_s=t, seq=seq,
        readings=(ScanReading(id="b1", rssi_dbm=-60.5), ScanReading(id="b2", rssi_dbm=-71.0)),
    )


def write_example(path):
    batch = CalibBatch(target_id="phone1", t_s=2.0, readings=[CalibReading(anchor_id="b1", rssi_dbm=-65.0, distance_m=2.5, los=True)])
    with RecordingWriter(path, site_id="lab", attribution="synthetic, CC0", description="unit test", meta={"seed": 1}) as w:
        w.write_truth("phone1", t_s=0.0, x_m=0.0, y_m=0.0)
        w.write_scan(scan(0.5, 0))
        w.write_scan(scan(1.5, 1))
        w.write_truth("phone1", t_s=2.0, x_m=2.0, y_m=4.0, z_m=1.1)
        w.write_calib(batch)
        w.write_truth("robot", t_s=1.0, x_m=5.0, y_m=5.0)
    return batch


@pytest.mark.parametrize("name", ["rec.jsonl", "rec.jsonl.gz"])
def test_round_trip(tmp_path, name):
    path = tmp_path / name
    batch = write_example(path)
    if name.endswith(".gz"):
        assert path.read_bytes()[:2] == b"\x1f\x8b"
    rec = read_recording(path)
    assert isinstance(rec, Recording)
    assert rec.header == RecordingHeader(site_id="lab", attribution="synthetic, CC0", description="unit test", meta={"seed": 1})
    assert rec.scans == [scan(0.5, 0), scan(1.5, 1)]
    assert rec.calib == [batch]
    assert rec.targets() == ("phone1", "robot")
    np.testing.assert_array_equal(rec.truth["phone1"].t_s, [0.0, 2.0])
    np.testing.assert_array_equal(rec.truth["phone1"].z_m, [np.nan, 1.1])
    kinds = [type(x).__name__ for x in iter_recording(path)]
    assert kinds == ["RecordingHeader", "TruthPose", "ScanReport", "ScanReport", "TruthPose", "CalibBatch", "TruthPose"]


def test_lines_are_plain_json(tmp_path):
    path = tmp_path / "rec.jsonl"
    write_example(path)
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert lines[0]["type"] == "header" and lines[0]["format"] == "blepos-recording" and lines[0]["version"] == 1
    assert lines[1] == {"type": "truth", "t_s": 0.0, "target_id": "phone1", "x_m": 0.0, "y_m": 0.0, "z_m": None}
    assert lines[2]["type"] == "scan" and lines[2]["scan"]["source_id"] == "phone1"


def test_truth_interpolation(tmp_path):
    path = tmp_path / "rec.jsonl"
    write_example(path)
    rec = read_recording(path)
    np.testing.assert_allclose(rec.truth_at("phone1", 1.0), [1.0, 2.0])
    np.testing.assert_allclose(rec.truth_at("phone1", [0.0, 0.5, 2.0]), [[0, 0], [0.5, 1.0], [2.0, 4.0]])
    assert np.isnan(rec.truth_at("phone1", [-0.1, 2.1])).all()  # no extrapolation
    np.testing.assert_allclose(rec.truth_at("robot", 1.0), [5.0, 5.0])
    assert np.isnan(rec.truth_at("robot", 1.5)).all()
    with pytest.raises(KeyError):
        rec.truth_at("nobody", 1.0)


def test_truth_out_of_order_is_sorted(tmp_path):
    path = tmp_path / "rec.jsonl"
    with RecordingWriter(path) as w:
        w.write_truth("t", 2.0, 2.0, 0.0)
        w.write_truth("t", 0.0, 0.0, 0.0)
        w.write_truth("t", 1.0, 1.0, 0.0)
    np.testing.assert_allclose(read_recording(path).truth_at("t", 0.25), [0.25, 0.0])


def test_blank_lines_are_ignored(tmp_path):
    path = tmp_path / "rec.jsonl"
    write_example(path)
    path.write_text(path.read_text().replace("\n", "\n\n") + "   \n")
    assert len(read_recording(path).scans) == 2


def _lines(path, *lines):
    path.write_text("\n".join(lines) + "\n")
    return path


HEADER = '{"type": "header", "format": "blepos-recording", "version": 1}'
SCAN = json.dumps({"type": "scan", "scan": scan(1.0, 0).model_dump(mode="json")})


@pytest.mark.parametrize(
    "lines, where, what",
    [
        ((SCAN,), ":1:", "first line must be"),
        (('{"type": "header", "format": "other", "version": 1}',), ":1:", "format"),
        (('{"type": "header", "format": "blepos-recording", "version": 2}',), ":1:", "version"),
        ((HEADER, SCAN, "{not json"), ":3:", "malformed"),
        ((HEADER, SCAN, '{"type": "weather", "t_s": 1}'), ":3:", "type"),
        ((HEADER, '{"type": "truth", "t_s": 1.0, "target_id": "a/b", "x_m": 0, "y_m": 0}'), ":2:", "target_id"),
        ((HEADER, SCAN.replace("-60.5", "60.5")), ":2:", "scan.readings.0.rssi_dbm"),
        ((HEADER, SCAN, HEADER), ":3:", "type"),  # a second header
    ],
)
def test_errors_name_the_line(tmp_path, lines, where, what):
    path = _lines(tmp_path / "bad.jsonl", *lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path)
    msg = str(info.value)
    assert f"{path}{where}" in msg and what in msg, msg


def test_empty_and_missing_and_corrupt_gzip(tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    with pytest.raises(RecordingError, match="no header"):
        read_recording(empty)
    with pytest.raises(RecordingError, match="cannot open"):
        read_recording(tmp_path / "missing.jsonl")
    bad = tmp_path / "bad.jsonl.gz"
    data = gzip.compress((HEADER + "\n" + SCAN + "\n").encode())
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match="cannot read"):
        read_recording(bad)


def test_streaming_stops_at_the_bad_line(tmp_path):
    path = _lines(tmp_path / "bad.jsonl", HEADER, SCAN, SCAN, "garbage")
    it = iter_recording(path)
    got = [next(it), next(it), next(it)]
    assert isinstance(got[0], RecordingHeader) and all(isinstance(x, ScanReport) for x in got[1:])
    with pytest.raises(RecordingError, match=":4:"):
        next(it)


def test_writer_refuses_after_close_and_mixed_header(tmp_path):
    w = RecordingWriter(tmp_path / "r.jsonl")
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.write_truth("t", 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "s.jsonl", RecordingHeader(), site_id="lab")


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(scan_reports, max_size=10), st.booleans())
def test_any_scans_round_trip(tmp_path, scans, gz):
    path = tmp_path / ("h.jsonl.gz" if gz else "h.jsonl")
    with RecordingWriter(path) as w:
        for s in scans:
            w.write_scan(s)
    assert read_recording(path).scans == scans
    items = list(iter_recording(path))
    assert items[1:] == scans and not any(isinstance(x, TruthPose) for x in items)


def test_docs_example_recording_reads(tmp_path):
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text()
    block = doc.split("Scans and truth share the clock")[1].split("```")[1]
    path = tmp_path / "doc.jsonl"
    path.write_text(block.strip() + "\n")
    rec = read_recording(path)
    assert rec.header.site_id == "office-demo" and len(rec.scans) == 2 and len(rec.calib) == 1
    np.testing.assert_allclose(rec.truth_at("phone1", 1.0), [3.0, 2.5])
