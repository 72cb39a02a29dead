"""The dashboard: its pure state (ellipse, latest-wins inbox, trails, health), and the live map in
real headless Chromium (Debian's) against the real pipeline.

The browser test runs `blepos router` + ingest + classifier + localizer (zenoh_helpers.Pipeline, the
demo's commands) and `blepos dashboard`, replays the first 100 s of the bundled Kolakowski robot
track, and reads what the page draws from its SVG. References: the poses the test's own Zenoh
subscriber recorded (every marker position the page shows must be one of them, the last one must
be the last pose), numpy's eigendecomposition for the ellipse, the site file for /api/site. A
screenshot is kept in test-artifacts/dashboard.png (git-ignored).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from tool_helpers import require_tool
from zenoh_helpers import BusRecorder, Pipeline, client_config, free_port, service_output, start_cli, stop_service
from zenoh_helpers import router, wait_alive, wait_for, wait_settled  # noqa: F401 - router: fixture

from blepos.wire import codec
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.engine.model import LosModel
from blepos.wire.recording import read_recording
from blepos.tools.replay import replay
from blepos.wire.schemas import PoseEstimate
from blepos.services.dashboard.state import DashboardState, Inbox, RawSample, apply_samples, ellipse_2sigma, site_json
from blepos.wire.site import load_site

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _pose(target="tag", t_s=1.0, x=1.0, y=2.0, cov=((0.5, 0.1), (0.1, 0.2)), nlos=()):
    return PoseEstimate(target_id=target, t_s=t_s, x_m=x, y_m=y, cov_xy_m2=cov, n_eff=50.0,
                        anchors_used=("a1", "a2", "a3"), anchors_nlos=tuple(nlos), classifier_version="v1",
                        spec="PFG-C")


@pytest.fixture(scope="module")
def site():
    return load_site(bundled("site"))


# --------------------------------------------------------------------------- pure parts


def test_ellipse_matches_numpy_eigh(rng):
    for _ in range(200):
        a = rng.normal(size=(2, 2)) * rng.uniform(0.01, 10)
        cov = a @ a.T
        ax, bx, angle = ellipse_2sigma(cov.tolist())
        lam, vec = np.linalg.eigh(cov)
        assert math.isclose(ax, 2 * math.sqrt(lam[1]), rel_tol=1e-9, abs_tol=1e-12)
        assert math.isclose(bx, 2 * math.sqrt(max(lam[0], 0)), rel_tol=1e-7, abs_tol=1e-7)
        if lam[1] - lam[0] > 1e-9 * lam[1]:
            assert abs(abs(np.dot(vec[:, 1], (math.cos(angle), math.sin(angle)))) - 1) < 1e-9
    assert ellipse_2sigma(((4.0, 0.0), (0.0, 1.0))) == (4.0, 2.0, 0.0)
    assert ellipse_2sigma(((0.0, 0.0), (0.0, 0.0))) == (0.0, 0.0, 0.0)


def test_inbox_latest_wins_per_key():
    box = Inbox()
    for i in range(3):
        box.put(RawSample("pose", "k/pose/a", bytes([i]), "", float(i)))
    box.put(RawSample("pose", "k/pose/b", b"b", "", 9.0))
    box.put(RawSample("model", "k/pose/a", b"m", "", 9.0))  # another kind: its own slot
    got = box.take(0.0)
    assert [(s.kind, s.key, s.payload) for s in got] == [("pose", "k/pose/a", b"\x02"), ("pose", "k/pose/b", b"b"),
                                                         ("model", "k/pose/a", b"m")]
    assert (box.put_count, box.replaced) == (5, 2) and box.take(0.0) == []


def test_inbox_keeps_every_truth_sample_up_to_a_bound():
    box = Inbox(max_kept=3)
    for i in range(5):
        box.put(RawSample("truth", "k/truth/a", bytes([i]), "", float(i)))
    assert [s.payload for s in box.take(0.0)] == [b"\x02", b"\x03", b"\x04"]
    assert (box.put_count, box.replaced) == (5, 2)


def test_state_scores_poses_against_the_interpolated_truth(site):
    """Truth at t = 100, 101, 102 s along x: a pose at 100.5 s, x = 101 is 0.5 m off (by hand); a pose
    after the last truth waits until the truth passes it; a pose before the truth, or across a gap over
    2 s, is not scored; the truth going back in time (a replay loop) starts afresh."""
    from blepos.wire.schemas import TruthPosition

    st = DashboardState(site, Keys(site.site_id))

    def truth(t, x):
        st.apply_truth(TruthPosition(target_id="tag", t_s=t, x_m=x, y_m=2.0))

    st.apply_pose(_pose(t_s=99.0, x=0.0, y=2.0), 0.0)  # before any truth
    for t in (100.0, 101.0, 102.0):
        truth(t, t)
    st.apply_pose(_pose(t_s=100.5, x=101.0, y=2.0), 1.0)
    st.apply_pose(_pose(t_s=102.5, x=102.5, y=3.0), 2.0)  # beyond the truth: pending
    (t,) = st.poses(0)["targets"]
    assert t["errors"] == [[100.5, 0.5]] and t["truth"] == {"t_s": 102.0, "x_m": 102.0, "y_m": 2.0}
    truth(103.0, 103.0)
    (t,) = st.poses(0)["targets"]
    assert t["errors"] == [[100.5, 0.5], [102.5, 1.0]]
    truth(110.0, 110.0)
    st.apply_pose(_pose(t_s=106.0, x=106.0, y=2.0), 3.0)  # inside a 7 s gap of the truth
    assert len(st.poses(0)["targets"][0]["errors"]) == 2
    truth(100.0, 5.0)  # back in time: a new pass
    assert st.poses(0)["targets"][0]["truth"]["x_m"] == 5.0


def test_state_trail_versions_and_late_poses(site):
    keys = Keys(site.site_id)
    st = DashboardState(site, keys, trail_points=5)
    for i in range(8):
        st.apply_pose(_pose(t_s=10.0 + i, x=float(i)), t_recv_s=100.0 + i)
    st.apply_pose(_pose(t_s=5.0, x=-1.0), t_recv_s=200.0)  # an older epoch arriving late is not drawn
    snap = st.poses(0, now_s=110.0)
    (t,) = snap["targets"]
    assert t["x_m"] == 7.0 and t["trail"] == [[float(i), 2.0] for i in range(3, 8)]
    assert math.isclose(t["age_s"], 3.0) and t["ellipse"]["sigma"] == 2.0
    v = snap["version"]
    assert st.poses(v)["targets"] == []
    st.apply_pose(_pose(target="other"), t_recv_s=120.0)
    assert [x["target_id"] for x in st.poses(v)["targets"]] == ["other"]
    assert st.forget_idle(now_s=107.0 + 300.5) == ["tag"]
    assert st.poses(v)["removed"] == ["tag"]


def test_state_health_from_tokens_and_reports(site):
    keys = Keys(site.site_id)
    st = DashboardState(site, keys)
    st.apply_alive(keys.alive("ingest", "h-1"), True, 10.0)
    st.apply_alive(keys.alive("localizer", "h-2"), True, 10.0)
    st.apply_alive(keys.alive("localizer", "h-2"), False, 12.0)
    st.apply_alive("other/site/alive/x/y", True, 10.0)  # not this site: ignored
    h = {s["service"]: s for s in st.health(20.0)["services"]}
    assert set(h) == {"ingest", "classifier", "localizer"}
    assert h["ingest"]["alive"] and h["ingest"]["instances"] == ["h-1"] and h["ingest"]["up_s"] == 10.0
    assert not h["localizer"]["alive"] and h["localizer"]["down_since_s"] == 12.0
    assert not h["classifier"]["alive"] and h["classifier"]["down_since_s"] is None


def test_state_keeps_the_newest_beacon_health(site):
    from blepos.wire.schemas import BeaconHealth

    keys = Keys(site.site_id)
    st = DashboardState(site, keys)
    a = site.anchor_ids()[0]
    samples = [RawSample("health", keys.health(a), codec.encode(BeaconHealth(
        anchor_id=a, t_s=t, status=status, readings=n, unheard_expected_s=0.0)), codec.ENCODING_MSGPACK, 1.0)
        for t, status, n in ((10.0, "ok", 5), (20.0, "drifting", 9), (15.0, "ok", 7))]
    assert apply_samples(st, samples) == []
    b = st.health(30.0)["beacons"]
    assert list(b) == [a] and b[a]["status"] == "drifting" and b[a]["readings"] == 9  # the late t=15 lost


def test_state_shows_each_localizers_newest_self_calibration(site):
    from blepos.wire.schemas import SelfCalEstimate

    keys = Keys(site.site_id)
    st = DashboardState(site, keys)
    ids = site.anchor_ids()

    def est(inst, t, off):
        return RawSample("selfcal", keys.selfcal(inst), codec.encode(SelfCalEstimate(
            instance_id=inst, t_s=t, spec="PFL+per-anchor+selfcal+tuned", offset_db=off, offset_sd_db=1.0,
            gamma=2.5, gamma_delta=0.78, anchor_ids=ids, gains_db=(0.0,) * len(ids), epoch_offset_sd_db=2.0,
            epochs=int(t))), codec.ENCODING_MSGPACK, 1.0)

    assert apply_samples(st, [est("l1", 10.0, 3.0), est("l1", 20.0, 9.0), est("l1", 15.0, 5.0),
                              est("l2", 5.0, -1.0)]) == []
    sc = st.health(30.0)["selfcal"]
    assert sorted(sc) == ["l1", "l2"] and sc["l1"]["offset_db"] == 9.0 and sc["l2"]["epochs"] == 5


def test_apply_samples_rejects_with_a_reason(site):
    keys = Keys(site.site_id)
    st = DashboardState(site, keys)
    good = _pose()
    samples = [
        RawSample("pose", keys.pose("tag"), codec.encode(good), codec.ENCODING_MSGPACK, 1.0),
        RawSample("pose", keys.pose("x"), b"\xc1 not msgpack", codec.ENCODING_MSGPACK, 1.0),
        RawSample("pose", keys.pose("x"), msgpack.packb({"target_id": "x"}), codec.ENCODING_MSGPACK, 1.0),
        RawSample("pose", keys.pose("elsewhere"), codec.encode(good), codec.ENCODING_MSGPACK, 1.0),
    ]
    failed = apply_samples(st, samples)
    assert [e.reason_code for _, e in failed] == ["malformed", "schema", "schema"]
    assert st.rejected_by_reason == {"malformed": 1, "schema": 2}
    assert [t["target_id"] for t in st.poses()["targets"]] == ["tag"]


# --------------------------------------------------------------------------- in Chromium

_MARKER_JS = """() => {
  const m = document.querySelector('#layer-targets g.target[data-target="tag"] .marker');
  if (!m || !m.hasAttribute('data-x-m')) return null;
  return [Number(m.dataset.xM), Number(m.dataset.yM), Number(m.dataset.tS)];
}"""

_FINAL_JS = """() => {
  const g = document.querySelector('#layer-targets g.target[data-target="tag"]');
  const rows = {};
  for (const tr of document.querySelectorAll('#services tbody tr'))
    rows[tr.dataset.service] = tr.querySelector('td.state').textContent;
  return {
    nlos: g.dataset.nlos,
    nlosAnchors: [...document.querySelectorAll('#layer-anchors g.anchor.nlos')].map(a => a.dataset.anchor).sort(),
    rx: Number(g.querySelector('.ellipse').getAttribute('rx')),
    ry: Number(g.querySelector('.ellipse').getAttribute('ry')),
    trail: g.querySelector('.trail').getAttribute('points').trim().split(' ').map(p => p.split(',').map(Number)),
    links: document.querySelectorAll('#layer-links line').length,
    nlosLinks: document.querySelectorAll('#layer-links line.nlos').length,
    model: document.getElementById('model').textContent,
    conn: document.getElementById('conn').textContent,
    walls: document.querySelectorAll('#layer-walls line').length,
    anchors: [...document.querySelectorAll('#layer-anchors g.anchor')].map(a => a.dataset.anchor).sort(),
    beaconHealth: Object.fromEntries([...document.querySelectorAll('#layer-anchors g.anchor')]
      .map(a => [a.dataset.anchor, a.dataset.health || null])),
    services: rows,
    counts: document.getElementById('counts').textContent,
  };
}"""


_TRUTH_JS = """() => {
  const m = document.querySelector('#layer-targets g.target .truth');
  const plot = document.getElementById('error-plot');
  return {visibility: m ? m.getAttribute('visibility') : null, x: m ? +m.dataset.xM : null,
          y: m ? +m.dataset.yM : null, points: +(plot.dataset.points || 0),
          caption: document.getElementById('error-caption').textContent};
}"""


def _get_json(url: str):
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


@pytest.mark.integration
def test_live_map_in_chromium(site, tmp_path):
    require_tool("chromium", CHROMIUM)
    from playwright.sync_api import sync_playwright

    rec = read_recording(bundled("robot"))
    t0 = rec.scans[0].t_s
    part = dataclasses.replace(rec, scans=[s for s in rec.scans if s.t_s - t0 <= 100.0])
    model = LosModel.load(bundled("model"))
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    console: list[tuple[str, str]] = []
    seen: list[tuple[float, float, float]] = []
    dash = None
    with Pipeline(bundled("site"), bundled("model")) as pipe:
        try:
            dash = start_cli(["dashboard", "--site", str(bundled("site")), "--connect", pipe.endpoint,
                              "--http-port", str(port), "--log-format", "text", "--stats-interval-s", "0"],
                             name="dashboard")
            with zenoh.open(client_config(pipe.endpoint)) as session, sync_playwright() as pw:
                bus = BusRecorder(session, pipe.keys)
                pipe.wait_alive(session)
                wait_alive(session, pipe.keys, "dashboard", proc=dash)
                ctx = pw.chromium.launch_persistent_context(
                    str(tmp_path / "chromium-profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
                    viewport={"width": 1400, "height": 820})
                try:
                    page = ctx.new_page()
                    page.on("console", lambda m: console.append((m.type, m.text)))
                    page.on("pageerror", lambda e: console.append(("pageerror", str(e))))
                    page.goto(url)
                    page.wait_for_function("() => window.bleposDashboard.site !== null && window.bleposDashboard.connected",
                                           timeout=30_000)
                    done = threading.Event()
                    n_sent: list[int] = []
                    th = threading.Thread(target=lambda: (n_sent.append(replay(session, pipe.keys, part, speed=20)),
                                                          done.set()), daemon=True)
                    th.start()
                    while not done.is_set():
                        p = page.evaluate(_MARKER_JS)
                        if p is not None and (not seen or p != seen[-1]):
                            seen.append(tuple(p))
                        time.sleep(0.1)
                    th.join(30)
                    assert n_sent == [len(part.scans)]
                    settled, counts = wait_settled(bus.counts, lambda c: c[2] >= c[0] > 0, quiet_s=1.5, timeout=60,
                                                   check=pipe.check)
                    assert settled, f"pipeline did not settle: {counts}\n{pipe.logs()}"
                    poses = sorted(bus.poses(), key=lambda p: p.t_s)
                    last = poses[-1]
                    # the page catches up with the last pose
                    assert wait_for(lambda: (page.evaluate(_MARKER_JS) or [0, 0, -1])[2] == last.t_s, timeout=20), \
                        f"page shows {page.evaluate(_MARKER_JS)}, last pose t_s {last.t_s}"
                    seen.append(tuple(page.evaluate(_MARKER_JS)))
                    final = page.evaluate(_FINAL_JS)
                    assert wait_for(lambda: page.evaluate(_TRUTH_JS)["points"] > 0, timeout=20), \
                        page.evaluate(_TRUTH_JS)
                    truth_drawn = page.evaluate(_TRUTH_JS)
                    api_poses = _get_json(url + "api/poses")
                    api_site = _get_json(url + "api/site")
                    health = _get_json(url + "api/health")
                    # beacon health (the localizer's health/{anchor}): the map shows each anchor's status
                    assert wait_for(lambda: len(_get_json(url + "api/health")["beacons"]) == len(site.anchors),
                                    timeout=30), _get_json(url + "api/health")["beacons"]

                    def beacon_status_shown() -> bool:
                        want = {a: b["status"] for a, b in _get_json(url + "api/health")["beacons"].items()}
                        return page.evaluate(_FINAL_JS)["beaconHealth"] == want

                    assert wait_for(beacon_status_shown, timeout=20), (
                        page.evaluate(_FINAL_JS)["beaconHealth"], _get_json(url + "api/health")["beacons"])
                    ARTIFACTS.mkdir(exist_ok=True)
                    shot = ARTIFACTS / "dashboard.png"
                    page.screenshot(path=str(shot))
                    print(f"\nscreenshot: {shot}")

                    # a service that dies shows as down (its liveliness token goes with its session)
                    pipe.kill("classifier")
                    assert wait_for(lambda: page.evaluate(_FINAL_JS)["services"].get("classifier") == "down",
                                    timeout=30), page.evaluate(_FINAL_JS)["services"]
                finally:
                    ctx.close()
                bus.close()
        finally:
            if dash is not None:
                rc = stop_service(dash)
    assert rc == 0, service_output(dash)[-3000:]

    # no console errors or uncaught exceptions on the page
    assert [m for m in console if m[0] in ("error", "pageerror")] == [], console
    # the marker moved, and every position it showed is a pose the localizer published
    by_t = {p.t_s: p for p in poses}
    assert len(seen) >= 5, seen
    for x, y, t in seen:
        assert t in by_t, (x, y, t)
        assert math.isclose(x, by_t[t].x_m, abs_tol=1e-9) and math.isclose(y, by_t[t].y_m, abs_tol=1e-9)
    xy = np.array([(x, y) for x, y, _ in seen])
    assert np.ptp(xy, axis=0).max() > 0.5, xy  # the robot drives metres in these 100 s
    # the final drawing is the last pose: NLOS anchors highlighted, ellipse, trail, links
    assert final["nlos"] == ",".join(last.anchors_nlos)
    assert final["nlosAnchors"] == sorted(last.anchors_nlos)
    assert final["links"] == len(last.anchors_used) and final["nlosLinks"] == len(last.anchors_nlos)
    lam = np.linalg.eigvalsh(np.asarray(last.cov_xy_m2))
    assert math.isclose(final["rx"], 2 * math.sqrt(lam[1]), rel_tol=1e-9)
    assert math.isclose(final["ry"], 2 * math.sqrt(max(lam[0], 0.0)), rel_tol=1e-6, abs_tol=1e-9)
    assert 2 <= len(final["trail"]) <= 40 and final["trail"][-1] == [last.x_m, last.y_m]
    assert model.version in final["model"] and final["conn"] == "live"
    assert final["counts"].startswith("1 target(s); poses received "), final["counts"]
    assert int(final["counts"].split("poses received ")[1].split(";")[0]) > 0, final["counts"]
    assert final["walls"] == len(site.walls) and final["anchors"] == sorted(site.anchor_ids())
    assert final["services"] == {"classifier": "alive", "dashboard": "alive", "ingest": "alive", "localizer": "alive"}
    # the replayed truth: the cross at the last truth line of the replayed span, and every error the
    # page plots is the distance from a published pose to the recording's truth at that pose's time
    target = last.target_id
    tr = rec.truth[target]
    last_truth = int(np.searchsorted(tr.t_s, part.scans[-1].t_s, "left"))
    assert truth_drawn["visibility"] == "visible"
    assert (truth_drawn["x"], truth_drawn["y"]) == (tr.x_m[last_truth], tr.y_m[last_truth])
    (t_api,) = api_poses["targets"]
    errors = t_api["errors"]
    assert len(errors) >= 10 and truth_drawn["points"] > 0, (len(errors), truth_drawn)
    for t, e in errors:
        want = rec.truth_at(target, t)
        assert math.isclose(e, math.hypot(by_t[t].x_m - want[0], by_t[t].y_m - want[1]), rel_tol=1e-9, abs_tol=1e-9)
    assert truth_drawn["caption"].startswith(f"{target}: error now {errors[-1][1]:.2f} m"), truth_drawn
    # the JSON API says the same
    assert (t_api["t_s"], t_api["x_m"], t_api["y_m"]) == (last.t_s, last.x_m, last.y_m)
    assert api_site == site_json(site, Keys(site.site_id))
    assert {s["service"]: s["alive"] for s in health["services"]} == {
        "classifier": True, "dashboard": True, "ingest": True, "localizer": True}
    assert health["bus_connected"] and health["rejected_by_reason"] == {}
    print(f"{len(poses)} poses published, {len(seen)} distinct marker positions read from the page; "
          f"last pose ({last.x_m:.2f}, {last.y_m:.2f}) m, NLOS {list(last.anchors_nlos)}")
    shutil.copy(shot, tmp_path / "dashboard.png")


@pytest.mark.integration
def test_dashboard_refuses_a_taken_port(router):  # noqa: F811 - fixture
    """A port already in use is a clear error (exit 2), not a hang."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = start_cli(["dashboard", "--site", str(bundled("site")), "--connect", router,
                          "--http-port", str(port), "--log-format", "text"], name="dashboard")
        try:
            rc = proc.wait(60)
        finally:
            stop_service(proc)
    assert rc == 2, service_output(proc)
    assert f"cannot serve on http://127.0.0.1:{port}/" in service_output(proc)


