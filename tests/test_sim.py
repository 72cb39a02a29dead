"""The radio simulator (blepos.tools.sim): its statistics against the model it claims, and its files.

Every stochastic test passes for any seed: tolerances are >= 4 standard
deviations of the estimate, computed from the simulated noise where it matters.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from blepos.core import geometry
from blepos.core.pathloss import fit_pathloss
from blepos.wire.recording import read_recording
from blepos.wire.site import Anchor, Bounds, Site, Wall, load_site
from blepos.tools.sim import (
    DEFAULT_FAILURES,
    TARGET_RANGES,
    Failure,
    RadioModel,
    calibration_rounds,
    clearance_m,
    make_scenario,
    office_site,
    path_length_m,
    random_walk,
    receiver_scan_times,
    rician_fading_db,
    rician_log_mean_db,
    reading_statistics,
    robot_trajectory,
    scenario_radio,
    shadowing_field,
    simulate_links,
    simulate_scans,
    write_scenario,
)
from blepos.tools.sim.propagation import nlos_loss_db
from blepos.tools.sim.scenario import main as sim_main

QUIET = RadioModel(shadow_sigma_db=0.0, fading=False, n_people=0, p_receive=1.0)


@functools.lru_cache(maxsize=2)
def scenario(seed: int):
    """The default scenario, simulated once per seed for the tests that only read it."""
    return make_scenario(seed)


def open_site(anchors, walls=(), size=(30.0, 30.0), z_rx=1.0) -> Site:
    return Site(
        site_id="t",
        anchors=tuple(Anchor(id=f"a{k}", x_m=x, y_m=y, z_m=z) for k, (x, y, z) in enumerate(anchors)),
        bounds=Bounds(xmin_m=0.0, xmax_m=size[0], ymin_m=0.0, ymax_m=size[1]),
        walls=tuple(Wall(x1_m=a, y1_m=b, x2_m=c, y2_m=d, attenuation_db=att) for a, b, c, d, att in walls),
        receiver_height_m=z_rx,
    )


# --------------------------------------------------------------------------- fading and shadowing


def test_rician_log_mean_matches_monte_carlo(rng):
    # closed form E[10 log10 |h|^2] (Rayleigh: -10 gamma_E / ln 10 = -2.507 dB) vs 200k draws;
    # the dB spread is <= 5.57 dB, so the sample mean's sd is <= 0.0125 dB
    assert rician_log_mean_db(0.0) == pytest.approx(-2.5068, abs=1e-4)
    for k in (0.0, 1.0, 4.0, 20.0):
        f = rician_fading_db(rng, k, (200_000,))
        assert f.mean() == pytest.approx(rician_log_mean_db(k), abs=0.06)
        assert f.std() == pytest.approx(RadioModel(k_los=k).fading_sd_db(), rel=0.02)
    # Rayleigh power in dB has sd pi / sqrt(6) * 10 / ln 10
    assert RadioModel(k_los=0.0).fading_sd_db() == pytest.approx(np.pi / np.sqrt(6) * 10 / np.log(10), rel=1e-3)


def test_shadowing_correlation_decays_with_distance(rng):
    sigma, dc = 3.0, 3.0
    b = Bounds(xmin_m=0.0, xmax_m=60.0, ymin_m=0.0, ymax_m=60.0)
    F = shadowing_field(rng, b, 10, sigma, dc, 0.25)
    n = 4000
    p = rng.uniform(10.0, 50.0, (n, 2))
    th = rng.uniform(0.0, 2 * np.pi, n)
    u = np.column_stack([np.cos(th), np.sin(th)])
    f0 = F.at(p)
    rho = {d: float(np.mean(f0 * F.at(p + d * u)) / sigma**2) for d in (0.5, 10.0)}
    # about 100 independent patches per field x 10 fields: sd of each estimate ~0.05
    assert rho[0.5] > rho[10.0] + 0.5
    assert rho[0.5] == pytest.approx(np.exp(-0.5 / dc), abs=0.15)  # Gudmundson exp(-d / d_corr)
    assert abs(rho[10.0]) < 0.2  # exp(-10/3) = 0.036
    assert f0.std() == pytest.approx(sigma, rel=0.2)


# --------------------------------------------------------------------------- path loss


def _slope_sd(X: np.ndarray, pos: np.ndarray, beacon: np.ndarray, radio: RadioModel) -> np.ndarray:
    """Sd of the least-squares (a, gamma) under the simulator's noise: shadowing correlated
    exp(-|dx| / d_corr) within a beacon's field, independent fading and quantisation."""
    Ainv = np.linalg.solve(X.T @ X, X.T)  # (2, n)
    cov = np.zeros((2, 2))
    for k in np.unique(beacon):
        m = beacon == k
        D = np.linalg.norm(pos[m, None, :] - pos[None, m, :], axis=-1)
        S = radio.shadow_sigma_db**2 * np.exp(-D / radio.shadow_decorr_m)
        cov += Ainv[:, m] @ S @ Ainv[:, m].T
    cov += (radio.fading_sd_db() ** 2 + 1.0 / 12.0) * Ainv @ Ainv.T
    return np.sqrt(np.diag(cov))


