"""blepos.engine.selfcal: the conjugate update against the closed-form Gaussian posterior, the spec's
offset rules, state that survives a round trip, and a filter that learns a building's offset it was
never told."""

from __future__ import annotations

import numpy as np
import pytest

from blepos.core.pathloss import PathLoss
from blepos.engine import Engine, EngineParams, Geometry, parse_spec
from blepos.engine.selfcal import GAMMA_GRID, SelfCalibration, SelfCalSettings
from blepos.engine.tracker import Tracker, run_track


def _one_point_update(sc: SelfCalibration, rng, K=4, T=1):
    """An epoch whose cloud is one particle (weight 1): no errors in the regressor."""
    idx = np.tile(np.arange(K), (T, 1))
    r = rng.normal(-60.0, 5.0, (T, K))
    mask = np.ones((T, K), bool)
    s_k = np.full((T, K), 4.0)
    mu0 = rng.normal(-62.0, 3.0, (T, 1, K))
    L = np.log10(rng.uniform(1.0, 8.0, (T, 1, K)) / 1.78)
    sc.update(np.zeros(T, np.intp), idx, r, mask, s_k, mu0, L, mu0, L, np.ones((T, 1)))
    return idx, r, s_k, mu0


def test_one_epoch_update_is_the_closed_form_gaussian_posterior():
    """Prior N(0, diag(sd_off^2, sd_gain^2 ...)), y = r - mu0 = H beta + u 1 + e, u ~ N(0, tau^2),
    e ~ N(0, s^2 I): the posterior precision is Lambda0 + H' C^-1 H and its mean solves
    (Lambda0 + H' C^-1 H) beta = H' C^-1 y, C = s^2 I + tau^2 1 1' (inverted here directly; the
    module uses Sherman-Morrison). One grid value (a calibrated exponent), no down-weighting, one
    epoch per independent sample."""
    st = SelfCalSettings(huber_k=1e9, epochs_per_sample=1.0)
    K = 4
    sc = SelfCalibration(np.full(K, 2.0), fitted=True, temperature=1.0, outlier_share=0.0, settings=st)
    sc.slots([""])
    tau2 = float(sc.tau2(np.array([0]))[0])
    idx, r, s_k, mu0 = _one_point_update(sc, np.random.default_rng(3), K)
    y = r[0] - mu0[0, 0]
    H = np.column_stack([np.ones(K), np.eye(K)])
    C = np.diag(s_k[0] ** 2) + tau2 * np.ones((K, K))
    lam0 = np.diag([1 / (st.sd_offset_db / 2) ** 2] + [1 / (st.sd_gain_db / 2) ** 2] * K)  # fitted: priors halved
    lam = lam0 + H.T @ np.linalg.inv(C) @ H
    beta = np.linalg.solve(lam, H.T @ np.linalg.inv(C) @ y)
    np.testing.assert_allclose(sc.lam[0, 0], lam, rtol=1e-10)
    np.testing.assert_allclose(sc.beta[0, 0], beta, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sc.var0[0, 0], np.linalg.inv(lam)[0, 0], rtol=1e-10)


def test_without_a_calibration_the_exponent_is_a_grid_and_with_one_it_is_kept():
    sc = SelfCalibration(np.full(3, 2.5), fitted=False, temperature=8.0, outlier_share=0.05)
    np.testing.assert_allclose(sc.dgamma + 2.5, GAMMA_GRID)
    assert SelfCalibration(np.full(3, 2.5), fitted=True, temperature=8.0, outlier_share=0.05).G == 1


