"""Codec: round trips for every schema (hypothesis) and every kind of bad input."""

from __future__ import annotations

import json
import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blepos.core.pathloss import PathLoss
from blepos.wire import schemas as S
from blepos.wire.codec import (
    ENCODING_JSON,
    ENCODING_MSGPACK,
    DecodeError,
    decode,
    decode_scan_partial,
    detect_format,
    encode,
    peek_t_s,
)

CHUNK_ALPHABET = "".join(chr(c) for c in range(0x21, 0x7F) if chr(c) not in "/*$?#")
ids = st.text(alphabet=CHUNK_ALPHABET, min_size=1, max_size=12).filter(lambda s: not s.startswith("@"))
finite = st.floats(allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
rssi = st.floats(min_value=-127.0, max_value=20.0)
t_s = st.floats(min_value=0.0, max_value=4e9)
prob = st.floats(min_value=0.0, max_value=1.0)
positive = st.floats(min_value=1e-6, max_value=1e6)

scan_readings = st.builds(S.ScanReading, id=ids, rssi_dbm=rssi)
scan_reports = st.builds(
    S.ScanReport,
    source_id=ids,
    kind=st.sampled_from(["receiver", "gateway"]),
    t_s=t_s,
    seq=st.integers(0, 2**63 - 1),
    readings=st.lists(scan_readings, max_size=8).map(tuple),
    site_id=st.none() | ids,
)
obs_readings = st.builds(S.ObsReading, anchor_id=ids, rssi_dbm=rssi, count=st.integers(1, 10**6), range_m=positive)
obs_reading_lists = st.lists(obs_readings, max_size=6, unique_by=lambda r: r.anchor_id).map(tuple)
observations = st.builds(
    S.Observations,
    target_id=ids,
    t_s=t_s,
    readings=obs_reading_lists,
    source_ids=st.lists(ids, max_size=4).map(tuple),
)


@st.composite
def distance_grids(draw):
    start = draw(st.floats(min_value=0.0, max_value=50.0))
    stop = start + draw(st.floats(min_value=0.1, max_value=50.0))
    return S.DistanceGrid(start_m=start, stop_m=stop, n=draw(st.integers(2, 6)))


@st.composite
def rssi_grids(draw):
    start = draw(st.floats(min_value=-127.0, max_value=-10.0))
    stop = draw(st.floats(min_value=start + 1.0, max_value=20.0))
    return S.RssiGrid(start_dbm=start, stop_dbm=stop, n=draw(st.integers(2, 6)))


@st.composite
def los_observations(draw):
    grid = draw(distance_grids())
    readings = draw(obs_reading_lists)
    curves = tuple(tuple(draw(st.lists(prob, min_size=grid.n, max_size=grid.n))) for _ in readings)
    return S.LosObservations(
        target_id=draw(ids),
        t_s=draw(t_s),
        readings=readings,
        source_ids=tuple(draw(st.lists(ids, max_size=3))),
        los_curves=curves,
        distance_grid=grid,
        model_version=draw(ids),
    )


@st.composite
def covariances(draw):
    # L L^T with L lower triangular is symmetric PSD by construction.
    a, c = draw(st.floats(0.0, 1e3)), draw(st.floats(0.0, 1e3))
    b = draw(st.floats(-1e3, 1e3))
    return ((a * a, a * b), (a * b, b * b + c * c))


pose_estimates = st.builds(
    S.PoseEstimate,
    target_id=ids,
    t_s=t_s,
    x_m=finite,
    y_m=finite,
    z_m=st.none() | small,
    cov_xy_m2=covariances(),
    vx_mps=small,
    vy_mps=small,
    n_eff=st.floats(1.0, 1e5),
    anchors_used=st.lists(ids, max_size=5).map(tuple),
    anchors_nlos=st.lists(ids, max_size=5).map(tuple),
    classifier_version=st.just(S.UNCLASSIFIED) | ids,
    spec=st.sampled_from(["pf", "gpc-pf"]),
    latency_ms=st.none() | st.floats(0.0, 1e5),
)
pathloss_params = st.builds(
    PathLoss,
    a_dbm=rssi,
    gamma=st.floats(0.1, 10.0),
    d0_m=positive,
    sigma_db=st.floats(0.01, 20.0),
)


@st.composite
def classifier_infos(draw):
    rg, dg = draw(rssi_grids()), draw(distance_grids())
    surface = tuple(tuple(draw(st.lists(prob, min_size=dg.n, max_size=dg.n))) for _ in range(rg.n))
    hyp = S.GpHyperparameters(
        mean=draw(small), lengthscales=tuple(draw(st.lists(positive, min_size=1, max_size=3))), signal_std=draw(positive)
    )
    return S.ClassifierModelInfo(
        model_version=draw(ids),
        created_t_s=draw(t_s),
        n_train=draw(st.integers(0, 10**6)),
        hyperparameters=hyp,
        p_los=draw(prob),
        auc=draw(st.none() | prob),
        rssi_grid=rg,
        distance_grid=dg,
        surface=surface,
        pathloss=draw(pathloss_params),
    )


@st.composite
def calib_readings(draw):
    with_xy = draw(st.booleans())
    return S.CalibReading(
        anchor_id=draw(ids),
        rssi_dbm=draw(rssi),
        t_s=draw(st.none() | t_s),
        distance_m=draw(positive) if not with_xy else draw(st.none() | positive),
        x_m=draw(small) if with_xy else None,
        y_m=draw(small) if with_xy else None,
        los=draw(st.none() | st.booleans()),
    )


calib_batches = st.builds(
    S.CalibBatch,
    target_id=ids,
    t_s=t_s,
    readings=st.lists(calib_readings(), min_size=1, max_size=5).map(tuple),
    site_id=st.none() | ids,
)
error_reports = st.builds(
    S.ErrorReport,
    service=ids,
    t_s=t_s,
    reason_code=st.sampled_from(S.REASON_CODES),
    detail=st.text(max_size=700),
    key=st.text(max_size=60),
    source_id=st.none() | st.text(max_size=40),
    count_rejected_total=st.integers(0, 2**40),
)

service_stats = st.builds(
    S.ServiceStats,
    service=ids,
    instance_id=ids,
    t_s=t_s,
    uptime_s=st.floats(0, 1e7),
    counters=st.dictionaries(st.text(max_size=20), st.integers(0, 2**40) | st.floats(0, 1e9) | st.text(max_size=20)
                             | st.dictionaries(st.text(max_size=10), st.integers(0, 2**40), max_size=4),
                             max_size=10),
)

opt_small = st.none() | small
beacon_health = st.builds(
    S.BeaconHealth,
    anchor_id=ids,
    t_s=t_s,
    status=st.sampled_from(S.HEALTH_STATUSES),
    reasons=st.lists(st.text(max_size=50), max_size=3).map(tuple),
    readings=st.integers(0, 2**40),
    last_seen_t_s=st.none() | t_s,
    unheard_expected_s=st.floats(0, 1e7),
    los_rate=st.none() | prob,
    los_rate_baseline=st.none() | prob,
    residual_db=opt_small,
    residual_baseline_db=opt_small,
    revisit_residual_db=opt_small,
    revisit_los_change=st.none() | st.floats(-1.0, 1.0),
    revisit_cells=st.integers(0, 2**20),
)

truth_positions = st.builds(
    S.TruthPosition, target_id=ids, t_s=t_s, x_m=finite, y_m=finite, z_m=st.none() | small,
    source=st.sampled_from(["", "replay", "mark"]),
)

selfcal_estimates = st.integers(0, 6).flatmap(lambda k: st.builds(
    S.SelfCalEstimate, instance_id=ids, t_s=t_s, spec=ids, offset_db=small, offset_sd_db=st.floats(0, 50),
    gamma=small, gamma_delta=small, anchor_ids=st.lists(ids, min_size=k, max_size=k).map(tuple),
    gains_db=st.lists(small, min_size=k, max_size=k).map(tuple), epoch_offset_sd_db=st.floats(0, 50),
    epochs=st.integers(0, 10**9)))

ALL_MESSAGES = {
    "BeaconHealth": beacon_health,
    "SelfCalEstimate": selfcal_estimates,
    "ScanReport": scan_reports,
    "Observations": observations,
    "LosObservations": los_observations(),
    "PoseEstimate": pose_estimates,
    "ClassifierModelInfo": classifier_infos(),
    "CalibBatch": calib_batches,
    "ErrorReport": error_reports,
    "ServiceStats": service_stats,
    "TruthPosition": truth_positions,
}


def test_every_message_has_a_strategy():
    messages = {name for name in S.__all__ if isinstance(getattr(S, name), type) and issubclass(getattr(S, name), S.Message)}
    assert messages - {"Message"} == set(ALL_MESSAGES)


@pytest.mark.parametrize("name", sorted(ALL_MESSAGES))
@pytest.mark.parametrize("encoding", [ENCODING_MSGPACK, ENCODING_JSON])
def test_round_trip(name, encoding):
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(ALL_MESSAGES[name])
    def check(msg):
        data = encode(msg, encoding)
        assert isinstance(data, bytes)
        assert decode(type(msg), data, encoding) == msg
        assert decode(type(msg), data) == msg  # sniffed without an encoding
        assert decode(type(msg), bytearray(data), "zenoh/bytes") == msg

    check()


def _scan(**kw):
    base = dict(source_id="phone1", kind="receiver", t_s=12.5, seq=3, readings=[{"id": "b1", "rssi_dbm": -60.0}])
    base.update(kw)
    return base


def _packed(d):
    return msgpack.packb(d, use_bin_type=True)


def test_json_and_msgpack_both_decode_a_scan():
    want = S.ScanReport.model_validate(_scan())
    as_json = b'{"source_id": "phone1", "kind": "receiver", "t_s": 12.5, "seq": 3, "readings": [{"id": "b1", "rssi_dbm": -60}]}'
    assert decode(S.ScanReport, as_json, "application/json") == want
    assert decode(S.ScanReport, as_json, "text/json") == want
    assert decode(S.ScanReport, b"  \n" + as_json, None) == want
    assert decode(S.ScanReport, _packed(_scan()), "application/msgpack") == want
    assert decode(S.ScanReport, _packed(_scan()), None) == want


def test_detect_format():
    assert detect_format(b"\x80", "application/json;charset=utf-8") == "json"
    assert detect_format(b"{", "application/msgpack") == "msgpack"
    assert detect_format(b" {", "zenoh/bytes") == "json"
    assert detect_format(b"\x85", None) == "msgpack"


def test_zbytes_like_payloads_are_accepted():
    class FakeZBytes:
        def __init__(self, b):
            self.b = b

        def to_bytes(self):
            return self.b

    assert decode(S.ScanReport, FakeZBytes(_packed(_scan()))).source_id == "phone1"


def _reason(payload, encoding=None, tp=S.ScanReport, **kw):
    with pytest.raises(DecodeError) as info:
        decode(tp, payload, encoding, **kw)
    assert len(info.value.detail) <= 500
    return info.value.reason_code


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_escape_as_other_errors(data):
    try:
        decode(S.ScanReport, data)
    except DecodeError as e:
        assert e.reason_code in ("malformed", "schema")


def test_every_truncation_of_msgpack_is_malformed():
    data = _packed(_scan(readings=[{"id": f"b{i}", "rssi_dbm": -50.0 - i} for i in range(5)]))
    for n in range(len(data)):
        assert _reason(data[:n], ENCODING_MSGPACK) == "malformed", n


def test_truncated_json_is_malformed():
    data = encode(S.ScanReport.model_validate(_scan()), ENCODING_JSON)
    for n in (1, 10, len(data) - 1):
        assert _reason(data[:n], ENCODING_JSON) == "malformed"


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # never-used msgpack byte
        _packed(_scan()) + b"\x00",  # trailing bytes
        b"\x91" * 5000,  # nested too deeply
        msgpack.packb({1: 2}),  # non-string map key
        msgpack.packb({"source_id": msgpack.ExtType(5, b"x")}),  # extension types are refused
    ],
)
def test_malformed_msgpack(payload):
    assert _reason(payload, ENCODING_MSGPACK) == "malformed"