def test_pathloss_slope_recovered_from_simulated_los(rng):
    # open floor, 16 beacons at the receiver's height, 150 random positions, full LOS noise
    g = np.linspace(3.0, 27.0, 4)
    site = open_site([(x, y, 1.0) for x in g for y in g])
    radio = RadioModel(n_people=0, p_receive=1.0)
    xy = rng.uniform(0.0, 30.0, (150, 2))
    L = simulate_links(site, np.zeros(len(xy)), xy, radio, rng)
    # up to 20 m the mean is >= 4 sd above the -100 dBm cut: censoring is negligible
    keep = L.heard & (L.distance_m >= 0.5) & (L.distance_m <= 20.0)
    m, k = np.nonzero(keep)
    fit = fit_pathloss(L.rssi_dbm[m, k], L.distance_m[m, k], d0_m=radio.d0_m)
    X = np.column_stack([np.ones(len(m)), -10.0 * np.log10(L.distance_m[m, k] / radio.d0_m)])
    sd_a, sd_gamma = _slope_sd(X, xy[m], k, radio)
    # a 4-sd tolerance from the exact covariance of the simulated noise (about 0.1 in gamma)
    assert abs(fit.model.gamma - 1.72) < 4 * sd_gamma, (fit.model.gamma, sd_gamma)
    assert abs(fit.model.a_dbm + 64.53) < 4 * sd_a, (fit.model.a_dbm, sd_a)
    assert sd_gamma < 0.1
    # the fitted spread is shadowing and fading together
    assert fit.sigma_db == pytest.approx(radio.pathloss_model().sigma_db, rel=0.15)


def test_calibration_rounds_set_up(rng):
    rounds = calibration_rounds(rng)
    assert set(rounds) == {"round1_los", "round1_nlos", "round2_los"}
    for name, r in rounds.items():
        assert set(r.anchor_id) == {f"b0{k}" for k in range(1, 7)}
        assert r.along_m.min() >= 0.5 and r.along_m.max() <= 10.5 and np.ptp(r.along_m) > 9.5
        # co-located beacons (0.1 m circle), same height: distance = along +- 0.1 m
        assert np.all(np.abs(r.distance_m - r.along_m) <= 0.1 + 1e-9)
        assert np.all(r.rssi_dbm == np.round(r.rssi_dbm))
        assert np.all(r.los == (name != "round1_nlos"))  # labels from the geometry
        # about 7 scans/s x 6 beacons x 50 s (x 0.95 received)
        assert 1700 < len(r) < 2300
        b = r.to_batch()
        assert len(b.readings) == len(r) and b.target_id == name.replace("_", "-")
    assert rounds["round2_los"].t_s.min() >= 86400.0 > rounds["round1_nlos"].t_s.max()
    assert rounds["round1_nlos"].t_s.min() > rounds["round1_los"].t_s.max()