def test_state_round_trip_restores_the_line_and_summary():
    rng = np.random.default_rng(0)
    sc = SelfCalibration(np.full(4, 2.0), fitted=False, temperature=4.0, outlier_share=0.05)
    sc.slots(["", "other"])
    for _ in range(5):
        _one_point_update(sc, rng)
    back = SelfCalibration(np.full(4, 2.0), fitted=False, temperature=4.0, outlier_share=0.05)
    back.load_dict(sc.to_dict())
    assert back.summary("") == sc.summary("")
    np.testing.assert_allclose(back.beta, sc.beta)
    np.testing.assert_allclose(back.var0, sc.var0)
    np.testing.assert_array_equal(back.n, sc.n)
    with pytest.raises(ValueError, match="does not fit"):
        SelfCalibration(np.full(5, 2.0), fitted=False, temperature=4.0, outlier_share=0.05).load_dict(sc.to_dict())


@pytest.mark.parametrize("text, message", [
    ("PFL+per-anchor+relative+selfcal+tuned", "one offset model"),
    ("PFG+selfcal", "dB-domain"),
    ("PFL-NC+selfcal+tuned", "dB-domain"),
])
def test_specs_that_cannot_take_self_calibration_fail_at_parse(text, message):
    with pytest.raises(ValueError, match=message):
        parse_spec(text)


def test_a_filter_learns_the_offset_the_site_file_does_not_know():
    """The simulated office without its walls (its site file's path loss) with every anchor 10 dB louder than the file says
    plus gains of +-4 dB: after 4 minutes of walking, self-calibration's offset is the truth's mean offset
    within 3 dB, and its track beats the same filter that trusts the site file."""
    from blepos.tools.experiments.selfcal import Truth, building, simulate

    site = building("office").model_copy(update={"walls": ()})  # walls would bias what a no-walls mean learns
    rng = np.random.default_rng(11)
    K = len(site.anchors)
    gamma = float(np.median(EngineParams.from_site(site).global_pl.gamma))
    truth = Truth(gamma, 10.0, rng.uniform(-4.0, 4.0, K))
    t, xy, _, rssi = simulate(site, truth, rng, 240.0)
    params = EngineParams.from_site(site)
    rmse = {}
    for spec in ("PFL+per-anchor+selfcal+tuned", "PFL+per-anchor+tuned"):
        eng = Engine(spec, params, Geometry.of_site(site))
        est, _ = run_track(Tracker.from_engine(eng, np.random.default_rng(1)), t, rssi, 1)
        late = t > t[0] + 120.0
        rmse[spec] = float(np.sqrt(np.nanmean(((est[0] - xy) ** 2).sum(-1)[late])))
        if eng.selfcal is not None:
            learned = eng.selfcal.summary("run0")
    assert learned["epochs"] == len(t)
    # the level the learned line gives 5 m from an anchor, against the truth's (offset and gains trade
    # off under the gains' prior; the exponent's step moves the level at 5 m by 10 dgamma log10(5 / d0))
    L5 = np.log10(5.0 / params.global_pl.d0_m)
    level = learned["offset_db"] + np.mean(learned["gains_db"]) - 10.0 * learned["gamma_delta"] * L5
    assert abs(level - (10.0 + truth.gains_db.mean())) < 3.0, learned
    assert rmse["PFL+per-anchor+selfcal+tuned"] < rmse["PFL+per-anchor+tuned"], rmse