def test_msgpack_under_a_json_encoding_is_malformed():
    assert _reason(_packed(_scan()), ENCODING_JSON) == "malformed"
    assert _reason(b"{not json", None) == "malformed"
    assert _reason(b'{"a": "\xff"}', ENCODING_JSON) == "malformed"


@pytest.mark.parametrize(
    "override",
    [
        {"t_s": "12.5"},  # no string-to-number coercion
        {"seq": 1.5},
        {"seq": -1},
        {"seq": True},
        {"source_id": 5},
        {"source_id": b"phone1"},  # bin is not str
        {"kind": "beacon"},
        {"schema_version": 2},
        {"readings": [{"id": "b1", "rssi_dbm": "strong"}]},
        {"readings": [{"id": "b1"}]},
        {"readings": "b1"},
        {"readings": [{"id": "b1", "rssi_dbm": float("nan")}]},
        {"readings": [{"id": "b1", "rssi_dbm": float("inf")}]},
        {"t_s": float("-inf")},
        {"readings": [{"id": "b1", "rssi_dbm": 20.5}]},
        {"readings": [{"id": "b1", "rssi_dbm": -127.5}]},
        {"readings": [{"id": "b1", "rssi_dbm": -60.0, "tx_dbm": 4}]},  # extra field, nested
        {"extra": 1},  # extra field, top level
        {"readings": [{"id": f"b{i}", "rssi_dbm": -60.0} for i in range(S.MAX_READINGS + 1)]},
    ],
)
def test_schema_violations(override):
    payload = _scan(**override)
    assert _reason(_packed(payload), ENCODING_MSGPACK) == "schema"
    try:
        js = json.dumps(payload, allow_nan=True).encode()
    except TypeError:  # bytes are not JSON
        return
    assert _reason(js, ENCODING_JSON) == "schema"


