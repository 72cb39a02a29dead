"""Online retraining in the classifier (issue 8, part 1): buffer, hold-out, the handler's switch and rollback.

Real models throughout: the simulator's calibration rounds (blepos.tools.sim) train
a small dense model; the handler retrains it on calib batches in its thread.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from zenoh_helpers import messages, router  # noqa: F401 - router is a pytest fixture

from blepos.wire import codec
from blepos.runtime.messages import Incoming
from blepos.wire.keys import Keys
from blepos.engine.model import LosModel, train_los_model
from blepos.runtime.retrain import CalibBuffer, RetrainConfig, accept, holdout_mask, retrain
from blepos.core.pathloss import PathLoss
from blepos.wire.schemas import CalibBatch, CalibReading, ClassifierModelInfo, LosObservations, ObsReading, Observations
from blepos.runtime.classifier import ClassifierHandler, ClassifierSettings
from blepos.tools.sim.calibration import calibration_rounds
from blepos.tools.sim.office import office_site
from blepos.tools.sim.propagation import RadioModel
from blepos.core.surface import DecisionSurface


@pytest.fixture(scope="module")
def site():
    return office_site()


@pytest.fixture(scope="module")
def readings():
    """The three simulated calibration rounds, interleaved in small chunks as a robot would stream them."""
    rounds = calibration_rounds(np.random.default_rng(7), RadioModel())
    parts = [r.to_batch().readings for r in rounds.values()]
    out, chunk = [], 25
    for i in range(0, max(map(len, parts)), chunk):
        for p in parts:
            out += p[i:i + chunk]
    return out


@pytest.fixture(scope="module")
def model(readings):
    X = np.array([[r.rssi_dbm, r.distance_m] for r in readings])
    y = np.array([1.0 if r.los else -1.0 for r in readings])
    idx = np.random.default_rng(0).choice(len(y), 200, replace=False)
    return train_los_model(X[idx], y[idx], PathLoss(), max_train=200, rng=np.random.default_rng(1),
                           gpc_kw={"n_restarts": 0})


def _batches(readings, n=500, target="robot"):
    return [CalibBatch(target_id=target, t_s=1.0 + i, readings=tuple(readings[i:i + n]))
            for i in range(0, len(readings), n)]


def _item(keys, msg):
    return Incoming(msg.key_expr(keys), codec.encode(msg), codec.ENCODING_MSGPACK, 0.0)


def _obs(t_s=1.0):
    return Observations(target_id="phone", t_s=t_s, readings=(
        ObsReading(anchor_id="b01", rssi_dbm=-62.0, count=3, range_m=2.0),
        ObsReading(anchor_id="b02", rssi_dbm=-85.0, count=2, range_m=9.0)))


def _settings(tmp_path, **kw):
    base = dict(retrain_min_new=2000, dense_max=1500, n_inducing=60, models_dir=tmp_path / "models")
    return ClassifierSettings(**{**base, **kw})


# ------------------------------------------------------------------ buffer / hold-out


def test_buffer_is_bounded_and_counts(site):
    cfg = RetrainConfig(buffer_max=10)
    buf = CalibBuffer(site, cfg)
    rs = [CalibReading(anchor_id="b01", rssi_dbm=-70.0, distance_m=3.0, los=True) for _ in range(12)]
    # the true position gives distance and label from the site's geometry; an unknown anchor cannot
    rs += [CalibReading(anchor_id="b01", rssi_dbm=-70.0, x_m=5.0, y_m=3.0),
           CalibReading(anchor_id="nope", rssi_dbm=-70.0, x_m=5.0, y_m=3.0),
           CalibReading(anchor_id="b01", rssi_dbm=-70.0, distance_m=3.0)]
    assert buf.add(CalibBatch(target_id="r", t_s=0.0, readings=tuple(rs))) == 13
    assert len(buf) == 10 and buf.evicted == 3 and buf.seq == 13 and buf.new_since_train == 13
    assert buf.skipped_by_reason == {"unknown_anchor": 1, "no_label": 1}
    a = buf.arrays()
    assert list(a["seq"]) == list(range(3, 13))
    a0 = site.anchors[site.anchor_index()["b01"]]
    d = np.sqrt((5.0 - a0.x_m) ** 2 + (3.0 - a0.y_m) ** 2 + (a0.z_m - site.receiver_height_m) ** 2)
    assert a["distance_m"][-1] == pytest.approx(d)
    buf.mark_trained(buf.seq)
    assert buf.new_since_train == 0


def test_holdout_blocks_are_stable_and_a_fifth():
    cfg = RetrainConfig(block_n=50, holdout_every=5)
    seq = np.arange(10_000)
    m = holdout_mask(seq, cfg)
    assert m.mean() == pytest.approx(0.2)
    # the same reading is held out whatever window of the stream is looked at
    assert np.array_equal(holdout_mask(seq[3_333:], cfg), m[3_333:])
    assert not m[:200].any() and m[200:250].all()


def test_accept_rule():
    assert accept(0.90, 0.91, 0.02) and not accept(0.88, 0.91, 0.02) and not accept(float("nan"), 0.5, 0.02)


def test_retrain_uses_sparse_above_dense_max(site, readings, model):
    buf = CalibBuffer(site, RetrainConfig())
    for b in _batches(readings):
        buf.add(b)
    res = retrain(buf.arrays(), model, RetrainConfig(dense_max=1500, n_inducing=60), rng=np.random.default_rng(0))
    assert res.accepted, res.facts()
    assert res.candidate.summary["classifier"] == "sparse-fitc-ep"
    assert res.n_train + res.n_holdout == len(buf) or res.n_holdout == RetrainConfig().holdout_recent_n
    # the candidate's AUC on the held-out blocks, recomputed independently of retrain()
    held = holdout_mask(buf.arrays()["seq"], RetrainConfig())
    a = buf.arrays()
    iv = np.nonzero(held)[0][-RetrainConfig().holdout_recent_n:]
    from blepos.core.metrics import roc_auc

    p = res.candidate.los_probability(a["rssi_dbm"][iv], a["distance_m"][iv])
    assert res.auc_candidate == pytest.approx(roc_auc(np.where(a["los"][iv], 1, -1), p))
    assert res.auc_candidate > 0.8


# ------------------------------------------------------------------ the handler


def test_handler_retrains_in_background_and_switches(site, readings, model, tmp_path):
    keys = Keys(site.site_id)
    h = ClassifierHandler(model, site, keys, _settings(tmp_path))
    v0 = h.model_version
    out = h.handle([_item(keys, _obs(1.0))], 1.0)
    assert [o.message.model_version for o in out] == [v0]
    batches = _batches(readings)
    for b in batches[:3]:  # 1,500 readings: not enough yet
        assert h.handle([_item(keys, b)], 2.0) == []
    assert not h.retraining and h.counters()["calib_readings"] == 1500
    h.handle([_item(keys, b) for b in batches[3:]], 3.0)
    assert h.retraining  # started by the batch that crossed 2,000
    # obs are annotated while it trains, with the old model
    out = h.handle([_item(keys, _obs(2.0))], 3.0)
    assert out[0].message.model_version == v0
    assert h.wait_retrain(120.0)
    out = h.tick(4.0)
    assert len(out) == 1 and isinstance(out[0].message, ClassifierModelInfo)
    info = out[0].message
    v1 = info.model_version
    assert v1 != v0 and out[0].key == keys.model_classifier() and h.model_version == v1
    assert h.counters()["models_accepted"] == 1 and h.counters()["fallback_version"] == v0
    assert h.info() == info
    los = h.handle([_item(keys, _obs(3.0))], 5.0)[0].message
    assert isinstance(los, LosObservations) and los.model_version == v1
    # its curves are the new model's
    np.testing.assert_allclose(los.curves_array(), np.clip(h.model.curves(np.array([-62.0, -85.0]), h.grid), 0, 1),
                               rtol=0, atol=0.5 / 65535 + 1e-12)  # uint16 on the wire
    # on disk: both models with metadata, the new one loads back with its version and summary
    d = tmp_path / "models"
    meta = json.loads((d / f"{v1}.json").read_text())
    assert meta["parent_version"] == v0 and meta["accepted"] and meta["summary"]["online"]
    assert meta["auc_candidate"] >= meta["auc_current"] - 0.02
    back = LosModel.load(d / f"{v1}.npz")
    assert back.version == v1 and back.summary["n_train"] == meta["n_train"]
    assert (d / f"{v0}.npz").exists()
    events = [json.loads(s)["event"] for s in (d / "history.jsonl").read_text().splitlines()]
    assert events == ["initial", "accepted"]
    # roll back by hand: the old version is back and announced
    out = h.rollback("operator")
    assert out.message.model_version == v0 and h.model_version == v0 and h.fallback is None


def test_candidate_worse_on_holdout_is_rejected(site, readings, model, tmp_path):
    """Labels flipped in the training blocks only: the candidate learns NLOS as LOS and its held-out
    AUC falls far below the current model's; it is rejected with reason auc_drop, the model stays."""
    keys = Keys(site.site_id)
    cfg = RetrainConfig()
    held = holdout_mask(np.arange(len(readings)), cfg)
    bad = [r if held[i] else r.model_copy(update={"los": not r.los}) for i, r in enumerate(readings)]
    h = ClassifierHandler(model, site, keys, _settings(tmp_path, models_dir=None))
    v0 = h.model_version
    h.handle([_item(keys, b) for b in _batches(bad)], 1.0)
    assert h.wait_retrain(120.0)
    assert h.tick(2.0) == []
    c = h.counters()
    assert c["candidates_rejected"] == 1 and c["candidates_rejected_by_reason"] == {"auc_drop": 1}
    assert h.model_version == v0 and h.last_retrain["auc_candidate"] < h.last_retrain["auc_current"] - 0.02