def test_calibration_slope_within_its_shadowing_uncertainty(rng):
    # Round I and Round II LOS pooled: one 10 m line pins gamma only to the few independent
    # shadowing values along it; the tolerance is 4 sd of the exact covariance (co-located
    # beacons share half their shadowing variance; the two days are independent)
    radio = RadioModel()
    rounds = calibration_rounds(rng, radio)
    los = [rounds["round1_los"], rounds["round2_los"]]
    rssi = np.concatenate([r.rssi_dbm for r in los])
    d = np.concatenate([r.distance_m for r in los])
    fit = fit_pathloss(rssi, d, d0_m=radio.d0_m)
    X = np.column_stack([np.ones(len(d)), -10.0 * np.log10(d / radio.d0_m)])
    Ainv = np.linalg.solve(X.T @ X, X.T)
    day = np.concatenate([np.full(len(r), i) for i, r in enumerate(los)])
    beacon = np.concatenate([r.anchor_id for r in los])
    x = np.concatenate([r.along_m for r in los])
    S = radio.shadow_sigma_db**2 * np.exp(-np.abs(x[:, None] - x[None, :]) / radio.shadow_decorr_m)
    S *= (day[:, None] == day[None, :]) * np.where(beacon[:, None] == beacon[None, :], 1.0, 0.5)
    S[np.diag_indices_from(S)] += radio.fading_sd_db() ** 2 + 1.0 / 12.0
    sd_gamma = float(np.sqrt((Ainv @ S @ Ainv.T)[1, 1]))
    assert abs(fit.model.gamma - 1.72) < 4 * sd_gamma, (fit.model.gamma, sd_gamma)
    assert sd_gamma > 5 * fit.gamma_se  # the naive i.i.d. standard error is far too small here


# --------------------------------------------------------------------------- walls, LOS, NLOS


def test_wall_crossings_on_hand_made_geometry(rng):
    walls = [(2, 0, 2, 4, 3.0), (4, 0, 4, 2.5, 5.0), (6, 0, 6, 4, 12.0)]
    site = open_site([(0.5, 2.0, 1.0)], walls=walls, size=(10.0, 4.0))
    rx = np.array([[1.5, 2.0], [3.0, 2.0], [5.0, 2.0], [8.0, 2.0], [8.0, 3.9], [2.0, 1.0]])
    n_walls = [0, 1, 2, 3, 2, 0]  # (8, 3.9) passes above the short wall; (2, 1) ends on a wall
    att_db = [0.0, 3.0, 8.0, 20.0, 15.0, 0.0]
    L = simulate_links(site, np.zeros(len(rx)), rx, QUIET, rng)
    np.testing.assert_array_equal(L.walls_crossed[:, 0], n_walls)
    np.testing.assert_array_equal(L.los[:, 0], np.array(n_walls) == 0)
    np.testing.assert_allclose(L.wall_db[:, 0], att_db)
    np.testing.assert_array_equal(L.walls_crossed[:, 0], site.walls_crossed(rx, np.array([0.5, 2.0])))
    np.testing.assert_allclose(L.rssi_true_dbm[:, 0], QUIET.mean_rssi_dbm(L.distance_m[:, 0]) - att_db)
    np.testing.assert_allclose(L.rssi_dbm[:, 0], np.round(L.rssi_true_dbm[:, 0]))


def test_nlos_weaker_than_los_at_equal_distance(seed, rng):
    # calibration: same line, same day (shared shadowing), furniture 6 dB + Rayleigh vs Rician log-mean
    rounds = calibration_rounds(rng)
    los, nlos = rounds["round1_los"], rounds["round1_nlos"]
    bins = np.arange(0.5, 11.0, 1.0)
    diffs = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        a = los.rssi_dbm[(los.distance_m >= lo) & (los.distance_m < hi)]
        b = nlos.rssi_dbm[(nlos.distance_m >= lo) & (nlos.distance_m < hi)]
        diffs.append(a.mean() - b.mean())
    expected = 6.0 + rician_log_mean_db(4.0) - rician_log_mean_db(0.0)  # 7.55 dB
    assert np.mean(diffs) == pytest.approx(expected, abs=1.5)
    assert min(diffs) > 0.0
    # the office: at equal distance (1 m bins, 3-12 m) NLOS readings are weaker
    tr = scenario(seed).truth
    gap, weight = 0.0, 0
    for lo in range(3, 12):
        m = (tr.distance_m >= lo) & (tr.distance_m < lo + 1)
        a, b = tr.rssi_dbm[m & tr.los], tr.rssi_dbm[m & ~tr.los]
        if len(a) >= 30 and len(b) >= 30:
            gap += (a.mean() - b.mean()) * len(a)
            weight += len(a)
    assert weight > 1000 and gap / weight > 1.0  # 4-7 dB in practice