@pytest.mark.parametrize("bad_id", ["a/b", "a*", "$a", "a?", "a#", "a b", "é", "", "@a", "x" * 129, "\x00"])
def test_invalid_ids_are_schema_errors(bad_id):
    assert _reason(_packed(_scan(source_id=bad_id))) == "schema"
    assert _reason(_packed(_scan(readings=[{"id": bad_id, "rssi_dbm": -60.0}]))) == "schema"


def test_not_a_map_is_schema():
    assert _reason(_packed([1, 2, 3])) == "schema"
    assert _reason(b"[1, 2]", ENCODING_JSON) == "schema"


def test_oversize_payload():
    data = _packed(_scan())
    assert _reason(data, max_bytes=len(data) - 1) == "too_large"
    assert decode(S.ScanReport, data, max_bytes=len(data)).seq == 3


def test_decode_error_detail_names_the_field():
    with pytest.raises(DecodeError, match=r"readings\.0\.rssi_dbm"):
        decode(S.ScanReport, _packed(_scan(readings=[{"id": "b1", "rssi_dbm": 99.0}])))


def test_encode_refuses_unknown_encoding_and_non_models():
    scan = S.ScanReport.model_validate(_scan())
    with pytest.raises(ValueError):
        encode(scan, "text/plain")
    with pytest.raises(TypeError):
        encode({"a": 1})  # type: ignore[arg-type]


