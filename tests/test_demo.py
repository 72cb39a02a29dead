"""`blepos demo`, the README's first command, as a user runs it: the whole system on this machine, the
live map (headless Chromium) with the truth and the estimate, the summary, no temporary folder left;
and `--loop`, whose passes are restamped so that the filter keeps going."""

from __future__ import annotations

import dataclasses
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from test_dashboard import CHROMIUM, CHROMIUM_ARGS
from test_pipeline_integration import _group_left, _stop_demo
from tool_helpers import require_tool
from zenoh_helpers import free_port, service_output, start_cli, wait_for

from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.runtime.offline import ingest_offline
from blepos.wire.recording import RecordingWriter, read_recording
from blepos.wire.site import load_site

_PAGE_JS = """() => {
  const m = document.querySelector('#layer-targets g.target .marker');
  const t = document.querySelector('#layer-targets g.target .truth');
  const plot = document.getElementById('error-plot');
  return {marker: m ? [+m.dataset.xM, +m.dataset.yM] : null,
          truth: t && t.getAttribute('visibility') === 'visible' ? [+t.dataset.xM, +t.dataset.yM] : null,
          errorPoints: +(plot.dataset.points || 0), caption: document.getElementById('error-caption').textContent};
}"""


@pytest.mark.integration
def test_demo_command_shows_the_map_with_truth_and_estimate(tmp_path):
    """`blepos demo --speed 20` prints the map's URL; the page shows the estimate, the truth (a cross) and
    the error plot while the demo runs; the demo exits 0 with no lost message and RMSE <= 1.5 m (the
    offline evaluator gives 1.38 +/- 0.01 m over seeds with the bundled model's spec, chosen by `blepos
    train`'s cross-validation on the calibration set alone) and removes its log folder."""
    require_tool("chromium", CHROMIUM)
    from playwright.sync_api import sync_playwright

    from blepos.engine.model import Model

    port = free_port()
    proc = start_cli(["demo", "--speed", "20", "--dashboard-port", str(port)], name="demo", new_session=True)
    seen = []
    try:
        assert wait_for(lambda: "live map: http" in service_output(proc) or proc.poll() is not None, 120), \
            service_output(proc)
        url = re.search(r"live map: (http://\S+)", service_output(proc)).group(1)
        assert url == f"http://127.0.0.1:{port}/"
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                        headless=True, args=CHROMIUM_ARGS)
            try:
                page = ctx.new_page()
                page.goto(url)

                def shown():
                    s = page.evaluate(_PAGE_JS)
                    seen.append(s)
                    return s["marker"] is not None and s["truth"] is not None and s["errorPoints"] > 5

                assert wait_for(shown, 60), seen[-1:]
            finally:
                ctx.close()
        proc.wait(240)
    finally:
        _stop_demo(proc)
        orphans = _group_left(proc.pid)
    out = service_output(proc)
    assert proc.returncode == 0, out[-4000:]
    assert "messages lost: 0" in out and "did not stop cleanly" not in out, out[-4000:]
    assert not orphans, f"the demo left processes behind\n{out[-4000:]}"
    assert f"filter: {Model.load(bundled('model')).spec}" in out, out[-4000:]
    rmse = float(re.search(r"RMSE against ground truth: ([0-9.]+) m", out).group(1))
    assert rmse <= 1.5, out[-4000:]
    log_dir = Path(re.search(r"service logs in (\S+)", out).group(1))
    assert not log_dir.exists(), f"{log_dir} left behind"
    assert seen[-1]["caption"].startswith("tag: error now "), seen[-1]
    print("\n" + out[out.find("summary"):])


@pytest.mark.integration
def test_demo_loop_restamps_each_pass(tmp_path):
    """`blepos demo --loop` on a 20 s slice at 10x: the passes follow each other in data time, so the
    localizer filters every one (before, from the second pass on every epoch was skipped as too old).
    Stopped with Ctrl-C after several passes, it prints the summary: every obs became a pose, no error
    report, and the errors are measured against the truth of the same pass."""
    rec = read_recording(bundled("robot"))
    t0 = rec.scans[0].t_s
    part = dataclasses.replace(rec, scans=[s for s in rec.scans if s.t_s - t0 <= 20.0])
    path = tmp_path / "slice.jsonl.gz"
    with RecordingWriter(path, site_id=rec.header.site_id, description="20 s of the bundled robot track") as w:
        for target, tr in rec.truth.items():
            for t, x, y in zip(tr.t_s, tr.x_m, tr.y_m):
                if t - t0 <= 25.0:
                    w.write_truth(target, float(t), float(x), float(y))
        for s in part.scans:
            w.write_scan(s)
    site = load_site(bundled("site"))
    one_pass, _ = ingest_offline(read_recording(path), site, Keys(site.site_id))
    proc = start_cli(["demo", "--loop", "--speed", "10", "--no-dashboard", "--recording", str(path),
                      "--site", str(bundled("site")), "--model", str(bundled("model"))], name="demo",
                     new_session=True)
    try:
        assert wait_for(lambda: "services alive" in service_output(proc) or proc.poll() is not None, 120), \
            service_output(proc)
        time.sleep(9.0)  # about four passes of 2 s each
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    except subprocess.TimeoutExpired:
        pass
    finally:
        _stop_demo(proc)
        orphans = _group_left(proc.pid)
    out = service_output(proc)
    assert proc.returncode == 0 and not orphans, out[-4000:]
    passes = int(re.search(r"stopping after (\d+) full pass", out).group(1))
    m = re.search(r"obs (\d+), los (\d+), poses (\d+)[^;]*; error reports (\d+)", out)
    n_obs, n_los, n_poses, n_err = map(int, m.groups())
    assert passes >= 2, out[-3000:]
    assert n_poses == n_obs and n_err == 0 and "messages lost: 0" in out, out[-3000:]
    assert n_poses >= passes * len(one_pass) * 0.8, (passes, n_poses, len(one_pass))
    rmse = float(re.search(r"RMSE against ground truth: ([0-9.]+) m", out).group(1))
    assert rmse <= 3.0, out[-3000:]