def test_the_live_localizer_publishes_what_it_learned_and_keeps_it_across_a_restart(tmp_path):
    """A real router and `blepos localizer` (the default spec, no model) on the simulated office whose
    anchors are 10 dB louder than its site file says: the localizer publishes SelfCalEstimate on
    selfcal/{instance}, writes --selfcal-state, and a restarted localizer starts from that state (its
    first estimate counts the earlier epochs)."""
    import threading

    import zenoh
    from zenoh_helpers import (client_config, free_port, messages, service_output, start_router, start_service,
                               stop_service, wait_alive, wait_for)

    from blepos.tools.experiments.selfcal import Truth, building, simulate
    from blepos.wire import codec
    from blepos.wire.keys import Keys
    from blepos.wire.schemas import ObsReading, Observations, SelfCalEstimate
    from blepos.wire.site import save_site

    site = building("office").model_copy(update={"walls": ()})
    rng = np.random.default_rng(4)
    truth = Truth(float(np.median(EngineParams.from_site(site).global_pl.gamma)), 10.0,
                  rng.uniform(-4.0, 4.0, len(site.anchors)))
    t, _, _, rssi = simulate(site, truth, rng, 120.0)
    ids, pl = site.anchor_ids(), site.pathloss
    keys = Keys(site.site_id)
    site_path, state = tmp_path / "site.json", tmp_path / "selfcal.json"
    save_site(site, site_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    lock, got = threading.Lock(), []

    def keep(sample):
        with lock:
            got.extend(messages(SelfCalEstimate, str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))

    def localizer():
        return start_service(["blepos.services.localizer", "--site", str(site_path), "--connect", endpoint,
                              "--log-format", "text", "--stats-interval-s", "0", "--selfcal-interval-s", "0.5",
                              "--selfcal-state", str(state), "--seed", "0"])

    def feed(session, rows):
        for i in rows:
            heard = np.flatnonzero(np.isfinite(rssi[i]))
            obs = Observations(target_id="tag", t_s=float(t[i]) + 1000.0, source_ids=("gw",), readings=tuple(
                ObsReading(anchor_id=ids[k], rssi_dbm=float(rssi[i, k]), count=1,
                           range_m=float(pl.range_m(rssi[i, k]))) for k in heard))
            if obs.readings:
                session.put(keys.obs("tag"), codec.encode(obs), encoding=codec.ENCODING_MSGPACK)

    try:
        with zenoh.open(client_config(endpoint)) as session:
            session.declare_subscriber(keys.selfcal(), keep)
            proc = localizer()
            try:
                wait_alive(session, keys, "localizer", proc=proc)
                feed(session, range(0, 60))
                assert wait_for(lambda: any(m.epochs >= 50 for m in got) and state.exists(), 60.0), \
                    service_output(proc)
            finally:
                assert stop_service(proc) == 0, service_output(proc)
            with lock:
                first = max(got, key=lambda m: m.epochs)
                got.clear()
            assert first.spec == "PFL+per-anchor+selfcal+tuned" and first.anchor_ids == tuple(ids)
            assert first.offset_db > 3.0, first  # on its way to the +10 dB the site file does not know
            proc = localizer()
            try:
                wait_alive(session, keys, "localizer", proc=proc)
                feed(session, range(60, 70))
                assert wait_for(lambda: bool(got), 60.0), service_output(proc)
                assert "self-calibration state from" in service_output(proc)
            finally:
                assert stop_service(proc) == 0, service_output(proc)
            with lock:
                again = min(got, key=lambda m: m.epochs)
            assert again.epochs > first.epochs, (first, again)
    finally:
        stop_service(router)


def test_a_group_runs_with_a_flat_prior_offset_until_its_burn_in_is_over():
    """line()'s epoch-offset precision is 0 (the flat prior of +relative) for a group's first
    burn_in_epochs epochs, then 1 / (posterior variance + tau^2)."""
    st = SelfCalSettings(burn_in_epochs=3.0)
    sc = SelfCalibration(np.full(4, 2.0), fitted=True, temperature=1.0, outlier_share=0.0, settings=st)
    sc.slots([""])
    line = PathLoss(np.full((1, 1, 4), -60.0), np.full((1, 1, 4), 2.0), np.full((1, 1, 4), 4.0), 1.78)
    idx = np.arange(4)[None]
    rng = np.random.default_rng(1)
    precs = []
    for _ in range(5):
        precs.append(float(sc.line(np.zeros(1, np.intp), idx, line)[1][0, 0, 0]))
        _one_point_update(sc, rng)
    assert precs[:3] == [0.0, 0.0, 0.0] and min(precs[3:]) > 0.0
    slot = np.zeros(1, np.intp)
    j = sc.best(slot)[0]
    now = float(sc.line(slot, idx, line)[1][0, 0, 0])
    assert now == pytest.approx(1.0 / (sc.var0[0, j] + sc.tau2(slot)[0]))
