"""`blepos experiment paper`: its pieces against hand-made data, and a small experiment end to end.

The filters are the localizer's (a test compares the engines). The small
experiment (3 runs on the first 20 m of the office route, 120 GPC points,
two worker processes) checks the paper's result shape: the
classifier helps both likelihoods (Table II: PFG 8.08 -> PFG-C 1.99 m,
PFL 4.11 -> PFL-C 3.06 m). It must hold for any seed.
"""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from blepos.tools.experiments import paper
from blepos.wire.schemas import ScanReading, ScanReport
from blepos.tools.sim import CalibRound, calibration_rounds

KEYS = ("rmse_m_mean", "rmse_m_se", "eta_pct_mean", "eta_pct_se", "sqrt_crlb_m", "time_s_mean", "time_s_se")


def _round(t_s, rssi, dist, los=True) -> CalibRound:
    n = len(t_s)
    return CalibRound(name="round2_los", anchor_id=np.array([f"b{k % 6 + 1:02d}" for k in range(n)]),
                      t_s=np.asarray(t_s, float), rssi_dbm=np.asarray(rssi, float),
                      distance_m=np.asarray(dist, float), los=np.full(n, los), walls_crossed=np.zeros(n, int),
                      along_m=np.asarray(dist, float))


def test_co_timestamped_medians_on_hand_made_round():
    # three scans (t = 0.0, 0.1, 0.25), readings out of order; medians and mean distances by hand
    r = _round([0.1, 0.0, 0.1, 0.0, 0.25, 0.0, 0.1, 0.1],
               [-70, -60, -72, -64, -80, -62, -75, -71],
               [2.0, 1.0, 2.2, 1.2, 3.0, 1.1, 2.1, 2.1])
    rssi, dist = paper.co_timestamped_medians(r)
    np.testing.assert_array_equal(rssi, [-62.0, -71.5, -80.0])
    np.testing.assert_allclose(dist, [1.1, 2.1, 3.0])


def test_training_set_is_round1_nlos_and_round2_los_medians(rng):
    rounds = calibration_rounds(rng)
    X, y = paper.training_set(rounds)
    n_nlos = len(np.unique(rounds["round1_nlos"].t_s))
    n_los = len(np.unique(rounds["round2_los"].t_s))
    assert X.shape == (n_nlos + n_los, 2)
    np.testing.assert_array_equal(y, np.r_[-np.ones(n_nlos), np.ones(n_los)])
    # about 7 scans/s over 50 s per round
    assert 600 < len(y) < 800
    assert X[:, 1].min() >= 0.4 and X[:, 1].max() <= 10.6
    # per-scan medians of Round I NLOS sit below Round II LOS at equal distance (7.55 dB expected)
    near = (X[:, 1] > 3) & (X[:, 1] < 8)
    assert X[near & (y < 0), 0].mean() < X[near & (y > 0), 0].mean() - 3.0
    sets = paper.roc_sets(rounds)
    Xa, ya = sets["round1_nlos_round2_los"]
    Xb, yb = sets["all_rounds"]
    assert len(ya) == len(rounds["round1_nlos"]) + len(rounds["round2_los"])
    assert len(yb) == sum(len(r) for r in rounds.values())
    assert (ya > 0).sum() == len(rounds["round2_los"])
    assert (yb > 0).sum() == len(rounds["round1_los"]) + len(rounds["round2_los"])


def test_training_domain_rounds_out_to_the_grid():
    X = np.array([[-90.7, 0.53], [-51.2, 10.44], [-70.0, 5.0]])
    kw = paper.training_domain(X, rssi_step_db=0.5, distance_step_m=0.1)
    assert kw["rssi_range_dbm"] == (-91.0, -51.0)
    assert kw["distance_range_m"][0] == pytest.approx(0.5)
    assert kw["distance_range_m"][1] == pytest.approx(10.5)


def test_scan_matrix_places_each_reading():
    scans = [ScanReport(source_id="phone", kind="receiver", t_s=0.0, seq=0,
                        readings=(ScanReading(id="b02", rssi_dbm=-70.0),)),
             ScanReport(source_id="phone", kind="receiver", t_s=0.15, seq=1,
                        readings=(ScanReading(id="b01", rssi_dbm=-81.0), ScanReading(id="b03", rssi_dbm=-66.0)))]
    t, rssi = paper.scan_matrix(scans, ("b01", "b02", "b03"))
    np.testing.assert_array_equal(t, [0.0, 0.15])
    np.testing.assert_array_equal(np.isnan(rssi), [[True, False, True], [False, True, False]])
    assert rssi[0, 1] == -70.0 and rssi[1, 0] == -81.0 and rssi[1, 2] == -66.0