def test_people_shadow_the_links_they_cross(rng):
    site = open_site([(0.5, 5.0, 1.0)], size=(10.0, 10.0))
    rx = np.array([[9.0, 5.0], [9.0, 5.0]])
    people = np.array([[[5.0, 5.1]], [[5.0, 6.0]]])  # on the link / 1 m off it
    L = simulate_links(site, np.zeros(2), rx, QUIET, rng, people_xy=people)
    np.testing.assert_array_equal(L.people_blocking[:, 0], [1, 0])
    assert L.rssi_true_dbm[1, 0] - L.rssi_true_dbm[0, 0] == pytest.approx(QUIET.person_attenuation_db)


# --------------------------------------------------------------------------- receiver


def test_rssi_quantised_and_cut_at_sensitivity(seed):
    sc = scenario(seed)
    L, tr = sc.truth.links, sc.truth
    assert np.all(tr.rssi_dbm == np.round(tr.rssi_dbm)) and tr.rssi_dbm.min() >= -100.0
    assert all(float(r.rssi_dbm).is_integer() for s in sc.scans[:200] for r in s.readings)
    weak = np.round(L.rssi_true_dbm) < -100.0
    assert weak.sum() > 100 and not np.any(L.heard & weak)  # some links are lost to the cut, none heard
    np.testing.assert_array_equal(L.rssi_dbm[L.heard], np.round(L.rssi_true_dbm[L.heard]))


def test_effective_scan_rate_about_7_hz(seed, rng):
    radio = RadioModel()
    t = receiver_scan_times(0.0, 1000.0, radio, rng)
    # 10,001 slots kept with p = 0.7: sd of the count sqrt(10001 x 0.21) = 46, of the rate 0.046 Hz
    assert len(t) / 1000.0 == pytest.approx(7.0, abs=0.25)
    dt = np.diff(t)
    assert np.all(dt > 0) and np.mean(dt > 0.15) > 0.2  # dropouts leave gaps of 2+ periods
    assert 0.005 < np.std((t + 0.05) % 0.1) < 0.02  # jitter of about 10 ms around the 10 Hz grid
    sc = scenario(seed)
    # simulated time, not wall time: the receiver's effective scan rate in the scenario
    sim_span_s = sc.traj_t_s[-1] - sc.traj_t_s[0]
    assert len(sc.scans) / sim_span_s == pytest.approx(7.0, abs=0.5)  # 3,500 slots: sd 0.08 Hz
    assert all(s.kind == "receiver" and s.source_id == "phone" and s.readings for s in sc.scans)
    assert [s.seq for s in sc.scans] == list(range(len(sc.scans)))


def test_dead_beacon_never_heard_and_drifting_beacon_weakens(seed, rng):
    sc = scenario(seed)
    dead = [f.beacon_id for f in DEFAULT_FAILURES if f.kind == "dead"]
    assert dead and not any(r.id in dead for s in sc.scans for r in s.readings)
    # a receiver standing 3 m from the drifting beacon for 300 s: power drops 0.05 dB/s
    site = office_site()
    drift = Failure("b12", "drift", start_s=0.0, drift_db_per_s=0.05)
    radio = RadioModel(n_people=0, failures=(drift,))
    scans, tr = simulate_scans(site, np.array([0.0, 300.0]), np.array([[17.0, 10.0], [17.0, 10.0]]), radio, rng)
    b12 = tr.anchor_id == "b12"
    early, late = tr.rssi_dbm[b12 & (tr.t_s < 30)], tr.rssi_dbm[b12 & (tr.t_s > 270)]
    # expected gap 0.05 x 270 = 13.5 dB; each mean of ~200 readings has sd < 0.3 dB
    assert len(early) > 100 and len(late) > 100
    assert early.mean() - late.mean() == pytest.approx(13.5, abs=2.0)
    np.testing.assert_allclose(drift.offset_db([0.0, 100.0, 1e4]), [0.0, -5.0, -40.0])