def test_encoded_msgpack_is_plain_maps():
    scan = S.ScanReport.model_validate(_scan())
    obj = msgpack.unpackb(encode(scan), raw=False)
    assert obj["schema_version"] == 1 and obj["readings"] == [{"id": "b1", "rssi_dbm": -60.0}]


@pytest.mark.parametrize("encoding", [ENCODING_MSGPACK, ENCODING_JSON])
def test_partial_scan_keeps_valid_readings(encoding):
    readings = [
        {"id": "b1", "rssi_dbm": -60.0},
        {"id": "b2", "rssi_dbm": 50.0},  # out of range
        {"id": "b/3", "rssi_dbm": -70.0},  # bad id
        {"id": "b4", "rssi_dbm": "x"},
        {"id": "b5", "rssi_dbm": -80},
        7,
    ]
    d = _scan(readings=readings)
    payload = _packed(d) if encoding == ENCODING_MSGPACK else json.dumps(d).encode()
    scan, rejected = decode_scan_partial(payload, encoding)
    assert [r.id for r in scan.readings] == ["b1", "b5"]
    assert [(r.index, r.reason_code, r.id) for r in rejected] == [
        (1, "out_of_range", "b2"),
        (2, "schema", "b/3"),
        (3, "schema", "b4"),
        (5, "schema", None),
    ]
    assert "readings.1" in rejected[0].detail