def test_run_curves_are_the_surface_slices_of_each_epochs_readings(rng):
    """Reference: DecisionSurface.slice_at on the epoch's own readings (what the classifier service
    computes per scan), against the rows picked from the run's one slice per distinct RSSI."""
    from blepos.core.surface import DecisionSurface, Grid

    P = rng.uniform(0.0, 1.0, (41, 21))
    surface = DecisionSurface(P, Grid(-100.0, -40.0, 41), Grid(0.0, 10.0, 21))
    rssi = rng.integers(-98, -45, (30, 7)).astype(float)
    rssi[rng.random(rssi.shape) < 0.3] = np.nan
    curves_fn = paper.run_curves(surface, rssi)
    for m in range(len(rssi)):
        ok = np.flatnonzero(np.isfinite(rssi[m]))
        curves, grid = curves_fn(m, ok)
        assert grid == surface.distance_grid
        np.testing.assert_array_equal(curves, surface.slice_at(rssi[m, ok]))


@pytest.mark.parametrize("spec", paper.SPECS)
def test_the_experiments_filter_is_the_one_the_localizer_builds(spec):
    """The Tracker of the experiment and the localizer service's (LocalizerHandler with the same site,
    spec, p_los and precision): the same engine, so the experiment measures what the live localizer runs."""
    from blepos.runtime.localizer import LocalizerHandler, LocalizerSettings
    from blepos.tools.sim import office_site
    from blepos.wire.keys import Keys

    site = office_site(n_beacons=20)
    ours = paper.paper_tracker(spec, site, site.pathloss, 0.3, np.random.default_rng(0)).engine
    settings = LocalizerSettings(spec=spec, p_los=0.3, likelihood_dtype="float64")
    live = LocalizerHandler(site, Keys(site.site_id), settings, rng=np.random.default_rng(0)).tracker.engine
    assert (ours.spec, ours.cfg, ours.bounds_sigma_m, ours.geometry.bounds_xy) == \
        (live.spec, live.cfg, live.bounds_sigma_m, live.geometry.bounds_xy)
    assert ours.bounds_sigma_m is not None and ours.cfg.p_los == 0.3  # the soft floor constraint is on
    np.testing.assert_array_equal(ours.geometry.anchors_xyz, live.geometry.anchors_xyz)
    for field in ("a_dbm", "gamma", "sigma_db", "d0_m"):
        np.testing.assert_array_equal(getattr(ours.params.global_pl, field), getattr(live.params.global_pl, field))


def test_progress_prints_every_tenth_and_the_end():
    buf = io.StringIO()  # not a terminal: the first run, then one line per 10 %
    p = paper.RunProgress(40, stream=buf)
    for k in range(1, 41):
        p.update(k)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 11 and "1/40" in lines[0]
    assert "40/40" in lines[-1] and "#" * 30 in lines[-1]


@pytest.fixture(scope="module")
def small_report(tmp_path_factory):
    import os

    seed = int(os.environ.get("BLEPOS_TEST_SEED", "20180521"))
    out = tmp_path_factory.mktemp("paper")
    rc = paper.main(["--runs", "3", "--length", "20", "--max-train", "120", "--jobs", "2", "--seed", str(seed),
                     "--out", str(out)])
    return rc, out


def test_small_experiment_classifier_helps_both_likelihoods(small_report):
    rc, out = small_report
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    v = res["specs"]
    assert set(v) == set(paper.SPECS)
    for name in paper.SPECS:
        assert all(k in v[name] and v[name][k] is not None for k in KEYS), name
        assert len(res["per_run"]["rmse_m"][name]) == 3
    assert v["PFG-C"]["rmse_m_mean"] < v["PFG"]["rmse_m_mean"]
    assert v["PFL-C"]["rmse_m_mean"] < v["PFL"]["rmse_m_mean"]
    # the same bound for the two filters of one likelihood; no filter beats the bound on average
    assert v["PFG"]["sqrt_crlb_m"] == v["PFG-C"]["sqrt_crlb_m"]
    for name in paper.SPECS:
        assert v[name]["rmse_m_mean"] > v[name]["sqrt_crlb_m"] > 0
        assert 0 < v[name]["eta_pct_mean"] < 100
    for key in ("round1_nlos_round2_los", "all_rounds"):
        assert 0.5 < res["auc"][key] <= 1.0
    assert res["auc_all_rounds"] == res["auc"]["all_rounds"]
    assert 0.0 < res["p_los"] < 1.0
    assert res["classifier"]["n_train"] == 120
    # the harsh default, and its calibration walk measured against the real flat
    assert res["config"]["scenario"] == "harsh" and res["scenario"]["name"] == "harsh"
    cs = res["calibration_statistics"]
    for key in ("los_share", "los_sigma_db", "nlos_extra_db_mean", "all_gamma", "all_sigma_db", "auc_held_out"):
        assert cs["simulated"][key] is not None and key in cs["targets"], key
    assert cs["simulated"]["los_share"] < 0.3  # the harsh office: about 0.23
    assert 0.5 < cs["paper_classifier"]["auc"] <= 1.0


