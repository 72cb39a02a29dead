"""Classifier handler without Zenoh: curves match the model's surface, bad input is reported."""

from __future__ import annotations

import numpy as np
import pytest

from blepos.wire import codec
from blepos.tools.bench.core import synthetic_los_dataset
from blepos.runtime.messages import Incoming
from blepos.wire.keys import Keys
from blepos.engine.model import LosModel, train_los_model
from blepos.core.pathloss import PathLoss
from blepos.wire.schemas import Bundle, ClassifierModelInfo, ErrorReport, LosObservations, ObsReading, Observations
from blepos.services.classifier import ClassifierHandler, ClassifierSettings
from blepos.wire.site import Anchor, Bounds, Site


@pytest.fixture(scope="module")
def model():
    r = np.random.default_rng(3)
    X, y = synthetic_los_dataset(200, r)
    return train_los_model(X, y, PathLoss(), max_train=200, rng=r, gpc_kw={"n_restarts": 0})


@pytest.fixture(scope="module")
def site():
    return Site(site_id="s", anchors=[Anchor(id="b1", x_m=0, y_m=0, z_m=2), Anchor(id="b2", x_m=8, y_m=0, z_m=2)],
                bounds=Bounds(xmin_m=0, xmax_m=8, ymin_m=0, ymax_m=6))


def _obs(rssi=(-60.0, -80.0)):
    return Observations(target_id="t1", t_s=10.0, source_ids=("t1",), readings=tuple(
        ObsReading(anchor_id=f"b{k + 1}", rssi_dbm=v, count=1, range_m=3.0) for k, v in enumerate(rssi)))


def test_curves_are_the_surface_slices(model, site):
    keys = Keys("s")
    h = ClassifierHandler(model, site, keys, ClassifierSettings(wire_step_m=0.25))
    obs = _obs()
    out = h.handle([Incoming(keys.obs("t1"), codec.encode(obs), codec.ENCODING_MSGPACK, 0.0)], 0.0)
    assert len(out) == 1 and out[0].key == keys.los("t1")
    los = out[0].message
    assert isinstance(los, LosObservations) and los.model_version == model.version
    grid = los.distance_grid.values()
    # the site diagonal (10 m, plus 1 m height and 2 m margin) bounds the grid
    assert grid[0] == 0.0 and 12.0 <= grid[-1] <= 12.5
    for k, r in enumerate(obs.readings):
        np.testing.assert_allclose(los.curves_array()[k], model.los_probability(r.rssi_dbm, grid),
                                   rtol=0, atol=0.5 / 65535 + 1e-12)  # uint16 on the wire
    assert los.observations() == obs


def test_bad_payload_is_reported_and_counted(model, site):
    keys = Keys("s")
    h = ClassifierHandler(model, site, keys)
    out = h.handle([Incoming(keys.obs("t1"), b"\xc1garbage", codec.ENCODING_MSGPACK, 0.0)], 5.0)
    assert len(out) == 1 and isinstance(out[0].message, ErrorReport)
    assert out[0].key == keys.errors("classifier") and out[0].message.reason_code == "malformed"
    assert h.counters()["rejected"] == 1 and h.counters()["los_published"] == 0


def test_model_info_round_trips_and_swaps(model, site, tmp_path):
    keys = Keys("s")
    h = ClassifierHandler(model, site, keys)
    info = h.info()
    back = codec.decode(ClassifierModelInfo, codec.encode(info))
    np.testing.assert_allclose(back.surface_array(), model.surface.P)
    assert back.model_version == model.version and back.p_los == pytest.approx(model.p_los)
    # a saved and re-loaded model has the same version; swapping changes what los carries
    path = model.save(tmp_path / "m.npz")
    again = LosModel.load(path)
    assert again.version == model.version
    again.p_los = 0.123
    h.set_model(again)
    assert h.model_version != model.version
    los = h.annotate(_obs())
    assert los.model_version == h.model_version


def test_a_bundle_of_obs_is_annotated_as_the_same_obs_one_by_one(model, site):
    keys = Keys("s")
    obs = [Observations(**{**_obs((-60.0 - i, -80.0)).columns(), "target_id": f"t{i}"}) for i in range(5)]
    one_by_one = ClassifierHandler(model, site, keys).handle(
        [Incoming(keys.obs(o.target_id), codec.encode(o), codec.ENCODING_MSGPACK, 0.0) for o in obs], 0.0)
    bundle = Bundle(items=tuple((o.target_id, codec.encode(o)) for o in obs))
    h = ClassifierHandler(model, site, keys)
    bad = Incoming(keys.bundle("obs", "ing"), b"\xc1", codec.ENCODING_MSGPACK, 0.0)
    out = h.handle([bad, Incoming(keys.bundle("obs", "ing"), codec.encode(bundle), codec.ENCODING_MSGPACK, 0.0)],
                   0.0)
    err, los = out[0].message, out[1:]
    assert isinstance(err, ErrorReport) and err.reason_code == "malformed" and err.key == keys.bundle("obs", "ing")
    assert [(o.key, o.message) for o in los] == [(o.key, o.message) for o in one_by_one] and len(los) == 5
    c = h.counters()
    assert (c["obs_received"], c["los_published"], c["rejected"]) == (5, 5, 1)
