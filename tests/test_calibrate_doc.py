"""docs/calibrate.md, followed as written: the lines of its "Try it without hardware" block, taken from the
page and run in order in an empty folder (`blepos sim` twice, a router, `blepos record`, `blepos replay
--speed 0`, `blepos mark`, stopping the recorder, `blepos train`, `blepos eval` with and without the model,
stopping the router), then step 5: the services with the trained model give poses of the second walk.

The only things the test adds to the page's lines: the router listens on a free port and every command that
talks to the bus gets ``--connect`` to it; before a line that needs the previous one's work done (replay
after the recorder's "recording" line, stopping the recorder once it holds the whole walk) the test waits
for it, as a person reading the output would."""

from __future__ import annotations

import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
from tool_helpers import port_open
from zenoh_helpers import BusRecorder, client_config, free_port, router, service_output, start_cli, stop_service  # noqa: F401
from zenoh_helpers import wait_alive, wait_for, wait_settled

from blepos.engine.model import Model
from blepos.wire.keys import Keys
from blepos.wire.recording import read_recording
from blepos.wire.site import load_site

DOC = (Path(__file__).resolve().parents[1] / "docs" / "calibrate.md").read_text()
BUS_TOOLS = {"record", "replay", "mark"}  # the commands of the block that connect to the router


def doc_lines() -> list[str]:
    """The shell lines of the "Try it without hardware" block, as on the page."""
    section = DOC[DOC.index("## Try it without hardware"):]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [ln for ln in block.splitlines() if ln.strip()]


