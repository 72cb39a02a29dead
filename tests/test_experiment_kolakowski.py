"""`blepos experiment kolakowski` and its parts: wall-aware particles, multilateration, fits, real-track check.

References: hand-made wall geometry (crossings decided by inspection and by
blepos.core.geometry's independent sign-based test), exact synthetic ranges (the
least-squares fix must be the true position), noise-free synthetic RSSI (the
linear wall-loss fit must return its parameters), a simulated
white-noise-acceleration trajectory (q known). The real-data test reads
the raw data set (CC BY 4.0, doi:10.5281/zenodo.5457591; the copy in tests/data, see
tests/data_helpers.py), as tests/test_kolakowski.py does.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from blepos.core import geometry
from blepos.core import pf
from blepos.engine import parse_spec
from blepos.tools.experiments import kolakowski as exk
from blepos.core.walls import WallConstraint, WallCountMap, WallIndex, apply_walls, crossing_any, inside_outline
from data_helpers import KOLAKOWSKI_DIR

DATA_DIR = KOLAKOWSKI_DIR

# a unit room [0, 4] x [0, 3] with an interior wall x = 2 from y = 0 to 2 (a doorway above y = 2)
ROOM = np.array([
    [0, 0, 4, 0], [4, 0, 4, 3], [4, 3, 0, 3], [0, 3, 0, 0],
    [2, 0, 2, 2],
], dtype=float)


# --------------------------------------------------------------------------- walls


def test_crossing_hand_made():
    p = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 2.5], [1.0, 1.0], [2.0, 1.0], [1.0, 2.0], [3.0, 1.0]])
    q = np.array([[3.0, 1.0], [1.9, 1.0], [3.0, 2.5], [2.0, 1.0], [3.0, 1.0], [3.0, 2.0], [3.0, 1.5]])
    #              through    short      doorway   ends on   starts on  through the  inside
    #              the wall   of it                the wall  the wall   wall's end   the right room
    expect = [True, False, False, False, False, False, False]
    np.testing.assert_array_equal(crossing_any(p, q, ROOM), expect)
    np.testing.assert_array_equal(crossing_any(p, q, ROOM, WallIndex.build(ROOM, 0.5, 2.5)), expect)
    np.testing.assert_array_equal(geometry.segments_cross(p, q, ROOM).any(-1), expect)
    assert crossing_any(p[:0], q[:0], ROOM).shape == (0,)
    assert not crossing_any(p, q, np.zeros((0, 4))).any()
    with pytest.raises(ValueError):
        crossing_any(p, q[:, :1], ROOM)


def test_crossing_agrees_with_geometry_and_index(seed):
    rng = np.random.default_rng(seed)
    walls = np.vstack([ROOM, rng.uniform(-1, 5, (20, 4))])
    p = rng.uniform(-1.5, 5.5, (3, 400, 2))
    q = p + rng.normal(0.0, 0.4, p.shape)  # some moves longer than the index margin
    ref = geometry.segments_cross(p, q, walls).any(-1)
    np.testing.assert_array_equal(crossing_any(p, q, walls), ref)
    np.testing.assert_array_equal(crossing_any(p, q, walls, WallIndex.build(walls, 0.25, 0.5)), ref)
    assert 0.02 < ref.mean() < 0.9


def test_apply_walls_reject_and_penalty():
    X_prev = np.array([[[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 2.5, 0.0], [3.0, 0.2, 1.0, 0.1]]])
    X_new = np.array([[[3.0, 1.0, 1.0, 0.0], [3.0, 1.0, 2.5, 0.0], [3.2, 0.2, 1.1, 0.1]]])
    X, add = apply_walls(X_prev, X_new, ROOM)
    np.testing.assert_array_equal(X[0, 0], [1.0, 0.0, 1.0, 0.0])  # back where it was, stopped
    np.testing.assert_array_equal(X[0, 1:], X_new[0, 1:])  # through the doorway, inside the room
    np.testing.assert_array_equal(add, 0.0)
    X, add = apply_walls(X_prev, X_new, ROOM, mode="penalty", log_penalty=math.log(0.01))
    np.testing.assert_array_equal(X, X_new)
    np.testing.assert_allclose(add, [[math.log(0.01), 0.0, 0.0]])
    with pytest.raises(ValueError):
        apply_walls(X_prev, X_new, ROOM, mode="bounce")
    with pytest.raises(ValueError):
        apply_walls(X_prev, X_new, ROOM, mode="penalty", log_penalty=1.0)


def test_wall_hook_in_sir_step_keeps_particles_out_of_the_wall(seed):
    """Particles in the left room drive right at 1 m/s for 2 s: with the hook none ends beyond x = 2 below
    the doorway; without it about half do (the prediction alone moves them 2 m)."""
    rng = np.random.default_rng(seed)
    N = 500
    X = np.zeros((1, N, 4))
    X[0, :, 0] = rng.uniform(0.5, 1.5, N)
    X[0, :, 1] = 1.0
    X[0, :, 2] = rng.uniform(0.2, 1.8, N)
    lw = np.full((1, N), -math.log(N))
    cfg = pf.FilterConfig(n_particles=N, n_threshold=0.0, sigma_u_m=0.01, sigma_v_mps=0.0)

    def flat(P):
        return np.zeros(P.shape[:2])

    Xh, _, _ = pf.sir_step(X, lw, 2.0, flat, cfg, np.random.default_rng(seed), motion_hook=WallConstraint(ROOM))
    Xn, _, _ = pf.sir_step(X, lw, 2.0, flat, cfg, np.random.default_rng(seed))
    assert np.all(Xh[0, :, 0] < 2.0)
    assert np.mean(Xn[0, :, 0] > 2.0) > 0.4
    stopped = Xh[0, :, 0] == X[0, :, 0]
    np.testing.assert_array_equal(Xh[0, stopped, 1], 0.0)
    assert stopped.sum() == int(np.sum(Xn[0, :, 0] > 2.0))  # the same noise: exactly the crossing ones


def test_penalty_hook_adds_log_weights(seed):
    X = np.zeros((1, 2, 4))
    X[0, :, 0] = 1.5
    X[0, :, 1] = [1.0, 0.0]
    X[0, :, 2] = 1.0
    cfg = pf.FilterConfig(n_particles=2, n_threshold=0.0, sigma_u_m=0.0, sigma_v_mps=0.0)
    hook = WallConstraint(ROOM, mode="penalty", log_penalty=math.log(0.25))
    _, lw, _ = pf.sir_step(X, np.log([[0.5, 0.5]]), 1.0, lambda P: np.zeros(P.shape[:2]), cfg,
                           np.random.default_rng(seed), motion_hook=hook)
    np.testing.assert_allclose(np.exp(lw[0]), [0.2, 0.8])  # 0.25 : 1 normalised


def test_inside_outline_and_wall_count_map():
    outline = ROOM[:4]
    pts = np.array([[1.0, 1.0], [3.5, 2.5], [5.0, 1.0], [-0.5, 2.0], [2.0, 3.5]])
    np.testing.assert_array_equal(inside_outline(pts, outline), [True, True, False, False, False])
    anchors = np.array([[1.0, 1.0], [3.0, 2.5]])
    cmap = WallCountMap.build(anchors, ROOM, (0.0, 4.0, 0.0, 3.0), step_m=0.5)
    got = cmap.lookup(np.array([1.0, 3.0, 1.0]), np.array([1.0, 1.0, 2.5]))
    np.testing.assert_array_equal(got, [[0, 1], [1, 0], [0, 0]])
    # every cell against the exact count at its centre
    xs = cmap.origin_xy[0] + cmap.step_m * np.arange(cmap.counts.shape[0])
    ys = cmap.origin_xy[1] + cmap.step_m * np.arange(cmap.counts.shape[1])
    P = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
    for k in range(2):
        np.testing.assert_array_equal(cmap.counts[..., k], geometry.walls_crossed(P, anchors[k], ROOM))


# --------------------------------------------------------------------------- baselines and fits


def test_multilateration_exact_ranges_recover_the_truth(seed):
    rng = np.random.default_rng(seed)
    A = np.array([[0.0, 0.0, 2.5], [8.0, 0.5, 2.0], [7.5, 6.0, 2.4], [0.5, 6.5, 1.9], [4.0, 3.0, 2.6]])
    truth = np.column_stack([np.linspace(1.0, 7.0, 30), 1.0 + 4.0 * rng.random(30)])
    h = 1.3
    z = np.sqrt(((truth[:, None, :] - A[None, :, :2]) ** 2).sum(-1) + (A[:, 2] - h) ** 2)
    z[5, [1, 3]] = np.nan  # three anchors are enough
    est = exk.multilaterate(z, A, h, (-1.0, 9.0, -1.0, 7.5))
    np.testing.assert_allclose(est, truth, atol=1e-5)
    z[7, :3] = np.nan  # two readings: keep the previous fix
    est = exk.multilaterate(z, A, h, (-1.0, 9.0, -1.0, 7.5))
    np.testing.assert_allclose(est[7], est[6])


def test_nearest_anchor():
    A = np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 2.0], [0.0, 5.0, 2.0]])
    rssi = np.array([[-60.0, -70.0, np.nan], [np.nan, np.nan, np.nan], [-80.0, -75.0, -74.0]])
    np.testing.assert_array_equal(exk.nearest_anchor(rssi, A), [[0, 0], [0, 0], [0, 5]])


def test_wall_loss_fit_recovers_noise_free_parameters(seed):
    rng = np.random.default_rng(seed)
    M, K = 300, 3
    d = rng.uniform(0.5, 9.0, (M, K))
    n = rng.integers(0, 5, (M, K))
    a, g, w = np.array([-50.0, -55.0, -48.0]), np.array([1.8, 2.2, 1.1]), np.array([2.5, 0.0, 4.0])
    rssi = a - 10 * g * np.log10(d / 1.78) - w * n
    rssi[rng.random((M, K)) < 0.2] = np.nan
    fit = exk.fit_wall_loss(rssi, d, n)
    np.testing.assert_allclose(fit.los.a_dbm, a, atol=1e-9)
    np.testing.assert_allclose(fit.los.gamma, g, atol=1e-9)
    np.testing.assert_allclose(fit.wall_db, w, atol=1e-9)
    np.testing.assert_allclose(fit.los.sigma_db, 0.0, atol=1e-9)
    np.testing.assert_allclose(fit.mean_dbm(d, n)[np.isfinite(rssi)], rssi[np.isfinite(rssi)], atol=1e-9)
    # an amplifying "wall" is clipped to 0 dB
    fit = exk.fit_wall_loss(a - 10 * g * np.log10(d / 1.78) + 1.0 * n, d, n)
    assert np.all(fit.wall_db == 0.0)


def test_motion_noise_q_of_a_simulated_white_acceleration_track(seed):
    """A CV track driven by white acceleration of density q = 0.05 m^2/s^3 at 1/3 s: q recovered within 8 %."""
    rng = np.random.default_rng(seed)
    q, dt, M = 0.05, 1 / 3, 30000
    from blepos.engine import Engine, EngineParams, Geometry
    from blepos.core.pathloss import PathLoss

    row = PathLoss(np.full(1, -60.0), np.full(1, 2.0), np.full(1, 4.0))
    eng = Engine("PFL+tuned", EngineParams(("a",), row, row, motion_q=q), Geometry(
        ("a",), np.zeros((1, 3)), (-1e9, 1e9, -1e9, 1e9), np.zeros((0, 4)), 1.0))
    predict = eng.predict_fn
    X = np.zeros((1, 1, 4))
    xy = np.empty((M, 2))
    for m in range(M):
        X = predict(X, dt, rng)
        xy[m] = X[0, 0, [0, 2]]
    t = dt * np.arange(M)
    track = exk.Track(t, xy, np.zeros((M, 1)), np.zeros(M, int))
    assert exk.motion_noise_q(track) == pytest.approx(q, rel=0.08)
    still = exk.Track(t, np.column_stack([0.2 * t, 0.1 * t]), np.zeros((M, 1)), np.zeros(M, int))
    assert exk.motion_noise_q(still) == pytest.approx(0.0, abs=1e-20)


def test_spec_names_round_trip():
    for v in exk.SPECS:
        assert parse_spec(v.name) == v
    assert parse_spec("pfl+wall-loss+walls+tuned").name == "PFL+wall-loss+walls+tuned"
    with pytest.raises(ValueError, match="unknown option"):
        parse_spec("PFG+magic")
    with pytest.raises(ValueError):
        parse_spec("PFG+wall-loss")
    with pytest.raises(ValueError, match="per-anchor fits already"):
        parse_spec("PFL-M+per-anchor")
    names = [v.name for v in exk.SPECS]
    for required in ("PFG", "PFG-C", "PFL", "PFL-C", "PFG+per-anchor", "PFG-C+walls"):
        assert required in names


def test_score():
    truth = np.zeros((4, 2))
    est = np.array([[[3.0, 4.0]] * 4, [[0.0, 1.0]] * 4])
    s = exk.score(est, truth)
    assert s["rmse_m_mean"] == pytest.approx(3.0) and s["rmse_m_se"] == pytest.approx(2.0)
    assert s["median_m"] == pytest.approx(3.0) and s["n_runs"] == 2 and s["n_epochs"] == 4


# --------------------------------------------------------------------------- CLI


def test_cli_without_data_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("BLEPOS_KOLAKOWSKI_DIR", raising=False)
    assert exk.main(["--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "no data set" in err and "doi:10.5281/zenodo.5457591" in err and "BLEPOS_KOLAKOWSKI_DIR" in err
    monkeypatch.setenv("BLEPOS_KOLAKOWSKI_DIR", str(tmp_path))  # not the data set: as if unset
    assert exk.main(["--out", str(tmp_path / "r")]) == 2
    assert "no data set" in capsys.readouterr().err
    assert exk.main(["--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "does not look like the Kolakowski data set" in err and "anchors.csv" in err
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- real data


def test_short_real_track_best_spec_beats_multilateration(tmp_path, seed):
    """First 360 rows (120 s) of the robot track, 2 runs, the stored temperature: the best site-aware filter
    beats weighted least-squares multilateration (global and per-anchor path loss) run on the same rows."""
    specs = "PFL+wall-loss+walls+tuned,PFL+radio-map+walls+tuned"
    argv = ["--data", str(DATA_DIR), "--out", str(tmp_path), "--seeds", "2", "--epochs", "360", "--no-tune",
            "--particles", "500", "--specs", specs, "--no-plots", "--no-effort", "--seed", str(seed)]
    assert exk.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    m = res["methods"]
    for key in ("multilateration", "multilateration+per-anchor", "nearest-anchor", *specs.split(",")):
        assert set(m[key]) >= {"rmse_m_mean", "rmse_m_se", "median_m", "p90_m"}
        assert m[key]["n_epochs"] == 360
        # issue 20's marks: every method says whether it uses the classifier and a map at run time
        assert m[key]["uses_classifier"] is False and m[key]["uses_map"] is key.startswith("PFL+")
    assert set(res["walk"]) >= set(m) and all(w["path_rmse_m_mean"] > 0 for w in res["walk"].values())
    best = min(m[v]["rmse_m_mean"] for v in specs.split(","))
    ml = min(m["multilateration"]["rmse_m_mean"], m["multilateration+per-anchor"]["rmse_m_mean"])
    assert best < ml, (best, ml)
    assert res["target"]["best_rmse_m"] == best and m[res["target"]["best_spec"]]["rmse_m_mean"] == best
    assert "CC BY 4.0" in res["dataset"]["attribution"]
    table = (tmp_path / "table.md").read_text()
    assert "| multilateration |" in table and "zenodo.5457591" in table


def test_classifier_on_the_flat_and_the_classifier_specs_run(seed):
    """The GPC (300 training points here, 1,000 in the experiment) separates the geometric labels of
    spatially held-out calibration readings (the full experiment measures AUC 0.896); the classifier
    specs and the eq. 4 diagnostics run on a short piece of the robot track."""
    flat = exk.load_flat(DATA_DIR)
    models = exk.fit_models(flat)
    models.los_model, info = exk.train_classifier(flat, models, seed=seed, max_train=300)
    assert info["auc_held_out"] > 0.8
    assert 0.0 < info["p_los"] < 1.0 and info["n_held_out"] > 0.2 * info["n_readings"]
    assert len(info["roc_fpr"]) <= 201 and info["roc_fpr"][0] == 0.0 and info["roc_tpr"][-1] == 1.0
    track = flat.robot.rows(slice(0, 60))
    for name in ("PFG-C", "PFL-C+walls", "PFL-M+walls+tuned"):
        est = exk.run_filter(parse_spec(name), models, track, 2, seed, n_particles=200)
        assert est.shape == (2, 60, 2) and np.all(np.isfinite(est))
    diag = exk.classifier_diagnostics(models, track, n_random=200)
    assert diag["PFG-C"]["p_rand"] == 0.1 and 0.0 <= diag["PFG-C"]["share_rejected_at_truth"] <= 1.0
    assert set(diag["share_of_random_positions_beating_truth"]) == {"PFG", "PFG-C", "PFL", "PFL-C"}


def test_report_figures(tmp_path):
    argv = ["--data", str(DATA_DIR), "--out", str(tmp_path), "--seeds", "1", "--epochs", "30", "--no-tune",
            "--particles", "100", "--specs", "PFL,PFL+wall-loss+walls+tuned", "--no-effort"]
    assert exk.main(argv) == 0
    for name in ("cdf.png", "trajectory.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 300_000


def test_classifier_generalises_across_sessions_and_distance_bands(seed):
    """Leave-one-session-out AUC >= 0.90 on the calibration readings; on a held-out distance band the
    classifier (its training-domain surface, clamped outside) ranks as RSSI alone does, within 0.01 (it
    measured 0.002 below: at one unseen band the surface is RSSI's ranking; 600 training points a fold)."""
    flat = exk.load_flat(DATA_DIR)
    g = exk.classifier_generalisation(flat, max_train=600, seed=seed)
    assert g["session"]["auc_mean"] >= 0.90, g
    assert g["distance"]["auc_mean"] >= g["distance"]["rssi_alone_auc_mean"] - 0.01, g