@pytest.mark.integration
def test_map_draws_the_sites_rooms_in_chromium(router, tmp_path):  # noqa: F811 - fixture
    """A site with rooms and floors (the ESPresense fixture: three rooms on the ground floor, one upstairs):
    the page draws each room as a named polygon and shows one floor plan at a time: the other floor's rooms
    hidden, its nodes and targets faded, a target's room and floor in the table."""
    require_tool("chromium", CHROMIUM)
    from playwright.sync_api import sync_playwright

    from blepos.tools.datasets import cli as datasets_cli

    site_path = tmp_path / "site.json"
    assert datasets_cli.main(["espresense", str(Path(__file__).parent / "data" / "espresense_config.yaml"),
                              "--out", str(site_path)]) == 0
    site = load_site(site_path)
    port = free_port()
    dash = start_cli(["dashboard", "--site", str(site_path), "--connect", router, "--http-port", str(port),
                      "--log-format", "text", "--stats-interval-s", "0"], name="dashboard")
    try:
        with zenoh.open(client_config(router)) as session, sync_playwright() as pw:
            wait_alive(session, Keys(site.site_id), "dashboard", proc=dash)
            ctx = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                        headless=True, args=CHROMIUM_ARGS)
            try:
                page = ctx.new_page()
                page.goto(f"http://127.0.0.1:{port}/")
                page.wait_for_function("() => window.bleposDashboard.site !== null", timeout=30_000)
                rooms = page.evaluate("() => [...document.querySelectorAll('#layer-rooms polygon')]"
                                      ".map(p => [p.querySelector('title').textContent, p.getAttribute('points')])")
                shown = ("() => ({rooms: [...document.querySelectorAll('#layer-rooms polygon')].filter("
                         "p => getComputedStyle(p).display !== 'none').map(p => p.querySelector('title').textContent),"
                         " faded: [...document.querySelectorAll('#layer-anchors g.other-floor')].map(g => g.dataset.anchor),"
                         " targets: [...document.querySelectorAll('#layer-targets g.other-floor')].map(g => g.dataset.target),"
                         " where: [...document.querySelectorAll('#targets td.where')].map(td => td.textContent)})")
                options = page.evaluate("() => [...document.querySelectorAll('#floor option')].map(o => o.value)")
                pose = _pose("watch:ann", 5.0, 5.0, 5.0).model_copy(update={"floor": "upstairs", "room": "Bedroom"})
                session.put(pose.key_expr(Keys(site.site_id)), codec.encode(pose), encoding=codec.ENCODING_MSGPACK)
                page.wait_for_function("() => document.querySelectorAll('#targets td.where').length > 0",
                                       timeout=30_000)
                ground = page.evaluate(shown)
                page.select_option("#floor", "upstairs")
                upstairs = page.evaluate(shown)
            finally:
                ctx.close()
    finally:
        stop_service(dash)
    assert options == ["ground", "upstairs"]
    assert ground["rooms"] == ["Kitchen", "Hall", "Living Room"] and ground["faded"] == ["bedroom"]
    assert ground["targets"] == ["watch:ann"] and ground["where"] == ["Bedroom, upstairs"]
    # the hall node is at z = 2.0 m, on the ground floor (upstairs starts at 2.7 m)
    assert upstairs["rooms"] == ["Bedroom"] and upstairs["targets"] == []
    assert sorted(upstairs["faded"]) == ["hall", "kitchen", "living_room", "porch"]
    assert [name for name, _ in rooms] == [r.name for r in site.rooms]
    for (_, pts), r in zip(rooms, site.rooms):
        assert [tuple(map(float, p.split(","))) for p in pts.split()] == list(r.points)


