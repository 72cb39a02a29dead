"""blepos mark --hold-s: a static survey point is marked again every second until the hold ends (a real
router and the real command)."""

from __future__ import annotations

import threading

import zenoh
from zenoh_helpers import client_config, messages, router, service_output, start_cli, wait_for  # noqa: F401

from blepos.wire.keys import Keys
from blepos.wire.schemas import TruthPosition


def test_a_survey_point_is_held_with_a_mark_every_second(router):  # noqa: F811 - fixture
    keys = Keys("lab")
    got, lock = [], threading.Lock()

    def keep(sample):
        with lock:
            got.extend(messages(TruthPosition, str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding)))

    with zenoh.open(client_config(router)) as session:
        sub = session.declare_subscriber(keys.truth("phone"), keep)
        proc = start_cli(["mark", "2.5,4", "--target", "phone", "--site-id", "lab", "--hold-s", "3",
                          "--connect", router], name="mark")
        assert proc.wait(60) == 0, service_output(proc)
        assert wait_for(lambda: len(got) >= 4, 10.0), (got, service_output(proc))
        sub.undeclare()
    with lock:
        t = sorted(m.t_s for m in got)
        assert {(m.x_m, m.y_m) for m in got} == {(2.5, 4.0)}
    # the first mark, one a second, the last at the hold's end: the truth spans the 3 s
    assert 4 <= len(t) <= 5 and abs((t[-1] - t[0]) - 3.0) < 1e-6, t
    assert "held 3 s at here" in service_output(proc)
