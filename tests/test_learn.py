"""`blepos train` learns the engine and chooses a spec by cross-validation; `blepos eval` uses the model's
choice and prints the baselines; on a synthetic room whose path loss the test sets, so the fitted numbers
have a known answer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from blepos.runtime import offline
from blepos.tools import eval as pipeline
from blepos.tools import train as training
from blepos.engine.fit import CalibTrack, cv_folds, motion_noise_q, session_folds, spatial_cells
from blepos.engine.learn import complexity, cross_validate, first_rung, learn_params, one_se_choice
from blepos.engine.spec import DEFAULT_SPEC
from blepos.runtime.offline import calib_track
from blepos.engine.model import Model
from blepos.wire.recording import RecordingWriter, read_recording
from blepos.wire.schemas import ScanReading, ScanReport
from blepos.wire.site import load_site, save_site, parse_site

ANCHORS = [("g1", 0.0, 0.0), ("g2", 12.0, 0.0), ("g3", 0.0, 9.0), ("g4", 12.0, 9.0), ("g5", 6.0, 4.5)]
A_DBM = {"g1": -55.0, "g2": -60.0, "g3": -58.0, "g4": -52.0, "g5": -57.0}
GAMMA = 2.2
SIGMA_DB = 3.0
HEIGHT_M = 1.2


def _site(tmp_path, walls=()):
    text = json.dumps({
        "site_id": "synth", "mode": "gateway", "receiver_height_m": HEIGHT_M,
        "bounds": {"xmin_m": -0.5, "xmax_m": 12.5, "ymin_m": -0.5, "ymax_m": 9.5},
        "anchors": [{"id": a, "x_m": x, "y_m": y, "z_m": 2.5} for a, x, y in ANCHORS],
        "walls": [{"x1_m": w[0], "y1_m": w[1], "x2_m": w[2], "y2_m": w[3]} for w in walls],
    })
    path = tmp_path / "site.json"
    save_site(parse_site(text, "json"), path)
    return path


def _walk(rng, t0, seconds, hz=2.0):
    """A tag moving between random waypoints at 0.6 m/s: times (M,) and positions (M, 2)."""
    t = t0 + np.arange(0, seconds, 1.0 / hz)
    pts = [rng.uniform([1, 1], [11, 8])]
    while len(pts) < 40:
        pts.append(rng.uniform([1, 1], [11, 8]))
    seg = np.cumsum([0] + [np.linalg.norm(b - a) for a, b in zip(pts, pts[1:])])
    s = 0.6 * (t - t0)
    xy = np.column_stack([np.interp(s, seg, [p[0] for p in pts]), np.interp(s, seg, [p[1] for p in pts])])
    return t, xy


def _recording(path, rng, sessions=((0.0, 80.0), (500.0, 80.0))):
    with RecordingWriter(path, site_id="synth") as w:
        for t0, sec in sessions:
            t, xy = _walk(rng, t0, sec)
            for ti, p in zip(t, xy):
                w.write_truth("tag", float(ti), float(p[0]), float(p[1]))
                for a, x, y in ANCHORS:
                    d = math.sqrt((p[0] - x) ** 2 + (p[1] - y) ** 2 + (2.5 - HEIGHT_M) ** 2)
                    r = A_DBM[a] - 10 * GAMMA * math.log10(d / 1.78) + SIGMA_DB * rng.standard_normal()
                    w.write_scan(ScanReport(source_id=a, kind="gateway", t_s=float(ti), seq=0,
                                            readings=(ScanReading(id="tag", rssi_dbm=round(r, 2)),),
                                            site_id="synth"))
    return path


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("room")
    rng = np.random.default_rng(7)
    return {"site": _site(tmp), "calib": _recording(tmp / "calib.jsonl.gz", rng),
            "test": _recording(tmp / "test.jsonl.gz", rng, ((2000.0, 60.0),)), "dir": tmp}


def test_learned_path_loss_is_the_one_the_recording_was_made_with(room):
    site = load_site(room["site"])
    track = calib_track(read_recording(room["calib"]), site)
    assert track is not None and int(track.session.max()) == 1  # the 420 s gap splits the sessions
    p = learn_params(track, site, radio_map=False)
    np.testing.assert_allclose(p.anchor_pl.a_dbm, [A_DBM[a] for a, _, _ in ANCHORS], atol=1.5)
    np.testing.assert_allclose(p.anchor_pl.gamma, GAMMA, atol=0.35)
    np.testing.assert_allclose(p.anchor_pl.sigma_db, SIGMA_DB, rtol=0.25)


def test_train_without_walls_skips_the_classifier_in_one_line_and_eval_uses_its_choice(room, capsys):
    out = room["dir"] / "model.npz"
    assert training.main(["--data", str(room["calib"]), "--site", str(room["site"]), "--out", str(out),
                          "--specs", "PFL+per-anchor+tuned,PFL+per-anchor+relative+tuned"]) == 0
    text = capsys.readouterr().out
    skipped = [ln for ln in text.splitlines() if ln.startswith("classifier:")]
    assert len(skipped) == 1 and "not trained" in skipped[0] and "LOS" in skipped[0]
    assert "Traceback" not in text and "chosen: PFL+per-anchor" in text
    model = Model.load(out)
    assert model.los is None and model.spec in ("PFL+per-anchor+tuned", "PFL+per-anchor+relative+tuned")
    # the specs asked for, calibrated, and the uncalibrated default, scored on the same folds
    assert {r["spec"] for r in model.cv["table"] if r["calibrated"]} == {"PFL+per-anchor+tuned",
                                                                       "PFL+per-anchor+relative+tuned"}
    assert [r["spec"] for r in model.cv["table"] if not r["calibrated"]] == [DEFAULT_SPEC]
    js = room["dir"] / "eval.json"
    assert pipeline.main([str(room["test"]), "--site", str(room["site"]), "--model", str(out), "--seeds", "2",
                          "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["default"] == model.spec and list(res["specs"]) == [model.spec]
    assert set(res["baselines"]) == {"multilateration", "nadaraya-watson", "nearest-anchor"}
    for entry in (*res["specs"].values(), *res["baselines"].values()):
        assert {"rmse_m_mean", "rmse_m_se", "median_m", "p90_m"} <= set(entry)
    v = res["specs"][model.spec]
    assert 0.0 <= v["coverage_2sigma"] <= 1.0
    # 5 gateways with 3 dB shadowing and no NLOS: the tracked filter beats per-epoch multilateration
    assert v["rmse_m_mean"] < res["baselines"]["multilateration"]["rmse_m_mean"]


def test_a_filter_without_the_classifier_needs_no_los_and_logs_no_fallback(room, caplog):
    """The plain specs filter each obs at once: no 'no los for target' warning, no waiting."""
    from blepos.wire.keys import Keys

    site = load_site(room["site"])
    rec = read_recording(room["test"])
    keys = Keys(site.site_id)
    obs, _ = offline.ingest_offline(rec, site, keys)
    with caplog.at_level("INFO", logger="blepos.localizer"):
        poses = offline.localize_offline(obs, site, keys, "PFL+per-anchor+relative+tuned", 0)
    assert len(poses) == len(obs)
    assert not [r for r in caplog.records if "no los" in r.getMessage()]


def test_motion_noise_from_trajectories_and_none_for_a_tag_that_stood_still():
    """q of a simulated white-noise-acceleration track (q = 0.05 m^2/s^3) comes back; static points give None."""
    rng = np.random.default_rng(3)
    q, dt, M = 0.05, 0.1, 20000
    v = np.cumsum(rng.normal(0, math.sqrt(q * dt), (M, 2)), axis=0) + 0.5
    xy = np.cumsum(v * dt, axis=0)
    t = np.arange(M) * dt
    track = CalibTrack(t, xy, np.zeros((M, 1)), np.zeros(M, int))
    assert motion_noise_q(track) == pytest.approx(q, rel=0.1)
    still = CalibTrack(t, np.repeat([[2.0, 3.0], [5.0, 1.0]], M // 2, axis=0), np.zeros((M, 1)),
                       np.repeat([0, 1], M // 2))
    assert motion_noise_q(still) is None


def test_folds_are_whole_sessions_when_there_are_several():
    def track(sessions):
        s = np.asarray(sessions)
        return CalibTrack(np.arange(len(s), dtype=float), np.zeros((len(s), 2)), np.zeros((len(s), 1)), s)

    assert session_folds(track([0, 0, 1, 1, 2])).tolist() == [0, 0, 1, 1, 2]
    f = session_folds(track(list(range(12))))
    assert f.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert session_folds(track([0] * 8)) is None  # one session: no time blocks of it
    folds, kind = cv_folds(track([0, 0, 1, 1, 2]))
    assert kind == "session" and len(folds) == 3
    for i, fold in enumerate(folds):
        assert fold.test.tolist() == [s == i for s in (0, 0, 1, 1, 2)]
        assert (fold.train == ~fold.test).all() and (fold.tracked == fold.test).all()


def test_one_walk_that_revisits_places_is_cut_into_spatial_cells_that_never_share_positions():
    """A single session walking back and forth over the room: each fold scores one spatial cell and learns
    only from epochs farther than the buffer from every scored epoch; the cells cover every epoch once."""
    rng = np.random.default_rng(5)
    t, xy = _walk(rng, 0.0, 400.0)
    track = CalibTrack(t, xy, np.zeros((len(t), 1)), np.zeros(len(t), int))
    folds, kind = cv_folds(track, n_cells=4, buffer_m=1.0, lead_in_s=10.0)
    assert kind.startswith("spatial cell") and len(folds) == 4
    covered = np.sum([f.test for f in folds], axis=0)
    assert (covered == 1).all()
    for f in folds:
        assert f.test.sum() > 0.1 * len(t) and f.train.sum() > 0.2 * len(t)
        # the filter runs through the test epochs and the 10 s before each visit, no more
        assert (f.tracked >= f.test).all() and f.tracked.sum() < len(t)
        lead = np.flatnonzero(f.tracked & ~f.test)
        nxt = np.searchsorted(np.flatnonzero(f.test), lead)
        assert (t[np.flatnonzero(f.test)[nxt]] - t[lead] <= 10.0).all()
        gap = np.min(np.linalg.norm(xy[f.train][:, None] - xy[f.test][None], axis=-1))
        assert gap > 1.0
        # the walk comes back to the cell: a time block would have trained on its neighbours in time
        visits = np.sum(np.diff(f.test.astype(int)) == 1) + int(f.test[0])
        assert visits >= 2
    cells = spatial_cells(xy, 4)
    assert sorted(np.unique(cells)) == [0, 1, 2, 3] and cells[0] == 0


def _row(spec, mean, se, calibrated=True):
    return {"spec": spec, "temperature": 8.0, "calibrated": calibrated, "rmse_m_mean": mean, "rmse_m_se": se}


def test_the_one_standard_error_rule_prefers_the_default_then_fewer_options():
    rm = _row("PFL+radio-map+walls+tuned", 1.30, 0.10)
    pa = _row("PFL+per-anchor+tuned", 1.38, 0.05)
    default = _row("PFL+per-anchor+relative+tuned", 1.39, 0.04, calibrated=False)
    chosen, best = one_se_choice([rm, pa, default])
    assert best is rm and chosen is default  # within 1.30 + 0.10
    chosen, _ = one_se_choice([rm, pa, {**default, "rmse_m_mean": 1.41}])
    assert chosen is pa  # the default is out; per-anchor has fewer options than radio-map+walls
    chosen, _ = one_se_choice([{**rm, "rmse_m_se": 0.02}, pa, default])
    assert chosen["spec"] == rm["spec"]  # nothing simpler within 1.32
    assert complexity("PFL+per-anchor+tuned") < complexity("PFL+wall-loss+tuned") < complexity("PFL+radio-map+tuned")
    # the site's walls and the traffic's offset are learned from no calibration: they add nothing
    assert complexity("PFL+radio-map+tuned") == complexity("PFL+radio-map+walls+tuned") == \
        complexity("PFL+radio-map+walls+relative+tuned") == complexity("PFL+radio-map+walls+selfcal+tuned")
    assert complexity("PFL-N+tuned") < complexity("PFL-NC+tuned")
    # the Kolakowski flat's four sessions: the radio map with and without the walls within one s.e. of each
    # other; the same pieces learned, so the lower mean wins
    rmw, rmo = _row("PFL+radio-map+walls+tuned", 1.286, 0.046), _row("PFL+radio-map+tuned", 1.322, 0.084)
    assert one_se_choice([rmo, rmw])[0] is rmw


def _gateway_bursts(path, seconds=60.0, speed_mps=1.0):
    """The synthetic room in gateway mode: every 2 s the five gateways report the tag 0.1 s apart
    (one ingest window of 1 s each burst) while the tag moves along x at ``speed_mps``."""
    with RecordingWriter(path, site_id="synth") as w:
        for ti in np.arange(0.0, seconds, 0.1):
            w.write_truth("tag", float(ti), 1.0 + speed_mps * float(ti) / 10.0, 4.0)
        for j in range(int(seconds / 2) - 1):
            for k, (a, x, y) in enumerate(ANCHORS):
                t = 2.0 * j + 0.1 * k
                w.write_scan(ScanReport(source_id=a, kind="gateway", t_s=t, seq=j,
                                        readings=(ScanReading(id="tag", rssi_dbm=-60.0 - k),), site_id="synth"))
    return path


def test_a_calibration_epoch_is_labelled_at_the_mean_time_of_its_window_readings(room):
    """An ingest window's RSSI is the median of readings 0.0-0.4 s into the burst; its obs carries the last
    reading's time, and the label is the truth at the readings' mean time, 0.2 s earlier."""
    site = load_site(room["site"])
    rec = read_recording(_gateway_bursts(room["dir"] / "bursts.jsonl.gz"))
    track = calib_track(rec, site)
    assert track is not None and len(track) == 29
    np.testing.assert_allclose(track.t_s % 2.0, 0.4, atol=1e-9)  # the filter's time: the window's last reading
    np.testing.assert_allclose(track.xy_m[:, 0], 1.0 + (track.t_s - 0.2) / 10.0, atol=1e-6)
    assert np.isfinite(track.rssi_dbm).all()


def _calib_lines(path, rng, positions: bool):
    """The synthetic room as calib lines: 40 static points, 6 readings of each gateway at each, with the
    true position (or only the true distance)."""
    from blepos.wire.schemas import CalibBatch, CalibReading

    with RecordingWriter(path, site_id="synth") as w:
        for p_i in range(40):
            p = rng.uniform([1, 1], [11, 8])
            for rep in range(6):
                t = 100.0 + 20.0 * p_i + rep
                readings = []
                for a, x, y in ANCHORS:
                    d = math.sqrt((p[0] - x) ** 2 + (p[1] - y) ** 2 + (2.5 - HEIGHT_M) ** 2)
                    r = round(A_DBM[a] - 10 * GAMMA * math.log10(d / 1.78) + SIGMA_DB * rng.standard_normal(), 2)
                    readings.append(CalibReading(anchor_id=a, rssi_dbm=r, x_m=float(p[0]), y_m=float(p[1]))
                                    if positions else CalibReading(anchor_id=a, rssi_dbm=r, distance_m=d))
                w.write_calib(CalibBatch(target_id="tag", t_s=t, readings=tuple(readings)))
    return path


@pytest.mark.parametrize("positions", [True, False])
def test_train_from_calib_lines_learns_the_path_loss(room, positions, capsys):
    """Calib lines at static points: with positions they are epochs to cross-validate on; with distances
    only, the path loss is still fitted per anchor (no track, the default spec)."""
    rec = _calib_lines(room["dir"] / f"lines_{positions}.jsonl.gz", np.random.default_rng(11), positions)
    out = room["dir"] / f"lines_{positions}.npz"
    argv = ["--data", str(rec), "--site", str(room["site"]), "--out", str(out), "--specs", "PFL+per-anchor+tuned"]
    assert training.main(argv) == 0
    text = capsys.readouterr().out
    model = Model.load(out)
    np.testing.assert_allclose(model.params.anchor_pl.a_dbm, [A_DBM[a] for a, _, _ in ANCHORS], atol=1.5)
    if positions:
        assert "cross-validating" in text and model.spec == "PFL+per-anchor+tuned"
        assert model.params.info["motion_q_source"].startswith("walking default")
    else:
        assert "no positions" in text and model.cv == {}


@pytest.fixture(scope="module")
def four_sessions(tmp_path_factory):
    """The synthetic room walked in four sessions of different lengths (four folds to halve over)."""
    tmp = tmp_path_factory.mktemp("four")
    rng = np.random.default_rng(17)
    rec = _recording(tmp / "calib.jsonl.gz", rng, ((0.0, 30.0), (500.0, 40.0), (1000.0, 60.0), (1500.0, 80.0)))
    site = load_site(_site(tmp))
    return calib_track(read_recording(rec), site), site


def test_successive_halving_tracks_every_cell_on_the_smallest_folds_and_the_result_ignores_the_worker_count(
        four_sessions):
    track, site = four_sessions
    specs = ["PFL+per-anchor+tuned", "PFL+per-anchor+relative+tuned", "PFL+tuned", "PFL+per-anchor+selfcal+tuned",
             "PFG+tuned", "PFG+per-anchor+tuned"]
    seen = []
    cv1 = cross_validate(track, site, specs, workers=1, log=lambda s: None,
                         progress=lambda stage, done, total: seen.append((stage, done, total)))
    cv2 = cross_validate(track, site, specs, workers=2, log=lambda s: None)
    assert cv1["workers"] == 1 and cv2["workers"] == 2
    for key in ("table", "dropped", "candidates", "chosen", "cov_scale"):
        assert cv1[key] == cv2[key], key
    # the first rung: the smallest sessions, at least two and at least a quarter of the epochs
    sizes = [int((cv_folds(track)[0][f].tracked).sum()) for f in range(4)]
    rung = first_rung(np.array(sizes))
    assert cv1["first_rung"] == [f + 1 for f in rung] and 2 <= len(rung) < 4
    assert sum(sizes[f] for f in rung) >= 0.25 * sum(sizes)
    # every spec screened; the ones left after the first rung were tracked on it alone
    screened = {r["spec"] for r in cv1["table"]} | {r["spec"] for r in cv1["dropped"]}
    assert set(specs) <= screened
    assert cv1["dropped"] and all(r["folds"] == rung for r in cv1["dropped"])
    assert all(len(r["rmse_m_per_fold"]) == 4 for r in cv1["table"])
    # the progress: work done never shrinks and never passes the work planned
    done = [d for s, d, t in seen if not s.startswith("fitting")]
    assert done == sorted(done) and all(d <= t for s, d, t in seen)
    assert seen[-1][1] == seen[-1][2]


def test_first_rung_takes_the_smallest_folds_up_to_a_quarter_of_the_epochs():
    assert first_rung(np.array([100, 100])) == [0, 1]
    assert first_rung(np.array([400, 100, 300, 200])) == [1, 3]
    assert first_rung(np.array([400, 100, 300, 120])) == [1, 2, 3]
    assert first_rung(np.array([100, 100, 100, 100, 100, 100, 100, 100])) == [0, 1]
    assert first_rung(np.array([10, 10, 500, 500])) == [0, 1, 2]


def test_train_shows_a_progress_bar_with_the_time_left_in_a_terminal(room):
    """`blepos train` under a pseudo-terminal: tqdm's bar on stderr, with its elapsed<remaining clock."""
    import fcntl
    import os
    import pty
    import re
    import struct
    import subprocess
    import sys
    import termios

    out = room["dir"] / "pty.npz"
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))  # a terminal 120 columns wide
    proc = subprocess.Popen([sys.executable, "-m", "blepos.tools.cli", "train", "--data", str(room["calib"]),
                             "--site", str(room["site"]), "--out", str(out), "--no-classifier",
                             "--specs", "PFL+per-anchor+tuned,PFL+per-anchor+relative+tuned"],
                            stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            b = os.read(master, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not b:
            break
        chunks.append(b)
    os.close(master)
    assert proc.wait(timeout=300) == 0
    text = b"".join(chunks).decode("utf-8", "replace")
    assert "cross-validation" in text and "epochs" in text
    assert re.search(r"\d\d:\d\d<\d\d:\d\d", text) or re.search(r"\d\d:\d\d<\?", text), text[-2000:]
    assert "Traceback" not in text and "wrote" in text


def test_train_without_a_terminal_prints_no_bar(room, capsys):
    out = room["dir"] / "nobar.npz"
    assert training.main(["--data", str(room["calib"]), "--site", str(room["site"]), "--out", str(out),
                          "--no-classifier", "--specs", "PFL+per-anchor+tuned"]) == 0
    cap = capsys.readouterr()
    assert "\r" not in cap.err and "cross-validation:" not in cap.err and "epochs/s" not in cap.err
    assert "PFL+per-anchor+tuned" in cap.out


def test_a_radio_map_of_an_anchor_never_heard_has_a_finite_spread():
    """An anchor no training epoch heard (a fold of a short walk) cannot be held out: its spread is the
    pooled held-out RMS of the others, not NaN (which made every particle's likelihood NaN)."""
    from blepos.engine.fit import fit_radio_map

    rng = np.random.default_rng(3)
    M = 200
    xy = rng.uniform(0, 10, (M, 2))
    track = CalibTrack(np.arange(M, dtype=float), xy, np.zeros((M, 3)), np.zeros(M, int))
    R = rng.normal(0, 3.0, (M, 3))
    R[:, 2] = np.nan  # never heard
    R[5:, 1] = np.nan  # heard 5 times
    rm = fit_radio_map(track, R, (0, 10, 0, 10))
    assert np.all(np.isfinite(rm.sigma_db)) and np.all(rm.sigma_db > 0)
    assert rm.sigma_db[2] == pytest.approx(math.sqrt((rm.sigma_db[0] ** 2 + rm.sigma_db[1] ** 2) / 2))


def test_a_wall_loss_fit_over_too_short_a_span_of_distances_takes_the_fallback_line():
    """An anchor heard only from one spot fits any exponent (here a negative one); it takes the fallback's
    line and no wall term, as the per-anchor fit does (MIN_SPAN_M; an exponent at or below 0)."""
    from blepos.core.pathloss import PathLoss
    from blepos.engine.fit import fit_wall_loss

    rng = np.random.default_rng(4)
    M = 100
    d = np.column_stack([rng.uniform(1, 10, M), rng.uniform(3.0, 3.5, M)])
    n = rng.integers(0, 2, (M, 2))
    rssi = -60 - 22 * np.log10(d / 1.78) - 3 * n
    rssi[:, 1] = -70 + 25 * np.log10(d[:, 1] / 1.78) + rng.normal(0, 2, M)  # exponent about -2.5
    fb = PathLoss(np.array([-61.0, -62.0]), np.array([2.1, 2.3]), np.array([4.0, 5.0]), 1.78)
    fit = fit_wall_loss(rssi, d, n, fallback=fb)
    assert fit.los.gamma[0] == pytest.approx(2.2) and fit.wall_db[0] == pytest.approx(3.0)
    assert (fit.los.a_dbm[1], fit.los.gamma[1], fit.los.sigma_db[1], fit.wall_db[1]) == (-62.0, 2.3, 5.0, 0.0)


def test_a_survey_recorded_as_blepos_mark_holds_teaches_no_motion_noise(tmp_path):
    """A survey marks the truth only while the tag stands (every second of a hold); between points the
    truth is a straight line between two marks, with no acceleration. calib_track gives each epoch the
    time between its bracketing truth poses, and motion noise comes only from measured stretches: the
    survey's are all holds, so the walking default is used (None), while the same epochs taken as
    measured give a q far below a walker's."""
    from blepos.tools.experiments.effort import write_recording
    from blepos.tools.experiments.selfcal import Truth, building, readings
    from blepos.tools.sim.propagation import shadowing_field
    from blepos.tools.sim.trajectories import survey_route

    site = building("office")
    rng = np.random.default_rng(0)
    K = len(site.anchors)
    t, xy, point = survey_route(site, spacing_m=10.0, hold_s=5.0)
    still = point >= 0
    rssi = readings(site, Truth(2.0, 0.0, np.zeros(K)), shadowing_field(rng, site.bounds, K, 3.0, 3.0), rng, xy)
    site_path = tmp_path / "site.json"
    save_site(site, site_path)
    write_recording(tmp_path / "survey.jsonl.gz", site, 100.0 + t, rssi, 100.0 + t[still], xy[still], "survey")
    track = calib_track(read_recording(tmp_path / "survey.jsonl.gz"), load_site(site_path))
    assert track.truth_gap_s is not None
    walking = track.truth_gap_s > 2.0
    assert 0.2 < walking.mean() < 0.9  # the walks between the points are interpolated over several seconds
    assert motion_noise_q(track) is None
    import dataclasses

    assert motion_noise_q(dataclasses.replace(track, truth_gap_s=None)) < 0.1