# --------------------------------------------------------------------------- trajectories


def _check_track(site, t, xy, length_m, speed_mps):
    W = site.walls_array()
    assert geometry.walls_crossed(xy[:-1], xy[1:], W).sum() == 0
    assert clearance_m(W, xy).min() > 0.15
    assert path_length_m(xy) == pytest.approx(length_m, rel=1e-3)
    assert t[0] == 0.0 and t[-1] == pytest.approx(length_m / speed_mps)
    v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)
    assert v.max() <= speed_mps * (1 + 1e-9) and np.median(v) == pytest.approx(speed_mps, rel=1e-3)


def test_robot_trajectory_never_crosses_a_wall(seed):
    site = office_site()
    t, xy = robot_trajectory(site)  # the default route
    _check_track(site, t, xy, 70.0, 0.2)
    assert len(t) == 3501  # 350 s at 10 Hz
    heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
    assert np.abs(np.diff(heading)).max() < 0.3  # smooth turns: no turning on the spot
    t2, xy2 = robot_trajectory(site, np.random.default_rng(seed), speed_mps=0.5, length_m=40.0, rate_hz=5.0)
    _check_track(site, t2, xy2, 40.0, 0.5)
    np.testing.assert_array_equal(robot_trajectory(site)[1], xy)


def test_random_walk_stays_on_the_floor(rng):
    site = office_site()
    t, xy = random_walk(site, rng, 120.0, speed_mps=1.0, rate_hz=10.0)
    W = site.walls_array()
    assert len(t) == 1201 and geometry.walls_crossed(xy[:-1], xy[1:], W).sum() == 0
    assert np.all(site.bounds.contains(xy)) and clearance_m(W, xy).min() >= 0.3 - 1e-9
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all((np.abs(step - 0.1) < 1e-9) | (step == 0.0)) and np.mean(step > 0) > 0.9


# --------------------------------------------------------------------------- scenario and files


def test_office_site_numbers():
    site = office_site()
    kinds = [w.kind for w in site.walls]
    assert len(site.anchors) == 20 and site.mode == "receiver"
    assert all(a.role == "beacon" for a in site.anchors)
    assert (kinds.count("partition"), kinds.count("concrete"), kinds.count("exterior")) == (29, 4, 4)
    assert site.bounds.xmax_m - site.bounds.xmin_m == 40.0 and site.bounds.ymax_m - site.bounds.ymin_m == 20.0
    att = site.wall_attenuations_db()
    assert set(att[np.array(kinds) == "partition"]) == {3.0} and set(att[np.array(kinds) == "concrete"]) == {12.0}
    varied = office_site(np.random.default_rng(1), n_beacons=15)
    a = varied.wall_attenuations_db()
    kinds = np.array([w.kind for w in varied.walls])
    assert len(varied.anchors) == 15 and a[kinds == "partition"].min() >= 2.0 and a[kinds == "concrete"].min() >= 10.0


def test_scenario_reproducible_and_written_in_blepos_formats(seed, tmp_path):
    sc = scenario(seed)
    summary = sc.summary()
    assert summary["beacons"] == 20 and summary["walls"] == 37
    assert 0.05 < summary["los_share"] < 0.5
    paths = write_scenario(tmp_path, seed)
    assert set(paths) == {"site", "track", "calibration"}
    assert load_site(paths["site"]) == sc.site
    rec = read_recording(paths["track"])
    assert rec.scans == sc.scans  # same seed, same scans
    assert rec.header.meta["seed"] == seed and rec.header.meta["summary"] == summary
    np.testing.assert_allclose(rec.truth["phone"].x_m, sc.traj_xy[:, 0])
    cal = read_recording(paths["calibration"])
    assert [b.target_id for b in cal.calib] == ["round1-los", "round1-nlos", "round2-los"]
    assert all(r.distance_m is not None and r.los is not None for b in cal.calib for r in b.readings)
    assert [len(b.readings) for b in cal.calib] == [len(sc.calibration[n]) for n in ("round1_los", "round1_nlos", "round2_los")]