def test_summary_explains_or_drops_the_classifier_count():
    """The summary's count of poses filtered without the classifier means something only for a spec that
    uses it (PFG-C, PFL-C): there it says what it counts; for a plain spec (the bundled model's) it is
    left out and the filter line says that the filter has no classifier."""
    import io

    from blepos.tools.demo import print_summary

    base = {"scans_published": 10, "scans_in_recording": 10, "obs": 5, "los": 5, "poses": 5, "errors": 0,
            "unclassified_poses": 5, "rmse_m": 1.0, "latency_ms_p50": 1.0, "latency_ms_p99": 2.0, "lost": 0,
            "exit_codes": {}}
    out = io.StringIO()
    print_summary({**base, "spec": "PFL+radio-map+walls+tuned"}, out)
    text = out.getvalue()
    assert "without the classifier" not in text and "poses 5; error reports 0" in text, text
    assert "filter: PFL+radio-map+walls+tuned (a filter without the LOS/NLOS classifier)" in text, text
    out = io.StringIO()
    print_summary({**base, "spec": "PFL-C+tuned", "unclassified_poses": 2}, out)
    text = out.getvalue()
    assert "poses 5 (2 filtered without the classifier's p(LOS): its los came too late)" in text, text
    assert "filter: PFL-C+tuned\n" in text, text


def test_stages_split_the_latency_at_obs_los_and_pose():
    """`blepos demo --stages`: each stage's latency from the same scan as the pose's (the last one published at
    or before the epoch's t_s), from what the collector kept, bundles taken apart."""
    import io

    import numpy as np

    from blepos.runtime.bundles import plan_puts
    from blepos.runtime.messages import Outgoing
    from blepos.tools.demo import Collector, print_summary, stage_latencies
    from blepos.wire import codec
    from blepos.wire.schemas import DistanceGrid, LosObservations, ObsReading, Observations, PoseEstimate

    keys = Keys("lab")
    col = Collector(stages=True)
    published = [(100.0 + k, 1000.0 + k) for k in range(10)]  # scan k at data time 100 + k, wall 1000 + k
    grid = DistanceGrid(start_m=0.0, stop_m=10.0, n=5)
    for k in range(10):
        obs = Observations(target_id="t", t_s=100.0 + k, source_ids=("t",),
                           readings=(ObsReading(anchor_id="a", rssi_dbm=-70.0, count=1, range_m=2.0),))
        los = LosObservations.from_observations(obs, np.ones((1, grid.n)), grid, "v1")
        for kind, msg, dt in (("obs", obs, 0.010), ("los", los, 0.030)):
            for key, payload, _ in plan_puts([Outgoing(msg.key_expr(keys), msg)], keys, kind, 256):
                col.raw[kind].append((1000.0 + k + dt, key, payload if isinstance(payload, bytes) else codec.encode(payload)))
        pose = PoseEstimate(target_id="t", t_s=100.0 + k, x_m=1.0, y_m=1.0, cov_xy_m2=((1.0, 0.0), (0.0, 1.0)),
                            n_eff=10.0, classifier_version="v1", spec="PFG-C", latency_ms=2.0)
        col.poses.append((1000.0 + k + 0.045, pose))
    st = stage_latencies(col, published)
    for name, ms in (("scan -> obs", 10.0), ("scan -> los", 30.0), ("scan -> pose", 45.0), ("obs -> los", 20.0),
                     ("los -> pose", 15.0), ("localizer wait", 2.0)):
        assert st[name]["p50"] == pytest.approx(ms, abs=1e-6) and st[name]["p99"] == pytest.approx(ms, abs=1e-6), name
    out = io.StringIO()
    print_summary({"scans_published": 10, "scans_in_recording": 10, "obs": 10, "los": 10, "poses": 10, "errors": 0,
                   "unclassified_poses": 0, "rmse_m": 1.0, "latency_ms_p50": 45.0, "latency_ms_p99": 45.0, "lost": 0,
                   "exit_codes": {}, "spec": "PFG-C", "stages_ms": st}, out)
    assert "scan -> obs     p50    10.0 ms, p99    10.0 ms" in out.getvalue(), out.getvalue()
