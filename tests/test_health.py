"""Beacon health (issue 8, part 3) on the simulator's failing beacons, through the real localizer handler.

blepos.tools.sim's default scenario has b17 dead all along and b12 losing 0.05 dB/s
from t = 60 s (by at most 40 dB). Here the robot patrols its 70 m route three
times (there, back, there: 1,050 s), so every place is revisited. Measured on
seeds 0-2 with the defaults of blepos.runtime.health.HealthConfig (docs/health.md has
the table):

- b17 silent on every seed;
- b12 first flagged at 485-633 s (silent or drifting), first drifting at
  557-639 s with a revisit residual of -16.1 to -23.2 dB;
- the 18 healthy beacons' revisit residuals stay within -4.4..+10.5 dB, so
  with drift_db = 10 none is ever flagged drifting, and none is degraded.
  With 2 m places instead of 4 m, one healthy beacon on seed 0 reached
  -10.2 dB (pose errors of 2-5 m put a later lap in another place).
"""

from __future__ import annotations

import numpy as np
import pytest

from blepos.wire import codec
from blepos.runtime.messages import Incoming
from blepos.runtime.health import BeaconHealthTracker, HealthConfig
from blepos.wire.keys import Keys
from blepos.engine.model import train_los_model
from blepos.core.pathloss import PathLoss
from blepos.runtime.offline import annotate_offline
from blepos.wire.schemas import BeaconHealth, Observations
from blepos.runtime.ingest import IngestHandler, IngestSettings
from blepos.runtime.localizer import LocalizerHandler, LocalizerSettings
from blepos.tools.sim import make_scenario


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


def _loop_walk(tr, offsets_db, drop_db, n_laps=8, dwell=12, noise_db=2.0, seed=0, p_nlos=lambda t: 0.0):
    """Walk a loop of places (one epoch per second, ``dwell`` epochs at each); the beacon's reading at
    place k is the site's prediction + offsets_db[k] (static shadowing) + drop_db(t) + noise, judged
    NLOS with probability p_nlos(t). Returns the report after each lap."""
    rng = np.random.default_rng(seed)
    places = [(1.0 + 4.5 * k, 0.5) for k in range(len(offsets_db))]  # each in its own 4 m cell
    t, reports = 0.0, []
    for _ in range(n_laps):
        for (x, y), off in zip(places, offsets_db):
            pred = float(tr.predicted_rssi_dbm(x, y)[0][0])
            for _ in range(dwell):
                nlos = {"a"} if rng.random() < p_nlos(t) else set()
                tr.update("t", t, x, y, 0.5, {"a": pred + off + drop_db(t) + rng.normal(0, noise_db)}, nlos)
                t += 1.0
        reports.append(tr.report()["a"])
    return reports


def test_static_shadowing_is_not_drift():
    # +-10 dB from place to place (shadowing is a property of the place): a healthy beacon stays ok, and
    # its revisit residual is near 0 although its residual swings by 20 dB along the loop
    offsets = [10.0, -10.0, 4.0, -6.0, 8.0, -9.0]
    tr = BeaconHealthTracker(["a"], [[0, 0, 1]], [(-50, 2, 1)], 1.0)
    reps = _loop_walk(tr, offsets, lambda t: 0.0)
    assert all(r["status"] == "ok" for r in reps)
    judged = [r for r in reps if r["revisit_residual_db"] is not None]
    assert len(judged) >= 4 and all(abs(r["revisit_residual_db"]) < 1.5 for r in judged)
    assert judged[-1]["revisit_cells"] == len(offsets)


def test_drift_at_revisited_places_is_flagged():
    # the same loop, the beacon losing 0.05 dB/s from t = 100 s: at the end (576 s) 23.8 dB weaker; the
    # window's comparisons (the last 200 s) are then 13.8-23.8 dB weaker than the places' first readings
    offsets = [10.0, -10.0, 4.0, -6.0, 8.0, -9.0]
    tr = BeaconHealthTracker(["a"], [[0, 0, 1]], [(-50, 2, 1)], 1.0)
    reps = _loop_walk(tr, offsets, lambda t: -0.05 * max(0.0, t - 100.0))
    assert reps[1]["status"] == "ok"  # 144 s: not judged yet (no place revisited 120 s later)
    r = reps[-1]
    assert r["status"] == "drifting" and -24.0 < r["revisit_residual_db"] < -13.5, r
    assert "weaker than before" in r["reasons"][0]