def _run(args, timeout=600):
    r = subprocess.run([sys.executable, "-m", "blepos.tools.cli", *args], capture_output=True, text=True,
                       timeout=timeout, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, f"blepos {' '.join(args)}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def test_the_block_is_what_the_issue_asks_for():
    """sim --scenario realistic, replay --speed 0, record, mark, train and eval, in a copy-paste block."""
    cmds = [shlex.split(ln, comments=True) for ln in doc_lines()]
    names = [c[1] if c[0] == "blepos" else c[0] for c in cmds]
    assert names == ["sim", "sim", "router", "record", "replay", "mark", "kill", "train", "eval", "eval", "kill"]
    assert all("--scenario" in c and "realistic" in c for c in cmds[:2])
    assert "--speed" in cmds[4] and cmds[4][cmds[4].index("--speed") + 1] == "0"


@pytest.mark.integration
def test_the_calibration_procedure_as_written(router, tmp_path, monkeypatch):  # noqa: F811 - fixture
    monkeypatch.chdir(tmp_path)
    doc_router = f"tcp/127.0.0.1:{free_port()}"
    jobs: list[subprocess.Popen] = []  # the block's background jobs: %1, %2, ...
    outputs: list[str] = []  # what each foreground line printed
    try:
        for line in doc_lines():
            args = shlex.split(line, comments=True)
            if args[0] == "kill":
                job = jobs[int(args[1].lstrip("%")) - 1]
                if job.args[3] == "record":  # stop it once it holds the whole walk (it counts every 5 s)
                    n_walk = len(read_recording(tmp_path / "walk" / "track.jsonl.gz").scans)
                    wait_for(lambda: any(int(n) >= n_walk for n in re.findall(r"(\d+) scans", service_output(job))),
                             30)
                assert stop_service(job) == 0, service_output(job)[-3000:]
                continue
            assert args[0] == "blepos", line
            background = args[-1] == "&"
            args = args[1:-1] if background else args[1:]
            if args[0] == "router":
                args += ["--listen", doc_router, "--log-format", "text"]
            elif args[0] in BUS_TOOLS:
                args += ["--connect", doc_router]
            if background:
                proc = start_cli(args, name=args[0])
                jobs.append(proc)
                ready = {"router": lambda: port_open(int(doc_router.rsplit(":", 1)[1])),
                         "record": lambda: "recording" in service_output(proc)}[args[0]]
                assert wait_for(lambda: ready() or proc.poll() is not None, 60) and proc.poll() is None, \
                    service_output(proc)[-3000:]
            else:
                r = _run(args)
                outputs.append(r.stdout + r.stderr)
    finally:
        for job in jobs:
            stop_service(job)
    recorder = service_output(jobs[1])

    # record, replay, mark: the walk and the mark in the recording
    walked = read_recording(tmp_path / "walk" / "track.jsonl.gz")
    site_path = tmp_path / "walk" / "site.json"
    site = load_site(site_path)
    assert load_site(tmp_path / "test_walk" / "site.json") == site  # the same building
    rec = read_recording(tmp_path / "calib.jsonl.gz")
    assert rec.header.site_id == site.site_id
    assert sorted(s.t_s for s in rec.scans) == sorted(s.t_s for s in walked.scans), recorder[-2000:]
    assert set(rec.truth) == {"phone", "marker"}, recorder[-2000:]
    # replay publishes the truth over the scans' span (with the line either side of it)
    t = walked.truth["phone"].t_s
    lo = np.searchsorted(t, walked.scans[0].t_s, "right") - 1
    hi = np.searchsorted(t, max(s.t_s for s in walked.scans), "left") + 1
    np.testing.assert_array_equal(rec.truth["phone"].t_s, t[lo:hi])
    assert (rec.truth["marker"].x_m[0], rec.truth["marker"].y_m[0]) == (1.5, 2.5)
    assert f"wrote calib.jsonl.gz: {len(walked.scans)} scans" in recorder and "rejected" not in recorder, \
        recorder[-2000:]
    assert f"{len(walked.scans)} scans" in DOC[DOC.index("## Try it without hardware"):]  # the count the page gives

    # train: a model file whose spec it reports
    train_out, eval_model, eval_default = outputs[-3:]
    spec = Model.load(tmp_path / "model.npz").spec
    assert f"wrote model.npz (spec {spec}" in train_out, train_out[-2000:]
    # eval: with the model its spec, without it the default; both with the baselines
    assert re.search(rf"^{re.escape(spec)}\s+RMSE [\d.]+ ", eval_model, re.M), eval_model[-2000:]
    assert "default spec" in eval_default and "multilateration" in eval_default, eval_default[-2000:]

    # 5. the services with the model: poses of the second walk
    keys = Keys(site.site_id)
    common = ["--site", str(site_path), "--connect", router, "--log-format", "text", "--stats-interval-s", "0"]
    procs = [start_cli(["ingest", *common], name="ingest"),
             start_cli(["localizer", *common, "--model", str(tmp_path / "model.npz")], name="localizer")]
    try:
        with zenoh.open(client_config(router)) as session:
            bus = BusRecorder(session, keys)
            for name, p in zip(("ingest", "localizer"), procs):
                wait_alive(session, keys, name, proc=p)
            _run(["replay", str(tmp_path / "test_walk" / "track.jsonl.gz"), "--speed", "0", "--connect", router])
            settled, counts = wait_settled(bus.counts, lambda c: c[2] >= c[0] > 0, quiet_s=1.5, timeout=60)
            poses, obs = bus.poses(), bus.obs()
            bus.close()
    finally:
        codes = [stop_service(p) for p in procs]
    assert settled and codes == [0, 0], (counts, [service_output(p)[-2000:] for p in procs])
    assert len(poses) == len(obs) > 100, (len(poses), len(obs))
    assert {p.spec for p in poses} == {spec}, {p.spec for p in poses}  # the model's filter
    truth = read_recording(tmp_path / "test_walk" / "track.jsonl.gz")
    err = [math.dist((p.x_m, p.y_m), truth.truth_at(p.target_id, p.t_s)) for p in poses]
    rmse = math.sqrt(sum(e * e for e in err) / len(err))
    print(f"\ncalibration: {len(rec.scans)} scans; spec {spec}; test walk: {len(poses)} poses, RMSE {rmse:.2f} m")
    assert rmse < 10.0, rmse  # the simulated office is 40 m long: a filter that works stays within metres