_LAYOUT_JS = """() => {
  const r = (e) => e.getBoundingClientRect();
  const h1 = document.querySelector('header h1');
  const plot = document.getElementById('error-plot');
  const label = plot.querySelector('.plot-label'), line = plot.querySelector('.error-line');
  const ctm = plot.getScreenCTM();
  return {
    conn: document.getElementById('conn').textContent,
    anchors: document.querySelectorAll('#layer-anchors g.anchor').length,
    targets: document.querySelector('#targets tbody').textContent,
    services: document.querySelector('#services tbody').textContent,
    h1Height: r(h1).height, h1LineHeight: parseFloat(getComputedStyle(h1).lineHeight),
    mapTop: r(document.getElementById('map')).top,
    overflowX: document.querySelector('header').scrollWidth - document.querySelector('header').clientWidth,
    model: document.getElementById('model').textContent,
    classifier: Object.fromEntries([...document.querySelectorAll('#targets tbody tr[data-target]')]
      .map(tr => [tr.dataset.target, (tr.querySelector('td.classifier') || tr.children[6]).textContent])),
    plotPoints: +(plot.dataset.points || 0),
    plot: plot.hidden || !label ? null : {svg: r(plot), label: r(label), line: r(line), scale: [ctm.a, ctm.d]},
  };
}"""