def test_cli_writes_the_three_files(seed, tmp_path, capsys):
    assert sim_main(["--out", str(tmp_path), "--seed", str(seed), "--length", "5"]) == 0
    assert {p.name for p in tmp_path.iterdir()} == {"site.json", "track.jsonl.gz", "calibration.jsonl.gz"}
    assert '"track_length_m": 5.0' in capsys.readouterr().out
    assert sim_main(["--out", str(tmp_path), "--beacons", "99"]) == 2


def test_training_reads_the_simulated_files(seed, tmp_path):
    from blepos.runtime.offline import readings_from_recording

    paths = write_scenario(tmp_path, seed, length_m=10.0)
    site = load_site(paths["site"])
    cal = readings_from_recording(paths["calibration"], site)
    track = readings_from_recording(paths["track"], site)
    assert len(cal) > 5000 and 0.6 < cal.los.mean() < 0.7  # two LOS rounds of three
    sc = make_scenario(seed, length_m=10.0)
    # labels and distances derived by blepos.runtime.offline from the site agree with the simulator's truth
    np.testing.assert_array_equal(track.los, sc.truth.los)
    np.testing.assert_allclose(track.distance_m, sc.truth.distance_m, atol=1e-6)
    assert make_scenario(seed + 1, length_m=10.0).scans != sc.scans  # another seed, other scans


# --------------------------------------------------------------------------- scenarios: harsh and realistic


def test_harsh_is_the_unchanged_default():
    assert scenario_radio("harsh") == scenario_radio() == RadioModel()
    assert RadioModel().nlos_loss == "walls" and RadioModel().reception_width_db == 0.0
    with pytest.raises(ValueError):
        scenario_radio("mild")
    # the numbers docs/simulator.md gives for seed 0, from before the scenario option existed
    s = scenario(0).summary()
    assert (s["scans"], s["readings"]) == (2478, 29524)
    assert s["calibration_readings"] == {"round1_los": 1972, "round1_nlos": 1966, "round2_los": 1950}
    assert s["los_share"] == pytest.approx(0.232, abs=5e-4)
    h = make_scenario(0, scenario="harsh", length_m=10.0)
    d = make_scenario(0, length_m=10.0)
    np.testing.assert_array_equal(h.truth.rssi_dbm, d.truth.rssi_dbm)
    assert "scenario" not in d.meta


def test_exponential_nlos_loss_has_the_moments_of_its_walls(rng):
    # one wall: exponential (mean = sd = 6 dB); two equal walls: Gamma(2); 200k draws: the mean's sd <= 0.02 dB
    g = rng.standard_normal(200_000)
    one = nlos_loss_db(np.full(g.shape, 6.0), np.full(g.shape, 36.0), g)
    assert one.min() >= 0.0
    assert one.mean() == pytest.approx(6.0, abs=0.08) and one.std() == pytest.approx(6.0, rel=0.03)
    assert np.median(one) == pytest.approx(6.0 * np.log(2.0), abs=0.1)
    two = nlos_loss_db(np.full(g.shape, 12.0), np.full(g.shape, 72.0), g)
    assert two.mean() == pytest.approx(12.0, abs=0.12) and two.std() == pytest.approx(np.sqrt(72.0), rel=0.03)
    # mixed means (3 + 12 dB): the moment-matched Gamma keeps mean and variance; no wall, no loss
    mixed = nlos_loss_db(np.full(g.shape, 15.0), np.full(g.shape, 153.0), g)
    assert mixed.mean() == pytest.approx(15.0, abs=0.15) and mixed.std() == pytest.approx(np.sqrt(153.0), rel=0.03)
    assert np.all(nlos_loss_db(np.zeros(5), np.zeros(5), g[:5]) == 0.0)
    # the copula is monotone in g: a larger field value, a larger loss
    order = np.argsort(g[:1000])
    assert np.all(np.diff(one[:1000][order]) >= 0.0)