def test_holdout_of_one_class_is_no_decision(site, readings, model, tmp_path):
    keys = Keys(site.site_id)
    h = ClassifierHandler(model, site, keys, _settings(tmp_path, models_dir=None, retrain_min_new=300))
    los_only = [r for r in readings if r.los][:400]
    h.handle([_item(keys, b) for b in _batches(los_only)], 1.0)
    assert h.wait_retrain(60.0)
    assert h.tick(2.0) == []
    assert h.counters()["candidates_rejected_by_reason"] == {"holdout_one_class": 1}


def test_failing_model_rolls_back_to_the_fallback(site, model, tmp_path):
    """A model whose surface is NaN fails on valid input: the obs is reported, the handler
    switches back to the previous model, announces it, and annotates the obs with it."""
    keys = Keys(site.site_id)
    h = ClassifierHandler(model, site, keys, _settings(tmp_path, models_dir=None))
    v0 = h.model_version
    s = model.surface
    surface = DecisionSurface(s.P.copy(), s.rssi_grid, s.distance_grid)
    broken = LosModel(model.classifier, surface, model.pathloss, 0.5, summary={"n_train": 1})
    h._switch(broken)
    assert h.model_version == broken.version != v0
    surface.P[:] = np.nan  # corrupted after the switch (past every check): it now fails on valid input
    out = h.handle([_item(keys, _obs())], 1.0)
    kinds = [type(o.message).__name__ for o in out]
    assert kinds == ["ErrorReport", "ClassifierModelInfo", "LosObservations"]
    assert out[0].message.reason_code == "internal"
    assert out[1].message.model_version == v0 and out[2].message.model_version == v0
    assert h.counters()["rollbacks"] == 1 and h.model_version == v0


