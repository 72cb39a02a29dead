"""Faults: SIGKILL and restart of each service and of the router during a replay.

The whole pipeline runs as real processes (`blepos router`, ingest,
classifier, localizer, started as `blepos demo` starts them) behind a real
Zenoh router on 127.0.0.1. A client session replays the bundled Kolakowski
robot recording in a loop (each pass shifted in time, so no pass repeats a
(source, seq, t_s) and ingest's de-duplication is not involved). One process
is killed with SIGKILL after poses are flowing and started again; the test
then waits for poses to resume and for every process, the restarted one
included, to stop cleanly on SIGTERM.

What a kill may lose, by design: the samples in flight to the dead process
(Zenoh does not queue for a subscriber that is gone). What it must not do:
stop the pipeline, leave a process hanging, or make any other service exit.
After a localizer restart the filter state is re-initialised (global
localisation over the site bounds, as at first start), not restored: the
first poses after the restart are of a fresh filter. The time from the
restarted process's liveliness token to the next pose is measured,
not asserted (no test asserts on wall time), and printed (`pytest -s`).
"""

from __future__ import annotations

import dataclasses
import signal
import threading
import time

import pytest
import zenoh
from zenoh_helpers import BusRecorder, Pipeline, client_config, start_router, stop_service, wait_for

from blepos.tools.demo import bundled
from blepos.wire.recording import read_recording
from blepos.tools.replay import replay

pytestmark = pytest.mark.integration

PHASE_TIMEOUT_S = 90.0
SPEED = 20.0


def _looping_replay(session, keys, rec, stop: threading.Event, published: list[int]) -> None:
    """Replay ``rec`` again and again until ``stop``, each pass later in data time."""
    span = rec.scans[-1].t_s - rec.scans[0].t_s + 10.0
    k = 0
    while not stop.is_set():
        try:
            published.append(replay(session, keys, rec, speed=SPEED, stop=stop, t_offset_s=k * span))
        except zenoh.ZError:
            time.sleep(0.2)  # the router is down: the next pass tries again
        k += 1


@pytest.mark.parametrize("victim", ["ingest", "localizer", "router"])
def test_killed_process_restarts_and_poses_resume(victim):
    rec = read_recording(bundled("robot"))
    rec = dataclasses.replace(rec, scans=rec.scans[: len(rec.scans) // 2])  # 176 s of data: 9 s a pass
    stop = threading.Event()
    published: list[int] = []
    with Pipeline(bundled("site"), bundled("model")) as pipe:
        with zenoh.open(client_config(pipe.endpoint)) as session:
            bus = BusRecorder(session, pipe.keys)
            pipe.wait_alive(session)
            thread = threading.Thread(target=_looping_replay, args=(session, pipe.keys, rec, stop, published),
                                      daemon=True)
            thread.start()

            def n_poses() -> int:
                return bus.counts()[2]

            def phase(cond, what):
                ok = wait_for(lambda: pipe.check() or cond(), timeout=PHASE_TIMEOUT_S, interval=0.1)
                assert ok, f"timed out waiting for {what}; counts {bus.counts()}\n{pipe.logs()}"

            try:
                phase(lambda: n_poses() >= 40, "poses before the kill")
                if victim == "router":
                    pipe.router_proc.kill()
                    assert pipe.router_proc.wait(15) == -signal.SIGKILL
                    before = n_poses()
                    pipe.router_proc = start_router(pipe.endpoint, cli=True)
                    t_up = time.monotonic()
                else:
                    assert pipe.kill(victim) == -signal.SIGKILL
                    before = n_poses()
                    pipe.start(victim)
                    pipe.wait_alive(session, [victim])
                    t_up = time.monotonic()
                # every service must still be running (check() raises otherwise) and poses resume
                phase(lambda: n_poses() >= before + 1, f"the first pose after the {victim} restart")
                resume_s = time.monotonic() - t_up
                phase(lambda: n_poses() >= before + 40, f"40 poses after the {victim} restart")
                print(f"\n{victim}: first pose {resume_s:.2f} s after it was back; poses {before} -> {n_poses()}")
            finally:
                stop.set()
                thread.join(PHASE_TIMEOUT_S)
            bus.close()
    assert not thread.is_alive()
    assert pipe.exit_codes and all(rc == 0 for rc in pipe.exit_codes.values()), \
        f"exit codes on SIGTERM {pipe.exit_codes}\n{pipe.logs()}"
    assert [n for n, _ in pipe.killed] == ([] if victim == "router" else [victim])