@pytest.mark.integration
def test_map_before_and_after_the_first_poses_in_chromium(router, tmp_path):  # noqa: F811 - fixture
    """Right after the page loads the site is drawn and the page says it waits for poses (no "connecting",
    no empty tables); a model badge does not wrap the title or move the map; the targets table says whether
    a pose's filter uses the classifier instead of "unclassified"; the error plot's axis label is upright,
    inside the plot and above the error line; what a localizer's self-calibration learned is shown. The bundled
    flat's long name in a 1000 px window."""
    require_tool("chromium", CHROMIUM)
    from playwright.sync_api import sync_playwright

    from blepos.runtime.classifier import model_info
    from blepos.wire.schemas import SelfCalEstimate, TruthPosition

    site = load_site(bundled("site"))
    keys = Keys(site.site_id)
    info = model_info(LosModel.load(bundled("model")))
    port = free_port()
    dash = start_cli(["dashboard", "--site", str(bundled("site")), "--connect", router, "--http-port", str(port),
                      "--log-format", "text", "--stats-interval-s", "0"], name="dashboard")
    try:
        with zenoh.open(client_config(router)) as session, sync_playwright() as pw:
            wait_alive(session, keys, "dashboard", proc=dash)
            ctx = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                        headless=True, args=CHROMIUM_ARGS,
                                                        viewport={"width": 1000, "height": 700})
            try:
                page = ctx.new_page()
                page.goto(f"http://127.0.0.1:{port}/", wait_until="load")
                first = page.evaluate(_LAYOUT_JS)
                session.put(keys.model(), codec.encode(info), encoding=codec.ENCODING_MSGPACK)
                sc = SelfCalEstimate(instance_id="loc-1", t_s=1000.0, spec="PFL+per-anchor+walls+selfcal+tuned",
                                     offset_db=14.0, offset_sd_db=1.0, gamma=2.5, gamma_delta=0.78,
                                     anchor_ids=site.anchor_ids(), gains_db=(0.0,) * len(site.anchors),
                                     epoch_offset_sd_db=2.0, epochs=716)
                specs = {"tag": ("PFL+radio-map+walls+tuned", "unclassified"),  # the demo's spec: no classifier
                         "tag-c": ("PFL-C", info.model_version), "tag-f": ("PFL-C", "unclassified")}
                for k in range(20):
                    t = 1000.0 + k
                    truth = TruthPosition(target_id="tag", t_s=t, x_m=2.0 + 0.1 * k, y_m=2.0)
                    session.put(truth.key_expr(keys), codec.encode(truth), encoding=codec.ENCODING_MSGPACK)
                    for target, (spec, version) in specs.items():
                        pose = _pose(target, t, 2.0 + 0.1 * k, 2.5 + 0.4 * (k % 3)).model_copy(
                            update={"spec": spec, "classifier_version": version})
                        session.put(pose.key_expr(keys), codec.encode(pose), encoding=codec.ENCODING_MSGPACK)
                    session.put(keys.selfcal("loc-1"), codec.encode(sc), encoding=codec.ENCODING_MSGPACK)
                    time.sleep(0.1)  # the dashboard keeps the latest pose per key: one epoch at a time
                page.wait_for_function(
                    "v => document.getElementById('model').textContent.includes(v)"
                    " && document.querySelectorAll('#targets tbody tr[data-target]').length === 3"
                    " && +(document.getElementById('error-plot').dataset.points || 0) >= 15"
                    " && document.getElementById('selfcal').textContent.includes('+14.0 dB')",
                    arg=info.model_version, timeout=30_000)
                after = page.evaluate(_LAYOUT_JS)
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "dashboard-narrow.png"))
            finally:
                ctx.close()
    finally:
        assert stop_service(dash) == 0, service_output(dash)[-3000:]
    # at first paint: the site, and words instead of blanks
    assert first["anchors"] == len(site.anchors), first
    assert first["conn"] == "waiting for poses" and first["targets"] == "waiting for poses", first
    assert first["services"] != "", first
    # one-line title before and after the badge; the map stays where it was; nothing sticks out of the header
    for view in (first, after):
        assert view["h1Height"] < 1.5 * view["h1LineHeight"], view
        assert view["overflowX"] <= 0, view
    assert after["h1Height"] == first["h1Height"] and after["mapTop"] == first["mapTop"], (first, after)
    assert info.model_version in after["model"] and after["conn"] == "live"
    # what filtered each pose, never a bare "unclassified" beside a loaded model
    assert after["classifier"] == {"tag": "not in this filter", "tag-c": info.model_version,
                                   "tag-f": "fallback: no p(LOS) in time"}, after["classifier"]
    # the error plot: text not stretched, its label inside the plot, the line below the label
    plot = after["plot"]
    assert plot is not None and after["plotPoints"] >= 15, after
    assert math.isclose(plot["scale"][0], plot["scale"][1], rel_tol=1e-6), plot["scale"]
    svg, label, line = plot["svg"], plot["label"], plot["line"]
    assert svg["top"] <= label["top"] and label["bottom"] <= svg["bottom"] and svg["left"] <= label["left"], plot
    assert line["top"] >= label["bottom"] - 0.5 and line["bottom"] <= svg["bottom"], plot