def test_bad_calib_is_rejected_with_a_reason(site, model, tmp_path):
    keys = Keys(site.site_id)
    h = ClassifierHandler(model, site, keys, _settings(tmp_path, models_dir=None))
    out = h.handle([Incoming(keys.calib("robot"), b"\xc1", codec.ENCODING_MSGPACK, 0.0)], 1.0)
    assert out[0].message.reason_code == "malformed"
    b = CalibBatch(target_id="r", t_s=0.0, readings=(CalibReading(anchor_id="zz", rssi_dbm=-70.0, x_m=1.0, y_m=1.0),))
    out = h.handle([_item(keys, b)], 1.0)
    assert out[0].message.reason_code == "unknown_anchor" and h.counters()["rejected"] == 2


# ------------------------------------------------------------------ real process, real router


@pytest.mark.integration
def test_classifier_process_retrains_from_calib_stream(router, site, readings, model, tmp_path):  # noqa: F811
    """The classifier service on a real router: calib batches in, a new model version out on
    model/classifier, and los messages switching from the old version to the new one."""
    import threading
    import time

    import zenoh
    from zenoh_helpers import client_config, service_output, start_service, stop_service, wait_alive, wait_for

    from blepos.wire.site import save_site

    keys = Keys(site.site_id)
    site_path, model_path, models_dir = tmp_path / "site.json", tmp_path / "m.npz", tmp_path / "models"
    save_site(site, site_path)
    model.save(model_path)
    v0 = model.version
    proc = start_service(["blepos.services.classifier", "--site", str(site_path), "--model", str(model_path),
                          "--connect", router, "--log-format", "text", "--stats-interval-s", "0",
                          "--retrain-min-new", "3000", "--n-inducing", "60", "--models-dir", str(models_dir)])
    lock = threading.Lock()
    infos, los = [], []

    def keep(store, cls):
        def cb(sample):
            with lock:
                store.extend(messages(cls, str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))
        return cb

    try:
        with zenoh.open(client_config(router)) as session:
            subs = [session.declare_subscriber(keys.model_classifier(), keep(infos, ClassifierModelInfo)),
                    session.declare_subscriber(keys.los_all(), keep(los, LosObservations))]
            wait_alive(session, keys, "classifier", proc=proc)
            t = [0.0]

            def put_obs():
                t[0] += 1.0
                session.put(keys.obs("phone"), codec.encode(_obs(t[0])), encoding=codec.ENCODING_MSGPACK)

            assert wait_for(lambda: (put_obs(), bool(los))[1], 30.0, interval=0.2), service_output(proc)
            for b in _batches(readings):
                session.put(keys.calib(b.target_id), codec.encode(b), encoding=codec.ENCODING_MSGPACK)
                put_obs()

            def switched():
                put_obs()
                with lock:
                    return any(i.model_version != v0 for i in infos) and los[-1].model_version != v0

            assert wait_for(switched, 120.0, interval=0.2), service_output(proc)
            for s in subs:
                s.undeclare()
    finally:
        code = stop_service(proc)
    assert code == 0, service_output(proc)
    with lock:
        v1 = next(i.model_version for i in infos if i.model_version != v0)
        versions = [m.model_version for m in los]
    # in arrival order: the old version, then the new one, never back
    first_new = versions.index(v1)
    assert set(versions[:first_new]) == {v0} and set(versions[first_new:]) == {v1}
    assert (models_dir / f"{v1}.npz").exists() and (models_dir / f"{v1}.json").exists()
    assert LosModel.load(models_dir / f"{v1}.npz").version == v1
