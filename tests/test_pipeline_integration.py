"""The whole pipeline as real processes behind a real Zenoh router on 127.0.0.1.

`blepos router`, `blepos ingest`, `blepos classifier` and `blepos localizer`
run as subprocesses started exactly as `blepos demo` starts them; the test's
own client session replays the bundled Kolakowski robot recording and records
obs, los, poses and error reports. References are the offline pipeline
(blepos.tools.eval: the same handlers without Zenoh, as `blepos eval` runs
them) and the recording's ground truth.

Ingest windows use data time, so the obs do not depend on the replay speed:
a live run must produce exactly the offline obs. Waiting is by polling counts
until they stop changing (with an upper bound), never by fixed sleeps, and
nothing here asserts on wall time.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from zenoh_helpers import BusRecorder, Pipeline, client_config, service_output, start_cli, wait_for, wait_settled

from blepos.wire import codec
from blepos.runtime import offline as offline_handlers
from blepos.tools import eval as pipeline
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.engine.model import LosModel
from blepos.wire.recording import read_recording
from blepos.tools.replay import replay
from blepos.wire.schemas import UNCLASSIFIED, ScanReading, ScanReport
from blepos.wire.site import load_site

pytestmark = pytest.mark.integration

SPEC = "PFG-C"  # the paper's classified filter: the live-versus-offline checks exercise the los path
N_SEEDS = 5
SETTLE_TIMEOUT_S = 120.0
PHASE_TIMEOUT_S = 90.0


@pytest.fixture(scope="module")
def bundle():
    return read_recording(bundled("robot")), load_site(bundled("site")), LosModel.load(bundled("model"))


@pytest.fixture(scope="module")
def offline(bundle):
    """What `blepos eval` computes for the bundled robot recording: its obs, and the RMSE of
    SPEC for seeds 0..N_SEEDS-1 (p_los from the model, as the live localizer takes it)."""
    rec, site, model = bundle
    keys = Keys(site.site_id)
    obs, rejected = offline_handlers.ingest_offline(rec, site, keys)
    los = offline_handlers.annotate_offline(obs, model, site, keys)
    rmse = [pipeline.score(offline_handlers.localize_offline(los, site, keys, SPEC, seed, p_los=float(model.p_los)),
                           rec)["rmse_m"] for seed in range(N_SEEDS)]
    return {"obs": obs, "rejected": rejected, "rmse": np.asarray(rmse)}


def _obs_key(o):
    """What identifies an ingest window: target, end time, and per anchor the readings aggregated."""
    return o.target_id, o.t_s, tuple((r.anchor_id, r.count) for r in o.readings)


def _settle(bus: BusRecorder, pipe: Pipeline, cond, quiet_s: float = 2.0) -> tuple:
    ok, counts = wait_settled(bus.counts, cond, quiet_s=quiet_s, timeout=SETTLE_TIMEOUT_S, check=pipe.check)
    assert ok, f"pipeline did not settle: (obs, los, poses, errors) = {counts}\n{pipe.stats()}\n{pipe.logs()}"
    return counts


def _assert_clean_exit(pipe: Pipeline) -> None:
    assert pipe.exit_codes and all(rc == 0 for rc in pipe.exit_codes.values()), \
        f"exit codes on SIGTERM {pipe.exit_codes}\n{pipe.logs()}"


def _row_starts(rec) -> list[int]:
    """Indices of the scans that start a new time step: splitting a replay there (even with a
    pause, which makes ingest flush) gives the same ingest windows as one continuous replay."""
    return [i for i in range(1, len(rec.scans)) if rec.scans[i].t_s > rec.scans[i - 1].t_s]


# --------------------------------------------------------------------------- a


def test_live_pipeline_matches_offline(bundle, offline):
    """Every obs of the recording arrives, each becomes a los and a classified pose; the live
    RMSE is within the offline seed spread."""
    rec, site, model = bundle
    n_obs = len(offline["obs"])
    with Pipeline(bundled("site"), bundled("model"), SPEC) as pipe:
        with zenoh.open(client_config(pipe.endpoint)) as session:
            bus = BusRecorder(session, pipe.keys)
            pipe.wait_alive(session)
            # 50x (7 s): fast, yet the localizer never lags near its 0.5 s fallback timeout, so
            # every pose must be classified; speed 0 is exercised in the error-stream test
            assert replay(session, pipe.keys, rec, speed=50) == len(rec.scans)
            _settle(bus, pipe, lambda c: c[2] >= n_obs)
            obs, los, poses, errors = bus.obs(), bus.los(), bus.poses(), bus.errors()
            bus.close()
    _assert_clean_exit(pipe)

    assert len(obs) == n_obs
    assert sorted(map(_obs_key, obs)) == sorted(map(_obs_key, offline["obs"]))
    assert len(los) == len(obs) and {m.model_version for m in los} == {model.version}
    assert errors == []
    assert len(poses) == len(obs) and {p.target_id for p in poses} == {"tag"}
    assert len({p.t_s for p in poses}) == len(poses)  # one pose per epoch
    assert {(p.classifier_version, p.spec) for p in poses} == {(model.version, SPEC)}
    live = pipeline.score(poses, rec)["rmse_m"]
    m, sd = float(offline["rmse"].mean()), float(offline["rmse"].std(ddof=1))
    # The filter is random and this recording's RMSE is bimodal over seeds (a run settles near
    # 4.5 m or near 5.5-6.5 m; measured over seeds 0..4: mean 5.00 m, sd 0.55 m; seeds 0..9 all
    # within 4.5-6.5 m). The band mean +/- max(4 sd, 25 % of mean) = 5.0 +/- 2.2 m holds every
    # seed seen, so a correct live run is unlikely to fail it by chance; it catches gross faults
    # (poses off the floor, wrong times or anchors). The equalities above (obs windows, counts,
    # versions) are what pin the live pipeline to the offline one.
    tol = max(4 * sd, 0.25 * m)
    print(f"\noffline {SPEC} RMSE {m:.3f} +/- {sd:.3f} m (sd; seeds {np.round(offline['rmse'], 3)}); "
          f"live {live:.3f} m; {len(obs)} obs, {len(los)} los, {len(poses)} poses")
    assert abs(live - m) <= tol, f"live RMSE {live:.3f} m, offline {m:.3f} +/- {sd:.3f} m (tol {tol:.3f})"


# --------------------------------------------------------------------------- b


def test_classifier_killed_and_restarted(bundle, offline):
    """SIGKILL the classifier mid-run: poses go on, unclassified; restarted, it classifies again;
    every obs still becomes exactly one pose."""
    rec, site, model = bundle
    n_obs = len(offline["obs"])
    starts = _row_starts(rec)
    cut1, cut2 = starts[len(starts) * 3 // 10], starts[len(starts) * 6 // 10]
    parts = [dataclasses.replace(rec, scans=rec.scans[a:b]) for a, b in ((0, cut1), (cut1, cut2), (cut2, None))]
    gates = [threading.Event(), threading.Event()]  # released when the run may go on to part 2 / 3
    abort = threading.Event()
    replayed: list[int] = []
    failure: list[BaseException] = []

    with Pipeline(bundled("site"), bundled("model"), SPEC) as pipe:
        with zenoh.open(client_config(pipe.endpoint)) as session:
            bus = BusRecorder(session, pipe.keys)
            pipe.wait_alive(session)

            def run_replay():
                try:
                    for i, part in enumerate(parts):
                        # a part waits only when the test is not ready yet (slow machine); the
                        # pause makes ingest flush at a time-step boundary, which changes no window
                        if i and not (gates[i - 1].wait(PHASE_TIMEOUT_S) and not abort.is_set()):
                            return
                        replayed.append(replay(session, pipe.keys, part, speed=20, stop=abort))
                except BaseException as exc:  # noqa: BLE001 - reported by the main thread
                    failure.append(exc)

            def n_poses(version):
                return sum(p.classifier_version == version for p in bus.poses())

            def phase(cond, what):
                ok = wait_for(lambda: pipe.check() or cond(), timeout=PHASE_TIMEOUT_S, interval=0.1)
                assert ok, f"timed out waiting for {what}; counts {bus.counts()}\n{pipe.logs()}"

            thread = threading.Thread(target=run_replay, daemon=True)
            thread.start()
            try:
                phase(lambda: n_poses(model.version) >= 50, "classified poses")
                assert pipe.kill("classifier") == -signal.SIGKILL
                gates[0].set()
                phase(lambda: n_poses(UNCLASSIFIED) >= 30, "unclassified poses after the kill")
                n_classified_before = n_poses(model.version)
                pipe.start("classifier")
                pipe.wait_alive(session, ["classifier"])
                gates[1].set()
                phase(lambda: n_poses(model.version) >= n_classified_before + 30, "classified poses after restart")
                thread.join(PHASE_TIMEOUT_S)
                assert not thread.is_alive() and not failure, failure
                _settle(bus, pipe, lambda c: c[2] >= c[0] >= n_obs)
            finally:
                abort.set()
                for g in gates:
                    g.set()
                thread.join(PHASE_TIMEOUT_S)
            obs, los, poses = bus.obs(), bus.los(), bus.poses()
            bus.close()
    _assert_clean_exit(pipe)  # the restarted classifier included; the killed one is in pipe.killed

    assert sum(replayed) == len(rec.scans)
    assert sorted(map(_obs_key, obs)) == sorted(map(_obs_key, offline["obs"]))
    # no obs lost: one pose per obs epoch, none filtered twice
    assert len(poses) == len(obs) == n_obs
    assert sorted(p.t_s for p in poses) == sorted(o.t_s for o in obs)
    versions = Counter((p.classifier_version, p.spec) for p in poses)
    assert set(versions) == {(model.version, SPEC), (UNCLASSIFIED, "PFG")}, versions
    by_t = sorted(poses, key=lambda p: p.t_s)
    unclassified_t = [p.t_s for p in by_t if p.classifier_version == UNCLASSIFIED]
    classified_t = [p.t_s for p in by_t if p.classifier_version == model.version]
    # classified before the kill, unclassified while it was down, classified again after the restart
    assert classified_t[0] < unclassified_t[0] and classified_t[-1] > unclassified_t[-1]
    assert len(los) < len(obs)  # the classifier missed the obs published while it was down
    print(f"\n{len(obs)} obs, {len(los)} los, {len(poses)} poses: {dict(versions)}")


# --------------------------------------------------------------------------- c


def test_bad_scans_are_reported_and_valid_readings_kept(bundle, offline):
    """Malformed and unknown-anchor scans mixed into a full-speed replay: each one an ErrorReport
    with its reason; every valid reading still reaches obs, and every obs a pose."""
    rec, site, model = bundle
    n_obs = len(offline["obs"])
    assert offline["rejected"] == 0  # the recording itself is clean
    sent_bad: Counter = Counter()

    with Pipeline(bundled("site"), bundled("model"), SPEC) as pipe:
        keys = pipe.keys
        with zenoh.open(client_config(pipe.endpoint)) as session:
            bus = BusRecorder(session, keys)
            pipe.wait_alive(session)

            def inject(scan: ScanReport, _wall: float) -> None:
                k = sent_bad.total()
                if scan.seq % 40 != 0 or scan.source_id != "a1":
                    return
                # not msgpack, and not JSON, on a real gateway's key
                session.put(keys.scan("a1"), b"\xc1\xc1 garbage", encoding=codec.ENCODING_MSGPACK)
                session.put(keys.scan("a2"), b"{not json", encoding=codec.ENCODING_JSON)
                sent_bad["malformed"] += 2
                # a valid scan from a gateway the site does not know, in both encodings
                ghost = ScanReport(source_id="ghost", kind="gateway", t_s=scan.t_s, seq=k, site_id=site.site_id,
                                   readings=(ScanReading(id="tag", rssi_dbm=-60.0),))
                session.put(keys.scan("ghost"), codec.encode(ghost), encoding=codec.ENCODING_MSGPACK)
                session.put(keys.scan("ghost"), json.dumps(ghost.model_dump(mode="json")),
                            encoding=codec.ENCODING_JSON)
                sent_bad["unknown_anchor"] += 2

            # as fast as possible: bad input interleaved with a burst of valid scans
            assert replay(session, keys, rec, speed=0, on_publish=inject) == len(rec.scans)
            n_bad = sent_bad.total()
            _settle(bus, pipe, lambda c: c[3] >= n_bad and c[2] >= n_obs)
            obs, los, poses, errors = bus.obs(), bus.los(), bus.poses(), bus.errors()
            bus.close()
    _assert_clean_exit(pipe)

    assert sent_bad["malformed"] >= 20 and sent_bad["unknown_anchor"] >= 20
    assert all(e.service == "ingest" for e in errors)
    assert Counter(e.reason_code for e in errors) == sent_bad
    assert max(e.count_rejected_total for e in errors) == sent_bad.total()
    assert all(e.source_id == "ghost" for e in errors if e.reason_code == "unknown_anchor")
    # every valid reading of the recording reached obs, in the same windows as offline
    assert sorted(map(_obs_key, obs)) == sorted(map(_obs_key, offline["obs"]))
    assert sum(r.count for o in obs for r in o.readings) == sum(len(s.readings) for s in rec.scans)
    assert len(los) == len(obs) == n_obs
    assert len(poses) == n_obs and sorted(p.t_s for p in poses) == sorted(o.t_s for o in obs)
    # at full speed ingest closes many windows per call: their obs (and the classifier's los)
    # travelled in bundles, and all of them were taken apart again
    assert bus.bundles > 0
    print(f"\n{n_bad} bad scans -> {dict(Counter(e.reason_code for e in errors))}; "
          f"{len(obs)} obs, {len(los)} los, {len(poses)} poses; {bus.bundles} bundles")


# --------------------------------------------------------------------------- d


def _group_left(pgid: int) -> bool:
    """True if a process of group ``pgid`` (the demo's children) is still there; SIGKILLs it then,
    so a failing test leaves nothing behind."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    os.killpg(pgid, signal.SIGKILL)
    return True


def _stop_demo(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)  # the demo stops its services on SIGTERM
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_demo_sigterm_stops_its_services():
    """SIGTERM to `blepos demo` mid-run stops its router and services cleanly (none orphaned)."""
    proc = start_cli(["demo", "--speed", "1", "--keep-logs"], name="demo", new_session=True)
    try:
        assert wait_for(lambda: "services alive" in service_output(proc) or proc.poll() is not None, timeout=120), \
            service_output(proc)
        assert proc.poll() is None, service_output(proc)
    finally:
        _stop_demo(proc)
        orphans = _group_left(proc.pid)
    out = service_output(proc)
    assert not orphans, f"the demo left processes behind after SIGTERM\n{out[-4000:]}"
    assert "interrupted; router and services stopped" in out and "Traceback" not in out, out[-4000:]
    assert proc.returncode == 130, out[-4000:]
    log_dir = Path(re.search(r"service logs in (\S+)", out).group(1))
    for name in ("ingest", "classifier", "localizer"):
        assert "service stopped" in (log_dir / f"{name}.log").read_text(), f"{name}:\n{out}"
    assert "router stopped" in (log_dir / "router.log").read_text(), out
