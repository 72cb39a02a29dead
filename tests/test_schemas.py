"""Schema validators, bounds, helpers and the key each message travels on."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from blepos.core.pathloss import PathLoss
from blepos.wire import codec
from blepos.wire import schemas as S
from blepos.wire.keys import Keys

KEYS = Keys(site="lab")
GRID = S.DistanceGrid(start_m=0.5, stop_m=10.5, n=11)


def obs(n=2):
    return S.Observations(
        target_id="robot",
        t_s=10.0,
        readings=[S.ObsReading(anchor_id=f"b{i}", rssi_dbm=-60.0 - i, count=3, range_m=2.0 + i) for i in range(n)],
        source_ids=("robot",),
    )


def pose(**kw):
    base = dict(
        target_id="robot", t_s=1.0, x_m=1.0, y_m=2.0, cov_xy_m2=((1.0, 0.2), (0.2, 0.5)),
        n_eff=100.0, classifier_version="unclassified", spec="pf",
    )
    base.update(kw)
    return S.PoseEstimate(**base)


def los(curves=None, readings=2):
    o = obs(readings)
    curves = np.full((readings, GRID.n), 0.5) if curves is None else curves
    return S.LosObservations.from_observations(o, curves, GRID, "gpc-1")


def model_info(**kw):
    base = dict(
        model_version="gpc-1", created_t_s=0.0, n_train=100,
        hyperparameters=S.GpHyperparameters(mean=0.0, lengthscales=(5.0, 2.0), signal_std=1.0),
        p_los=0.6, rssi_grid=S.RssiGrid(start_dbm=-100.0, stop_dbm=-40.0, n=3), distance_grid=GRID,
        surface=[[0.5] * GRID.n] * 3, pathloss=PathLoss(),
    )
    base.update(kw)
    return S.ClassifierModelInfo(**base)


def test_messages_are_frozen_versioned_and_strict():
    s = S.ScanReport(source_id="p1", kind="receiver", t_s=1.0, seq=0)
    assert s.schema_version == 1 and s.readings == ()
    with pytest.raises(ValidationError):
        s.seq = 5  # type: ignore[misc]
    with pytest.raises(ValidationError, match="Extra inputs"):
        S.ScanReport(source_id="p1", kind="receiver", t_s=1.0, seq=0, colour="red")
    with pytest.raises(ValidationError):
        S.ScanReport(source_id="p1", kind="receiver", t_s=1.0, seq=0, schema_version=2)
    with pytest.raises(ValidationError, match="finite"):
        S.ScanReport(source_id="p1", kind="receiver", t_s=float("nan"), seq=0)


@pytest.mark.parametrize("rssi", [-127.0, -60.0, 20.0])
def test_rssi_bounds_inclusive(rssi):
    assert S.ScanReading(id="b", rssi_dbm=rssi).rssi_dbm == rssi


@pytest.mark.parametrize("rssi", [-127.01, 20.01, float("inf"), float("nan")])
def test_rssi_out_of_bounds(rssi):
    with pytest.raises(ValidationError):
        S.ScanReading(id="b", rssi_dbm=rssi)
    with pytest.raises(ValidationError):
        S.ObsReading(anchor_id="b", rssi_dbm=rssi, count=1, range_m=1.0)


def test_key_builders_beside_the_messages():
    assert S.ScanReport(source_id="p1", kind="receiver", t_s=1.0, seq=0).key_expr(KEYS) == "blepos/lab/scan/p1"
    assert obs().key_expr(KEYS) == "blepos/lab/obs/robot"
    assert los().key_expr(KEYS) == "blepos/lab/los/robot"
    assert pose().key_expr(KEYS) == "blepos/lab/pose/robot"
    assert model_info().key_expr(KEYS) == "blepos/lab/model/classifier"
    batch = S.CalibBatch(target_id="robot", t_s=0.0, readings=[S.CalibReading(anchor_id="b1", rssi_dbm=-70, distance_m=3.0)])
    assert batch.key_expr(KEYS) == "blepos/lab/calib/robot"
    err = S.ErrorReport(service="ingest", t_s=0.0, reason_code="malformed")
    assert err.key_expr(KEYS) == "blepos/lab/errors/ingest"
    assert S.PoseEstimate.key_all(KEYS) == "blepos/lab/pose/**"
    assert S.ErrorReport.key_all(KEYS) == "blepos/lab/errors/**"
    for cls in (S.ScanReport, S.Observations, S.LosObservations, S.PoseEstimate, S.ClassifierModelInfo, S.CalibBatch, S.ErrorReport):
        assert KEYS.parse(cls.key_all(KEYS).replace("**", "x")).kind == cls.key_kind


def test_observations_one_entry_per_anchor():
    r = S.ObsReading(anchor_id="b1", rssi_dbm=-60.0, count=1, range_m=1.0)
    with pytest.raises(ValidationError, match="duplicate anchor 'b1' at anchor_ids.1"):
        S.Observations(target_id="t", t_s=0.0, readings=[r, r])
    with pytest.raises(ValidationError, match="duplicate anchor 'b1' at anchor_ids.1"):
        S.Observations(target_id="t", t_s=0.0, anchor_ids=("b1", "b1"), rssi_dbm=(-60.0, -61.0), counts=(1, 1),
                       range_m=(1.0, 2.0))
    with pytest.raises(ValidationError, match="one entry per reading: lengths 2, 2, 1, 2"):
        S.Observations(target_id="t", t_s=0.0, anchor_ids=("b1", "b2"), rssi_dbm=(-60.0, -61.0), counts=(1,),
                       range_m=(1.0, 2.0))
    with pytest.raises(ValidationError, match="either as rows .* or as columns"):
        S.Observations(target_id="t", t_s=0.0, readings=[r], anchor_ids=("b1",))
    with pytest.raises(ValidationError, match=r"readings.1.count: Input should be greater than or equal to 1"):
        S.Observations(target_id="t", t_s=0.0, readings=[r, {"anchor_id": "b2", "rssi_dbm": -60.0, "count": 0,
                                                              "range_m": 1.0}])
    with pytest.raises(ValidationError):
        S.ObsReading(anchor_id="b1", rssi_dbm=-60.0, count=0, range_m=1.0)
    with pytest.raises(ValidationError):
        S.ObsReading(anchor_id="b1", rssi_dbm=-60.0, count=1, range_m=0.0)


def test_distance_grid():
    assert np.allclose(GRID.values(), np.arange(0.5, 10.6, 1.0))
    with pytest.raises(ValidationError, match="greater than start_m"):
        S.DistanceGrid(start_m=5.0, stop_m=5.0, n=3)
    with pytest.raises(ValidationError):
        S.DistanceGrid(start_m=0.0, stop_m=1.0, n=1)
    with pytest.raises(ValidationError, match="greater than start_dbm"):
        S.RssiGrid(start_dbm=-40.0, stop_dbm=-90.0, n=3)


def test_los_observations_shapes():
    m = los()
    assert m.curves_array().shape == (2, GRID.n)
    assert m.observations() == obs()
    with pytest.raises(ValidationError, match="2 curves for 3 readings"):
        S.LosObservations(**{**m.model_dump(), **obs(3).columns()})
    with pytest.raises(ValidationError, match="all of one length"):
        S.LosObservations(**{**m.model_dump(), "los_curves": ((0.5,) * 10, (0.5,) * 11)})
    with pytest.raises(ValidationError, match="not whole curves of distance_grid.n = 11"):
        S.LosObservations(**{**m.model_dump(), "los_curves": ((0.5,) * 10, (0.5,) * 10)})
    with pytest.raises(ValidationError, match=r"in \[0, 1\]"):
        los(curves=np.full((2, GRID.n), 1.2))
    with pytest.raises(ValidationError, match="not base64"):
        S.LosObservations(**{**m.model_dump(), "los_curves": "not base64!"})
    empty = los(curves=np.zeros((0, GRID.n)), readings=0)
    assert empty.curves_array().shape == (0, GRID.n)


def test_los_curves_travel_as_uint16():
    # p quantised to q / 65535: at most half a step (7.6e-6) off, exact at 0, 1 and multiples of 1/65535
    rng = np.random.default_rng(0)
    p = rng.random((2, GRID.n))
    p[0, :3] = (0.0, 1.0, 123 / 65535)
    m = los(curves=p)
    assert len(m.los_curves) == 2 * 2 * GRID.n
    back = m.curves_array()
    assert np.abs(back - p).max() <= 0.5 / 65535 + 1e-15
    assert tuple(back[0, :3]) == (0.0, 1.0, 123 / 65535)
    # the same message from lists of numbers (JSON input), and through JSON (base64) and msgpack
    same = S.LosObservations(**{**m.model_dump(), "los_curves": back.tolist()})
    assert same == m
    assert codec.decode(S.LosObservations, codec.encode(m, codec.ENCODING_JSON), codec.ENCODING_JSON) == m
    assert codec.decode(S.LosObservations, codec.encode(m)) == m
    # in msgpack the curves are one bin of 2 K n bytes (docs/protocol.md), not base64 text
    raw = msgpack.unpackb(codec.encode(m), raw=False)
    assert type(raw["los_curves"]) is bytes and raw["los_curves"] == m.los_curves
    # and the base64 text that msgpack payloads carried before is still read
    old = msgpack.packb(m.model_dump(mode="json"), use_bin_type=True)
    assert isinstance(msgpack.unpackb(old)["los_curves"], str) and codec.decode(S.LosObservations, old) == m


def test_pose_covariance_checks():
    assert pose().cov_array().shape == (2, 2)
    pose(cov_xy_m2=((0.0, 0.0), (0.0, 0.0)))  # degenerate but PSD
    pose(cov_xy_m2=((1.0, 1.0), (1.0, 1.0)))  # rank one
    with pytest.raises(ValidationError, match="symmetric"):
        pose(cov_xy_m2=((1.0, 0.2), (0.3, 1.0)))
    with pytest.raises(ValidationError, match="positive semi-definite"):
        pose(cov_xy_m2=((1.0, 2.0), (2.0, 1.0)))
    with pytest.raises(ValidationError, match="positive semi-definite"):
        pose(cov_xy_m2=((-1.0, 0.0), (0.0, 1.0)))
    with pytest.raises(ValidationError):
        pose(cov_xy_m2=((1.0, 0.0, 0.0), (0.0, 1.0)))
    with pytest.raises(ValidationError):
        pose(latency_ms=-1.0)


def test_classifier_model_info_surface_shape():
    m = model_info()
    assert m.surface_array().shape == (3, GRID.n)
    with pytest.raises(ValidationError, match="rssi_grid.n is 3"):
        model_info(surface=[[0.5] * GRID.n] * 2)
    with pytest.raises(ValidationError, match="distance_grid.n is 11"):
        model_info(surface=[[0.5] * GRID.n, [0.5] * GRID.n, [0.5] * 4])
    with pytest.raises(ValidationError):
        model_info(p_los=1.5)
    with pytest.raises(ValidationError):
        S.GpHyperparameters(mean=0.0, lengthscales=(0.0,), signal_std=1.0)


def test_pathloss_defaults_match_table_i_and_the_core():
    wire = TypeAdapter(S.WirePathLoss)
    p = wire.validate_python({})
    assert p == PathLoss() and (p.a_dbm, p.gamma, p.d0_m, p.sigma_db) == (-64.53, 1.72, 1.78, 4.0)
    assert wire.dump_python(p) == {"a_dbm": -64.53, "gamma": 1.72, "d0_m": 1.78, "sigma_db": 4.0}
    with pytest.raises(ValidationError, match="greater than 0"):
        wire.validate_python({"gamma": 0.0})
    with pytest.raises(ValidationError, match="valid number"):  # a per-anchor table is not one anchor's model
        wire.validate_python(PathLoss().rows(2))


def test_calib_reading_needs_truth():
    S.CalibReading(anchor_id="b1", rssi_dbm=-70, distance_m=2.0)
    S.CalibReading(anchor_id="b1", rssi_dbm=-70, x_m=1.0, y_m=2.0, los=False)
    with pytest.raises(ValidationError, match="distance_m or the true position"):
        S.CalibReading(anchor_id="b1", rssi_dbm=-70)
    with pytest.raises(ValidationError, match="both x_m and y_m"):
        S.CalibReading(anchor_id="b1", rssi_dbm=-70, x_m=1.0)
    with pytest.raises(ValidationError):
        S.CalibBatch(target_id="t", t_s=0.0, readings=[])


def test_error_report_truncates_and_checks_codes():
    e = S.ErrorReport(service="ingest", t_s=0.0, reason_code="schema", detail="x" * 2000, key="k" * 5000, source_id="bad/id")
    assert len(e.detail) == 500 and e.detail.endswith("...")
    assert len(e.key) == 1024
    assert e.source_id == "bad/id"  # kept as received
    for code in S.REASON_CODES:
        S.ErrorReport(service="ingest", t_s=0.0, reason_code=code)
    for bad in ["", "Malformed", "has space", "x" * 33, "9lives"]:
        with pytest.raises(ValidationError):
            S.ErrorReport(service="ingest", t_s=0.0, reason_code=bad)


def test_json_schema_is_exportable():
    for cls in (S.ScanReport, S.Observations, S.LosObservations, S.PoseEstimate, S.ClassifierModelInfo, S.CalibBatch, S.ErrorReport):
        schema = cls.model_json_schema()
        assert "schema_version" in schema["properties"]