def test_partial_scan_envelope_errors_still_raise():
    with pytest.raises(DecodeError) as info:
        decode_scan_partial(_packed(_scan(source_id="a/b")))
    assert info.value.reason_code == "schema"
    with pytest.raises(DecodeError) as info:
        decode_scan_partial(b"\xc1")
    assert info.value.reason_code == "malformed"
    with pytest.raises(DecodeError) as info:
        decode_scan_partial(_packed(_scan()), max_bytes=3)
    assert info.value.reason_code == "too_large"


@given(scan_reports)
@settings(max_examples=50, deadline=None)
def test_partial_equals_full_decode_on_valid_scans(scan):
    data = encode(scan)
    assert decode_scan_partial(data) == (scan, ())


def test_floats_survive_exactly():
    extreme = [5e-324, 1.7976931348623157e308, -0.0, 0.1 + 0.2, math.pi]
    pose = S.PoseEstimate(
        target_id="t", t_s=0.0, x_m=extreme[0], y_m=extreme[1], z_m=extreme[3],
        cov_xy_m2=((1.0, 0.0), (0.0, 1.0)), n_eff=1.0, classifier_version="v1", spec="pf", vx_mps=extreme[4],
    )
    for enc in (ENCODING_MSGPACK, ENCODING_JSON):
        back = decode(S.PoseEstimate, encode(pose, enc), enc)
        assert (back.x_m, back.y_m, back.z_m, back.vx_mps) == (pose.x_m, pose.y_m, pose.z_m, pose.vx_mps)


def test_peek_t_s_reads_only_a_valid_time():
    ok = msgpack.packb({"target_id": "t1", "t_s": 12.5, "readings": "not even valid"})
    assert peek_t_s(ok, ENCODING_MSGPACK) == 12.5
    assert peek_t_s(msgpack.packb({"t_s": 7}), None) == 7.0
    # anything it cannot read cheaply and surely is left to decode()
    for bad in (msgpack.packb({"t_s": -1.0}), msgpack.packb({"t_s": math.nan}), msgpack.packb({"t_s": math.inf}),
                msgpack.packb({"t_s": "12"}), msgpack.packb({"t_s": True}), msgpack.packb([1, 2]),
                msgpack.packb({"x": 1}), b"\xc1 not msgpack", b'{"t_s": 1.0}'):
        assert peek_t_s(bad, None) is None, bad
    assert peek_t_s(ok, ENCODING_MSGPACK, max_bytes=10) is None


@pytest.mark.parametrize("name", sorted(ALL_MESSAGES))
def test_msgpack_encoding_is_what_pydantic_dumps(name):
    # encode packs a plain model's field values as they are (codec._plain); the reference is
    # pydantic's own model_dump(mode="python"), packed: byte for byte the same for every message type
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(ALL_MESSAGES[name])
    def check(msg):
        assert encode(msg) == msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)

    check()