def test_exponential_model_on_hand_made_geometry(rng):
    # a partition (mean 9 dB by kind) and a wall of no listed kind (its 5 dB attenuation is the mean);
    # 400 independent days of one link each: the mean's sd is 9 / 20 = 0.45 dB
    site = Site(site_id="t", anchors=(Anchor(id="a0", x_m=0.5, y_m=2.0, z_m=1.0),),
                bounds=Bounds(xmin_m=0.0, xmax_m=10.0, ymin_m=0.0, ymax_m=4.0),
                walls=(Wall(x1_m=2, y1_m=0, x2_m=2, y2_m=4, attenuation_db=3.0, kind="partition"),
                       Wall(x1_m=6, y1_m=0, x2_m=6, y2_m=4, attenuation_db=5.0)),
                receiver_height_m=1.0)
    radio = QUIET.with_(nlos_loss="exponential", nlos_mean_db_by_kind={"partition": 9.0})
    np.testing.assert_allclose(radio.wall_means_db(site), [9.0, 5.0])
    rx = np.array([[1.5, 2.0], [4.0, 2.0], [8.0, 2.0]])  # LOS, one partition, both walls
    loss = np.array([simulate_links(site, np.zeros(3), rx, radio, rng).wall_db[:, 0] for _ in range(400)])
    assert np.all(loss[:, 0] == 0.0) and np.all(loss[:, 1:] > 0.0)
    assert loss[:, 1].mean() == pytest.approx(9.0, abs=4 * 0.45)
    assert loss[:, 2].mean() == pytest.approx(14.0, abs=4 * np.sqrt(81 + 25) / 20)
    # the harsh model: exactly the summed attenuations
    harsh = simulate_links(site, np.zeros(3), rx, QUIET, rng).wall_db[:, 0]
    np.testing.assert_allclose(harsh, [0.0, 3.0, 8.0])


def test_soft_reception_falls_off_around_its_midpoint():
    r = RadioModel(reception_mid_dbm=-94.0, reception_width_db=2.0)
    assert r.reception_prob(-94.0) == pytest.approx(0.95 / 2)
    assert r.reception_prob(-84.0) == pytest.approx(0.95, rel=1e-5)
    assert r.reception_prob(-100.0) < 0.002
    assert RadioModel().reception_prob(-99.0) == 0.95  # harsh: only the hard cut at -100 dBm
    assert RadioModel(**r.to_dict() | {"failures": ()}) == r  # to_dict reads back


def test_realistic_calibration_walk_matches_the_real_flat(seed):
    # the realistic scenario's calibration walk (the whole office route), measured with the flat's estimators,
    # falls in the ranges of issue 20: LOS share 0.35-0.5, NLOS extra loss 4-8 dB, LOS sigma about 4-5 dB.
    # Mean of two days: over 16 single days the statistics had means 0.435, 5.1 and 4.7 dB and sd 0.018, 0.40 and
    # 0.31, so every bound is >= 3.3 sd of a two-day mean away from its expectation
    site = office_site()
    t, xy = robot_trajectory(site)
    radio = scenario_radio("realistic", DEFAULT_FAILURES)
    stats = []
    for ss in np.random.SeedSequence(seed).spawn(2):
        _, truth = simulate_scans(site, t, xy, radio, np.random.default_rng(ss))
        stats.append(reading_statistics(truth.links))
    for key, (lo, hi) in TARGET_RANGES.items():
        value = np.mean([s[key] for s in stats])
        assert lo < value < hi, (key, value)
    # the realistic receiver hears about half as many readings as the harsh one, and far more of them in LOS
    assert 5.0 < np.mean([s["readings_per_epoch"] for s in stats]) < 8.0
    assert scenario(seed).truth.los_share() < 0.3
