"""docs/calibrate.md, followed end to end with the commands it gives: a router, `blepos record`, a walk
whose truth reaches the bus (a simulated walk through `blepos replay`, which publishes its truth as the
marks would, and one `blepos mark`), `blepos train` on the recording, then the services with the model
give poses of a second walk. The simulated office (blepos.tools.sim, realistic radio) stands in for the
user's building; `--specs` and `--no-classifier` keep the training short."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from zenoh_helpers import BusRecorder, client_config, router, service_output, start_cli, stop_service  # noqa: F401
from zenoh_helpers import wait_alive, wait_for, wait_settled

from blepos.wire.keys import Keys
from blepos.engine.model import Model
from blepos.wire.recording import read_recording
from blepos.wire.site import load_site

SPECS = "PFL+per-anchor+relative+tuned,PFL+wall-loss+tuned"


def _run(args, timeout=600):
    r = subprocess.run([sys.executable, "-m", "blepos.tools.cli", *args], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"blepos {' '.join(args)}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.integration
def test_the_calibration_procedure_as_written(router, tmp_path):  # noqa: F811 - fixture
    walk, test_walk = tmp_path / "walk", tmp_path / "test_walk"
    _run(["sim", "--out", str(walk), "--scenario", "realistic", "--length", "25", "--beacons", "10", "--seed", "3"])
    _run(["sim", "--out", str(test_walk), "--scenario", "realistic", "--length", "25", "--beacons", "10",
          "--seed", "4", "--route-seed", "5"])
    site_path = walk / "site.json"
    site = load_site(site_path)
    assert load_site(test_walk / "site.json") == site  # the same building
    keys = Keys(site.site_id)
    calib = tmp_path / "calib.jsonl.gz"
    conn = ["--connect", router]

    # 1. the recorder
    rec_proc = start_cli(["record", "--site", str(site_path), "--out", str(calib), *conn], name="record")
    try:
        assert wait_for(lambda: "recording" in service_output(rec_proc) or rec_proc.poll() is not None, 60), \
            service_output(rec_proc)
        # 2. the walk: its scans and truth on the bus, and one mark of another target
        _run(["replay", str(walk / "track.jsonl.gz"), "--speed", "0", *conn])
        _run(["mark", "1.5,2.5", "--target", "marker", "--site", str(site_path), *conn])
        walked = read_recording(walk / "track.jsonl.gz")

        def recorded() -> bool:
            m = re.findall(r"(\d+) scans .* (\d+) truth positions", service_output(rec_proc))
            return bool(m) and int(m[-1][0]) >= len(walked.scans)

        wait_for(recorded, 30)
        rec_proc.send_signal(signal.SIGINT)
        assert rec_proc.wait(30) == 0, service_output(rec_proc)
    finally:
        stop_service(rec_proc)
    out = service_output(rec_proc)
    rec = read_recording(calib)
    assert rec.header.site_id == site.site_id
    assert sorted(s.t_s for s in rec.scans) == sorted(s.t_s for s in walked.scans), out[-2000:]
    assert set(rec.truth) == {"phone", "marker"}, out[-2000:]
    # replay publishes the truth over the scans' span (with the line either side of it)
    t = walked.truth["phone"].t_s
    lo = np.searchsorted(t, walked.scans[0].t_s, "right") - 1
    hi = np.searchsorted(t, max(s.t_s for s in walked.scans), "left") + 1
    np.testing.assert_array_equal(rec.truth["phone"].t_s, t[lo:hi])
    assert (rec.truth["marker"].x_m[0], rec.truth["marker"].y_m[0]) == (1.5, 2.5)
    assert f"wrote {calib}: {len(walked.scans)} scans" in out and "rejected" not in out, out[-2000:]

    # 3. train
    model_path = tmp_path / "model.npz"
    r = _run(["train", "--data", str(calib), "--site", str(site_path), "--out", str(model_path), "--specs", SPECS,
              "--no-classifier"])
    spec = Model.load(model_path).spec
    assert spec in SPECS.split(",") and f"wrote {model_path} (spec {spec}" in r.stdout, r.stdout[-2000:]

    # 5. the services with the model: poses of the second walk
    common = ["--site", str(site_path), *conn, "--log-format", "text", "--stats-interval-s", "0"]
    procs = [start_cli(["ingest", *common], name="ingest"),
             start_cli(["localizer", *common, "--model", str(model_path)], name="localizer")]
    try:
        with zenoh.open(client_config(router)) as session:
            bus = BusRecorder(session, keys)
            for name, p in zip(("ingest", "localizer"), procs):
                wait_alive(session, keys, name, proc=p)
            _run(["replay", str(test_walk / "track.jsonl.gz"), "--speed", "0", *conn])
            settled, counts = wait_settled(bus.counts, lambda c: c[2] >= c[0] > 0, quiet_s=1.5, timeout=60)
            poses, obs = bus.poses(), bus.obs()
            bus.close()
    finally:
        codes = [stop_service(p) for p in procs]
    assert settled and codes == [0, 0], (counts, [service_output(p)[-2000:] for p in procs])
    assert len(poses) == len(obs) > 100, (len(poses), len(obs))
    assert {p.spec for p in poses} == {spec}, {p.spec for p in poses}  # the model's filter
    truth = read_recording(test_walk / "track.jsonl.gz")
    err = [math.dist((p.x_m, p.y_m), truth.truth_at(p.target_id, p.t_s)) for p in poses]
    rmse = math.sqrt(sum(e * e for e in err) / len(err))
    print(f"\ncalibration: {len(rec.scans)} scans; spec {spec}; test walk: {len(poses)} poses, RMSE {rmse:.2f} m")
    assert rmse < 10.0, rmse  # the simulated office is 40 m long: a filter that works stays within metres