def test_more_rejections_at_revisited_places_is_degraded():
    # the same loop, strength unchanged, but from t = 200 s the classifier calls 60 % of the readings
    # NLOS (10 % before): the LOS share at the revisited places falls by 0.5 > reject_rise (0.35)
    offsets = [10.0, -10.0, 4.0, -6.0, 8.0, -9.0]
    tr = BeaconHealthTracker(["a"], [[0, 0, 1]], [(-50, 2, 1)], 1.0)
    reps = _loop_walk(tr, offsets, lambda t: 0.0, p_nlos=lambda t: 0.1 if t < 200.0 else 0.6)
    assert reps[2]["status"] == "ok"  # 216 s: the first revisits still come from before the change
    r = reps[-1]
    assert r["status"] == "degraded" and -0.65 < r["revisit_los_change"] < -0.35, r
    assert abs(r["revisit_residual_db"]) < 1.5 and "NLOS" in r["reasons"][0]
    # and the same loop with the share unchanged stays ok
    tr = BeaconHealthTracker(["a"], [[0, 0, 1]], [(-50, 2, 1)], 1.0)
    assert all(r["status"] == "ok" for r in _loop_walk(tr, offsets, lambda t: 0.0, p_nlos=lambda t: 0.1))


def test_too_few_places_give_no_verdict():
    # revisits of 3 places (min_cells 4): no verdict however large the drop
    tr = BeaconHealthTracker(["a"], [[0, 0, 1]], [(-50, 2, 1)], 1.0)
    reps = _loop_walk(tr, [0.0, 0.0, 0.0], lambda t: -0.1 * t, n_laps=20)
    assert all(r["revisit_residual_db"] is None and r["status"] == "ok" for r in reps)


@pytest.fixture(scope="module", params=[0, 1, 2])
def health(request):
    sc = make_scenario(request.param, laps=3)
    site, keys = sc.site, Keys(sc.site.site_id)
    X = np.concatenate([np.column_stack([r.rssi_dbm, r.distance_m]) for r in sc.calibration.values()])
    y = np.concatenate([np.where(r.los, 1.0, -1.0) for r in sc.calibration.values()])
    idx = np.random.default_rng(0).choice(len(y), 400, replace=False)
    # the surface over the training readings (the default): sampled out to 30 m, the GP's extrapolation
    # accepted far, weak readings and the filter got lost (5-21 m median error on these runs)
    model = train_los_model(X[idx], y[idx], PathLoss(), max_train=400, rng=np.random.default_rng(1),
                            gpc_kw={"n_restarts": 0})
    ing = IngestHandler(site, keys, IngestSettings(max_future_s=None))
    outs = []
    for scan in sc.scans:
        outs += ing.handle([Incoming(keys.scan(scan.source_id), codec.encode(scan), codec.ENCODING_MSGPACK,
                                     scan.t_s)], scan.t_s)
    outs += ing.tick(float("inf"))
    los = annotate_offline([o.message for o in outs if isinstance(o.message, Observations)], model, site, keys)
    loc = LocalizerHandler(site, keys, LocalizerSettings(spec="PFG-C", p_los=model.p_los, health_interval_s=5.0),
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
    # every 5 s of the run (1,050 s): about 210 rounds of 20 anchors
    assert 200 * 20 <= len(published) <= 212 * 20
    by_anchor = {a: [o.message for o in published if o.message.anchor_id == a] for a in last}
    assert last["b17"].status == "silent" and last["b17"].readings == 0
    # b12 (0.05 dB/s weaker from 60 s): ok until flagged, and not flagged before its drop reached
    # drift_db (10 dB, at 260 s); then drifting (by at least drift_db at 4 or more places revisited) or
    # silent (no longer heard where it should be); one of the two at the end
    b12 = by_anchor["b12"]
    first = next(k for k, m in enumerate(b12) if m.status in ("drifting", "silent"))
    assert b12[first].t_s >= 60.0 + 10.0 / 0.05
    assert all(m.status == "ok" for m in b12[:first] if m.t_s >= 60.0)
    drifting = [m for m in b12 if m.status == "drifting"]
    assert drifting and all(m.revisit_residual_db < -10.0 and m.revisit_cells >= 4 for m in drifting)
    assert last["b12"].status in ("drifting", "silent")
    # no healthy beacon is ever flagged drifting or silent, in any of the ~210 reports
    for a, msgs in by_anchor.items():
        if a not in ("b12", "b17"):
            assert not {m.status for m in msgs} & {"drifting", "silent"}, (a, [m.reasons for m in msgs])
    healthy_last = {a: m.status for a, m in last.items() if a not in ("b12", "b17")}
    assert sum(s == "ok" for s in healthy_last.values()) >= 16, healthy_last


def test_revisit_ring_keeps_the_newest_within_the_window():
    from blepos.runtime.health import _Revisits

    ring = _Revisits(capacity=5)
    assert ring.since(0.0).shape == (0, 4)
    for k in range(8):  # 8 entries into 5 slots: t = 3..7 remain
        ring.append(float(k), -float(k), float("nan"), (k, -k))
    assert sorted(ring.since(0.0)[:, 0]) == [3.0, 4.0, 5.0, 6.0, 7.0]
    assert sorted(ring.since(5.5)[:, 1]) == [-7.0, -6.0]
    assert len(set(ring.since(0.0)[:, 3])) == 5  # distinct places, negative indices included
