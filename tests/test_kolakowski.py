"""Kolakowski data set importer: counts, ranges, anchor mapping, round trips, geometric LOS labels, fixtures.

The data-set tests read the real files (CC BY 4.0, doi:10.5281/zenodo.5457591)
of the raw data set (tests/data/kolakowski_ble_calib2021, or BLEPOS_KOLAKOWSKI_DIR: tests/data_helpers.py).
References are read independently here
with csv.DictReader (by column name), not through the importer's loaders.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from blepos.tools.datasets import cli as datasets_cli
from blepos.tools.datasets import kolakowski as kol
from blepos.wire.recording import read_recording
from blepos.wire.site import Site, load_site
from data_helpers import KOLAKOWSKI_DIR

DATA_DIR = KOLAKOWSKI_DIR

TRACKS = {"calibration": kol.CALIBRATION_CSV, "robot": kol.ROBOT_CSV, "walk": kol.WALK_CSV}
ROWS = {"calibration": 4104, "robot": 719, "walk": 876}


def dict_rows(rel: str) -> list[dict[str, str]]:
    with (DATA_DIR / rel).open(newline="") as fh:
        return list(csv.DictReader(fh))


def ref_rssi(rel: str) -> np.ndarray:
    """(M, 6) from the csv by column name; NaN for empty cells."""
    cols = [f"rssi_{k}" for k in range(1, 7)]
    return np.array([[float(r[c]) if r[c] else np.nan for c in cols] for r in dict_rows(rel)])


def scans_to_matrix(scans, m: int) -> np.ndarray:
    """Rebuild the (M, 6) RSSI matrix from gateway scans (seq = row)."""
    out = np.full((m, 6), np.nan)
    col = {a: k for k, a in enumerate(kol.ANCHOR_IDS)}
    for s in scans:
        assert s.kind == "gateway" and len(s.readings) == 1 and s.readings[0].id == "tag"
        assert np.isnan(out[s.seq, col[s.source_id]]), "one scan per (row, anchor)"
        out[s.seq, col[s.source_id]] = s.readings[0].rssi_dbm
    return out


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    out = tmp_path_factory.mktemp("kolakowski")
    return kol.import_kolakowski(DATA_DIR, out)


@pytest.fixture(scope="module")
def recordings(imported):
    return {name: read_recording(imported[name]) for name in TRACKS}


# --------------------------------------------------------------------------- loaders


@pytest.mark.parametrize("name", list(TRACKS))
def test_counts_and_ranges(name):
    t_s, xy, rssi = kol.load_track(DATA_DIR / TRACKS[name])
    m = ROWS[name]
    assert t_s.shape == (m,) and rssi.shape == (m, 6)
    assert np.all(np.diff(t_s) > 0)
    assert 1.6e9 < t_s[0] < 1.7e9  # unix seconds (2021), not ns
    np.testing.assert_allclose(np.diff(t_s).min(), 1 / 3, atol=1e-6)
    heard = rssi[~np.isnan(rssi)]
    assert heard.size > 0 and np.all((heard >= -110) & (heard <= -20))
    np.testing.assert_array_equal(rssi, ref_rssi(TRACKS[name]))
    if name == "walk":
        assert xy is None
        return
    assert xy.shape == (m, 2)
    site = kol.build_site(DATA_DIR)
    assert np.all(site.bounds.contains(xy))
    ref = dict_rows(TRACKS[name])
    np.testing.assert_array_equal(xy, [[float(r["x"]), float(r["y"])] for r in ref])
    np.testing.assert_allclose(t_s, [float(r["ts"]) / 1e9 for r in ref], rtol=0, atol=1e-6)


def test_robot_track_duration_and_full_hearing():
    t_s, _, rssi = kol.load_track(DATA_DIR / kol.ROBOT_CSV)
    assert t_s[-1] - t_s[0] == pytest.approx(352.0, abs=1e-3)
    assert not np.isnan(rssi).any()  # the data set kept only rows all six anchors heard


def test_anchor_mapping():
    ids, xyz = kol.load_anchors(DATA_DIR)
    assert ids == ("a1", "a2", "a3", "a4", "a5", "a6")
    ref = {int(r["id"]): (float(r["x"]), float(r["y"]), float(r["z"])) for r in dict_rows("anchors.csv")}
    np.testing.assert_array_equal(xyz, [ref[k] for k in range(1, 7)])
    site = kol.build_site(DATA_DIR)
    assert site.anchor_ids() == ids
    np.testing.assert_array_equal(site.anchor_positions(), xyz)
    assert all(a.role == "gateway" for a in site.anchors)


def test_rssi_column_k_is_strongest_near_anchor_k():
    """Physical check of the mapping: column k is >= 5 dB stronger within 2 m of anchor k than beyond 4 m."""
    _, xyz = kol.load_anchors(DATA_DIR)
    _, xy, rssi = kol.load_track(DATA_DIR / kol.CALIBRATION_CSV)
    d = np.linalg.norm(xy[:, None, :] - xyz[None, :, :2], axis=2)
    for k in range(6):
        near, far = rssi[d[:, k] < 2, k], rssi[d[:, k] > 4, k]
        assert np.nanmean(near) > np.nanmean(far) + 5.0, f"rssi_{k + 1}"


def test_layout_is_one_closed_axis_aligned_polygon():
    polys = kol.load_layout(DATA_DIR)
    assert len(polys) == 1
    (p,) = polys
    assert p.shape == (38, 2) and np.array_equal(p[0], p[-1])
    walls = kol.load_walls(DATA_DIR)
    assert walls.shape == (37, 4)
    assert np.all((walls[:, 0] == walls[:, 2]) | (walls[:, 1] == walls[:, 3]))
    np.testing.assert_array_equal(walls[:, 2:], walls[np.r_[1:37, 0], :2])  # chained and closed


def test_layout_separators_split_polylines(tmp_path):
    f = tmp_path / "layout.csv"
    f.write_text("x,y\n0,0\n1,0\n1,0\n1,1\n\n5,5\n6,5\nnan,nan\n7,7\n8,7\n,\n9,9\n")
    polys = kol.load_layout(f)
    assert [p.tolist() for p in polys] == [[[0, 0], [1, 0], [1, 1]], [[5, 5], [6, 5]], [[7, 7], [8, 7]]]
    np.testing.assert_array_equal(kol.load_walls(f), [[0, 0, 1, 0], [1, 0, 1, 1], [5, 5, 6, 5], [7, 7, 8, 7]])


def test_missing_files_are_named(tmp_path):
    assert kol.missing_files(tmp_path) == list(kol.REQUIRED_FILES)
    with pytest.raises(kol.DatasetError, match="anchors.csv"):
        kol.import_kolakowski(tmp_path, tmp_path / "out")


def test_reference_path():
    ref = kol.load_reference_path(DATA_DIR)
    assert ref.shape == (9, 4)
    np.testing.assert_array_equal(ref[0], [1.46, 6.24, 0.28, 6.24])
    np.testing.assert_array_equal(ref[6], [3.24, 0.9, 3.63, 3.25])  # starts again at the spur's root


# --------------------------------------------------------------------------- written files


def test_site_file(imported):
    site = load_site(imported["site"])
    assert site == kol.build_site(DATA_DIR)
    assert site.site_id == "kolakowski-flat" and site.mode == "gateway"
    assert site.receiver_height_m == 1.3
    for needle in ("Kolakowski", "Sensors 21, 6270 (2021)", "doi:10.5281/zenodo.5457591", "CC BY 4.0"):
        assert needle in site.attribution
    b = site.bounds
    assert (b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m) == pytest.approx((-0.5, 9.57, -0.5, 7.6))
    assert len(site.walls) == 37 and all(w.attenuation_db == 2.5 for w in site.walls)
    # An interior wall is two drawn faces: 5 dB in total; the doorway next to it: 0 dB.
    assert site.attenuation_db(np.array([0.3, 1.0]), np.array([0.3, 3.0])) == pytest.approx(5.0)
    assert site.attenuation_db(np.array([1.1, 1.0]), np.array([1.1, 3.0])) == 0.0


def test_wall_attenuation_option(tmp_path):
    site = kol.build_site(DATA_DIR, wall_attenuation_db=8.0)
    assert all(w.attenuation_db == 4.0 for w in site.walls)
    with pytest.raises(ValueError):
        kol.build_site(DATA_DIR, wall_attenuation_db=-1.0)


@pytest.mark.parametrize("name", list(TRACKS))
def test_recordings_load_back_with_the_same_numbers(recordings, name):
    rec = recordings[name]
    t_s, xy, rssi = kol.load_track(DATA_DIR / TRACKS[name])
    assert rec.header.site_id == "kolakowski-flat"
    assert "CC BY 4.0" in rec.header.attribution and "zenodo.5457591" in rec.header.attribution
    assert rec.header.meta["rows"] == ROWS[name]
    assert len(rec.scans) == int((~np.isnan(rssi)).sum())
    np.testing.assert_array_equal(scans_to_matrix(rec.scans, len(t_s)), rssi)
    np.testing.assert_array_equal(np.array([s.t_s for s in rec.scans]), t_s[[s.seq for s in rec.scans]])
    assert all(s.site_id == "kolakowski-flat" for s in rec.scans)
    per_anchor = {a: sum(s.source_id == a for s in rec.scans) for a in kol.ANCHOR_IDS}
    assert per_anchor == rec.header.meta["readings_per_anchor"]
    if xy is None:
        assert rec.targets() == ()
        return
    truth = rec.truth["tag"]
    np.testing.assert_array_equal(truth.t_s, t_s)
    np.testing.assert_array_equal(np.c_[truth.x_m, truth.y_m], xy)
    np.testing.assert_array_equal(truth.z_m, 1.3)


def test_walk_header_carries_reference_path(recordings):
    meta = recordings["walk"].header.meta
    np.testing.assert_array_equal(meta["reference_path_segments_m"], kol.load_reference_path(DATA_DIR))
    assert meta["reference_path_chain_breaks"] == [6]


def test_calibration_sessions(recordings):
    sessions = recordings["calibration"].header.meta["sessions"]
    assert [s["first_row"] for s in sessions] == [0, 1707, 3078, 3568]
    assert sum(s["rows"] for s in sessions) == 4104


def test_attribution_file(imported):
    text = imported["attribution"].read_text()
    assert "CC BY 4.0" in text and "10.5281/zenodo.5457591" in text
    assert (DATA_DIR / "LICENSE.md").read_text().strip()[:200] in text
    assert (DATA_DIR / "SOURCE.txt").read_text().strip()[:200] in text


# --------------------------------------------------------------------------- geometric labels


def test_geometric_labels_hand_made():
    walls = np.array([[1.0, -1.0, 1.0, 1.0], [3.0, -1.0, 3.0, 1.0]])  # two parallel walls at x = 1 and x = 3
    anchors = np.array([[0.5, 0.0], [2.0, 0.0], [4.0, 0.0], [2.0, 5.0]])
    tags = np.array([[0.0, 0.0], [2.0, 0.5]])
    got = kol.geometric_labels(walls, tags, anchors)
    #                  none  one  two  over the wall ends
    np.testing.assert_array_equal(got, [[0, 1, 2, 0], [1, 0, 1, 0]])
    site = Site(
        site_id="t", mode="gateway",
        anchors=[{"id": f"g{i}", "x_m": x, "y_m": y, "z_m": 2.0} for i, (x, y) in enumerate(anchors)],
        bounds={"xmin_m": -1, "xmax_m": 5, "ymin_m": -2, "ymax_m": 6},
        walls=[{"x1_m": a, "y1_m": b, "x2_m": c, "y2_m": d, "attenuation_db": 5.0} for a, b, c, d in walls],
    )
    np.testing.assert_array_equal(kol.geometric_labels(site, tags), got)
    heard = np.array([[True, True, False, True], [True, False, False, True]])
    np.testing.assert_array_equal(kol.los_share_per_anchor(got), [0.5, 0.5, 0.0, 1.0])
    np.testing.assert_array_equal(kol.los_share_per_anchor(got, heard), [0.5, 0.0, np.nan, 1.0])
    with pytest.raises(ValueError):
        kol.geometric_labels(walls, tags)


def test_geometric_labels_in_the_flat():
    site = kol.build_site(DATA_DIR)
    tag = np.array([[4.0, 4.0]])  # middle of the living room
    crossed = kol.geometric_labels(site, tag)[0]
    assert crossed[3] == 0  # a4 (3.79, 7.06): same room
    assert crossed[1] == 2  # a2 (0.79, 6.75): behind the x = 2.58 / 2.70 wall (two faces)


def test_los_links_are_stronger_at_the_same_distance():
    """The geometric label carries signal: at every distance, LOS links are > 3 dB stronger than NLOS ones."""
    site = kol.build_site(DATA_DIR)
    _, xy, rssi = kol.load_track(DATA_DIR / kol.CALIBRATION_CSV)
    a = site.anchor_positions()
    d = np.sqrt(np.linalg.norm(xy[:, None, :] - a[None, :, :2], axis=2) ** 2 + (a[:, 2] - 1.3) ** 2)
    los = kol.geometric_labels(site, xy) == 0
    for lo, hi in [(1, 2), (2, 3), (3, 4), (4, 5), (5, 7)]:
        m = (d >= lo) & (d < hi) & ~np.isnan(rssi)
        assert np.mean(rssi[m & los]) > np.mean(rssi[m & ~los]) + 3.0, (lo, hi)


def test_summary_los_shares():
    s = kol.summarize(DATA_DIR)
    assert s["layout"] == {"polylines": 1, "vertices": [38], "closed": [True], "walls": 37, "axis_aligned": True}
    assert {k: v["rows"] for k, v in s["tracks"].items()} == ROWS
    assert s["tracks"]["walk"]["los_share_per_anchor"] is None
    share = s["tracks"]["calibration"]["los_share_per_anchor"]
    assert all(0.0 < v < 1.0 for v in share.values())


# --------------------------------------------------------------------------- CLI


def test_cli(tmp_path, capsys):
    assert datasets_cli.main(["kolakowski", str(DATA_DIR), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "calibration: 4104 rows" in out and "LOS share" in out and "bounds: x [-0.5, 9.57] m" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["site.json", "calibration.jsonl.gz", "robot.jsonl.gz", "walk.jsonl.gz", "ATTRIBUTION.md"]
    )


def test_cli_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        kol.main([str(tmp_path), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "does not look like the Kolakowski data set" in err and "layout.csv" in err
    assert not (tmp_path / "out").exists()
    assert datasets_cli.main(["nope"]) == 2
    assert datasets_cli.main([]) == 0
    assert "kolakowski" in capsys.readouterr().out


# --------------------------------------------------------------------------- bundled fixtures


def test_bundled_fixtures_load():
    site = load_site(kol.fixture_path("site"))
    assert site.site_id == "kolakowski-flat" and site.mode == "gateway" and len(site.anchors) == 6
    assert "CC BY 4.0" in site.attribution
    for name, rows in (("robot", 719), ("calibration", 4104)):
        path = kol.fixture_path(name)
        assert path.stat().st_size < 1_500_000
        rec = read_recording(path)
        assert rec.header.meta["rows"] == rows and len(rec.truth["tag"].t_s) == rows
        assert "CC BY 4.0" in rec.header.attribution
    text = (kol.fixture_path("site").parent / "ATTRIBUTION.md").read_text()
    for needle in ("Kolakowski", "10.5281/zenodo.5457591", "CC BY 4.0", "Sensors", "6270"):
        assert needle in text


def test_bundled_fixtures_match_a_fresh_import(imported, recordings):
    assert load_site(kol.fixture_path("site")) == load_site(imported["site"])
    assert json.loads(kol.fixture_path("site").read_text()) == json.loads(imported["site"].read_text())
    for name in ("robot", "calibration"):
        bundled, fresh = read_recording(kol.fixture_path(name)), recordings[name]
        assert bundled.header == fresh.header
        assert bundled.scans == fresh.scans
        for f in ("t_s", "x_m", "y_m", "z_m"):
            np.testing.assert_array_equal(getattr(bundled.truth["tag"], f), getattr(fresh.truth["tag"], f))
