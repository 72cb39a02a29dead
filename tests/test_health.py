"""Beacon health (issue 8, part 3) on the simulator's failing beacons, through the real localizer handler.

blepos.sim's default scenario (seed 0) has b17 dead all along and b12 losing
0.05 dB/s from t = 60 s (14.5 dB by the end, 350 s). Measured with the
defaults of blepos.health.HealthConfig: b17 silent (unheard for 22 s where the
pose says it should be heard), b12 drifting (residual 8 dB below its
baseline); of the 18 healthy beacons 13 ok, none silent, 1 degraded and 4
drifting (false alarms: their residuals at LOS positions swing 6-11 dB as the
robot passes people and shadowing, see the report in the commit).
"""

from __future__ import annotations

import numpy as np
import pytest

from blepos import codec
from blepos.bus import Incoming
from blepos.health import BeaconHealthTracker, HealthConfig
from blepos.keys import Keys
from blepos.model import train_los_model
from blepos.pathloss import PathLossModel
from blepos.pipeline import annotate_offline
from blepos.schemas import BeaconHealth, Observations
from blepos.services.ingest.handler import IngestHandler, IngestSettings
from blepos.services.localizer.handler import LocalizerHandler, LocalizerSettings
from blepos.sim import make_scenario


def test_silence_counts_only_where_expected():
    tr = BeaconHealthTracker(["a", "b"], [[0, 0, 1], [100, 0, 1]], [(-60, 2, 1)] * 2, 1.0,
                             HealthConfig(silent_after_s=5.0, audible_dbm=-80.0))
    for k in range(20):  # at (1, 0): a is near (heard nothing), b is 99 m away (-100 dBm: not expected)
        tr.update("t", float(k), 1.0, 0.0, 0.5, {}, None)
    rep = tr.report()
    assert rep["a"]["status"] == "silent" and rep["a"]["unheard_expected_s"] == pytest.approx(19.0)
    assert rep["b"]["status"] == "unknown"
    tr.update("t", 20.0, 1.0, 0.0, 0.5, {"a": -60.0}, None)
    assert tr.report()["a"]["status"] == "ok"
    # an uncertain pose says nothing
    tr.update("t", 40.0, 1.0, 0.0, 5.0, {}, None)
    assert tr.report()["a"]["unheard_expected_s"] == 0.0 and tr.epochs_ignored == 1


def test_drift_below_baseline_is_flagged():
    tr = BeaconHealthTracker(["a"], [[0, 0, 1]], [(-60, 2, 1)], 1.0, HealthConfig(baseline_n=50, tau_s=10.0))
    rng = np.random.default_rng(0)
    pred = float(tr.predicted_rssi_dbm(3.0, 0.0)[0][0])
    for k in range(400):
        drop = -0.05 * max(0.0, k - 100)  # 0.05 dB per epoch (1 s) after 100 s: 15 dB at the end
        tr.update("t", float(k), 3.0, 0.0, 0.5, {"a": pred + drop + rng.normal(0, 2)}, set())
        if k == 150:
            assert tr.report()["a"]["status"] == "ok"  # 2.5 dB below: within drift_db
    r = tr.report()["a"]
    assert r["status"] == "drifting" and r["residual_db"] - r["residual_baseline_db"] < -10.0


@pytest.fixture(scope="module")
def health():
    sc = make_scenario(0)
    site, keys = sc.site, Keys(sc.site.site_id)
    X = np.concatenate([np.column_stack([r.rssi_dbm, r.distance_m]) for r in sc.calibration.values()])
    y = np.concatenate([np.where(r.los, 1.0, -1.0) for r in sc.calibration.values()])
    idx = np.random.default_rng(0).choice(len(y), 400, replace=False)
    model = train_los_model(X[idx], y[idx], PathLossModel(), max_train=400, rng=np.random.default_rng(1),
                            gpc_kw={"n_restarts": 0})
    ing = IngestHandler(site, keys, IngestSettings(max_future_s=None))
    outs = []
    for scan in sc.scans:
        outs += ing.handle([Incoming(keys.scan(scan.source_id), codec.encode(scan), codec.ENCODING_MSGPACK,
                                     scan.t_s)], scan.t_s)
    outs += ing.tick(float("inf"))
    los = annotate_offline([o.message for o in outs if isinstance(o.message, Observations)], model, site, keys)
    loc = LocalizerHandler(site, keys, LocalizerSettings(variant="PFG-C", p_los=model.p_los, health_interval_s=5.0),
                           rng=np.random.default_rng(0))
    published = []
    for m in los:
        out = loc.handle([Incoming(m.key_expr(keys), codec.encode(m), codec.ENCODING_MSGPACK, m.t_s)], m.t_s)
        out += loc.tick(m.t_s)
        published += [o for o in out if isinstance(o.message, BeaconHealth)]
    return sc, published, keys


def test_failing_beacons_of_the_simulator(health):
    sc, published, keys = health
    last = {o.message.anchor_id: o.message for o in published}
    assert set(last) == set(sc.site.anchor_ids())
    assert all(o.key == keys.health(o.message.anchor_id) for o in published)
    # every 5 s of the run (350 s): about 70 rounds of 20 anchors
    assert 60 * 20 <= len(published) <= 72 * 20
    status = {a: m.status for a, m in last.items()}
    assert status["b17"] == "silent" and last["b17"].readings == 0
    assert status["b12"] == "drifting"
    healthy = {a: s for a, s in status.items() if a not in ("b12", "b17")}
    assert "silent" not in healthy.values()
    assert sum(s == "ok" for s in healthy.values()) >= 12, healthy
    # b12 was ok before its drift had built up (baseline from its first readings)
    b12 = [o.message for o in published if o.message.anchor_id == "b12"]
    assert next(m for m in b12 if m.t_s >= 60.0).status == "ok"