def test_small_experiment_writes_the_report(small_report):
    rc, out = small_report
    table = (out / "table.md").read_text()
    for name in paper.SPECS:
        assert f"| {name} |" in table
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["spec"] for r in rows] == list(paper.SPECS)
    assert "Scenario: **harsh**" in table and "Simulated calibration against the real flat" in table
    res = json.loads((out / "results.json").read_text())
    assert sorted(res["figures"]) == sorted(paper.FIGURES.values())
    for name in res["figures"]:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_surface_is_clamped_outside_the_training_domain(rng):
    # the decision surface covers only the calibration distances; farther queries get the edge value
    rounds = calibration_rounds(rng)
    fit = paper.fit_calibration_pathloss(rounds)
    clf = paper.train_classifier(rounds, fit.model, max_train=60, rng=rng)
    s = clf.model.surface
    d_max = s.distance_grid.stop
    assert d_max <= 10.7
    r = np.linspace(-95.0, -55.0, 9)
    np.testing.assert_array_equal(s.lookup(r, np.full(9, 25.0)), s.lookup(r, np.full(9, d_max)))


def test_runs_do_not_depend_on_the_number_of_processes(seed):
    # per-run seeds: 2 runs in-process and in 2 workers give the same numbers (timings aside)
    cfg = dict(runs=2, seed=seed, length_m=8.0, max_train=40, figures=False)
    a = paper.run_experiment(paper.ExperimentConfig(jobs=1, **cfg), log=lambda s: None,
                             progress_stream=io.StringIO())
    b = paper.run_experiment(paper.ExperimentConfig(jobs=2, **cfg), log=lambda s: None,
                             progress_stream=io.StringIO())
    for ra, rb in zip(a["runs"], b["runs"]):
        assert ra["index"] == rb["index"]
        assert ra["rmse_m"] == pytest.approx(rb["rmse_m"], rel=1e-9)
        assert ra["sqrt_crlb_m"] == pytest.approx(rb["sqrt_crlb_m"], rel=1e-9)


def test_scenario_must_be_known():
    assert paper.ExperimentConfig().scenario == "harsh"
    with pytest.raises(ValueError):
        paper.ExperimentConfig(scenario="mild")
    assert paper.main(["--scenario", "realistic", "--runs", "0"]) == 2


def test_realistic_scenario_end_to_end(seed):
    # one short run on the realistic radio: the runs and the rounds use it, and its calibration walk is measured
    # against the flat (the statistics' ranges are checked in tests/test_sim.py)
    cfg = paper.ExperimentConfig(runs=1, seed=seed, length_m=8.0, max_train=150, figures=False, jobs=1,
                                 scenario="realistic")
    res = paper.run_experiment(cfg, log=lambda s: None, progress_stream=io.StringIO())
    radio = res["shared"]["radio"]
    assert radio.nlos_loss == "exponential" and radio.reception_width_db > 0
    assert {f.beacon_id for f in radio.failures} == {"b12", "b17"}
    sv = res["survey"]["simulated"]
    assert 0.35 < sv["los_share"] < 0.5
    assert 0.7 < sv["auc_held_out"] < 0.97 and sv["auc_n_train"] == 150
    assert res["survey"]["targets"]["los_share"] == pytest.approx(0.409, abs=1e-3)
    # the realistic office: fewer readings per scan, more of them LOS than the harsh one's 12 and 23 %
    r = res["runs"][0]
    assert r["readings_per_scan"] < 9.0 and r["los_share"] > 0.3
    md = paper.calibration_markdown(paper.results_dict(res, "test", [], None)["calibration_statistics"])
    assert "| LOS share of the readings |" in md and "0.409" in md
