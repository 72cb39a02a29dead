"""`blepos import espresense-capture`: the fixture's messages (tests/data/espresense_capture.jsonl, each
line naming the rejection ingest must give it) written as `mosquitto_sub -v -F %j` lines; the counts
come from the fixture's annotations. The readings must be those the live MQTT path gives the same
messages (the ingest handler fed the MQTT input's samples, one per message, at the capture's times)."""

from __future__ import annotations

import json
from collections import Counter
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from blepos.runtime.messages import Incoming
from blepos.tools.datasets import cli as datasets_cli
from blepos.tools.datasets.espresense import load_config, site_from_config
from blepos.tools.datasets.espresense_capture import parse_tst
from blepos.wire.keys import Keys
from blepos.runtime.offline import ingest_offline
from blepos.wire.recording import read_recording
from blepos.wire.schemas import Observations
from blepos.runtime import espresense
from blepos.runtime.ingest import IngestHandler, IngestSettings
from blepos.wire.site import save_site
from test_espresense import CONFIG, capture, payload_bytes

T0 = datetime(2026, 12, 20, 18, 0, 0, tzinfo=timezone(timedelta(hours=1)))


def _lines():
    """(tst text, unix time, topic, payload bytes, expected reason) per fixture message."""
    t, out = 0.0, []
    for line in capture():
        t += line["dt_s"]
        when = T0 + timedelta(seconds=t)
        out.append((when.strftime("%Y-%m-%dT%H:%M:%S.%f%z"), when.timestamp(), line["topic"], payload_bytes(line),
                    line["expect"]))
    return out


@pytest.fixture
def files(tmp_path):
    site = site_from_config(load_config(CONFIG))
    site_path = tmp_path / "site.json"
    save_site(site, site_path)
    cap = tmp_path / "capture.jsonp"
    with open(cap, "w") as fh:
        for k, (tst, _, topic, payload, _) in enumerate(_lines()):
            # %j quotes the payload as a string; %J (every third line here) gives it decoded when it is JSON
            try:
                decoded = json.loads(payload) if k % 3 == 0 else None
            except ValueError:
                decoded = None
            body = decoded if decoded is not None else payload.decode()
            fh.write(json.dumps({"tst": tst, "topic": topic, "qos": 0, "retain": 0, "payloadlen": len(payload),
                                 "payload": body}) + "\n")
        fh.write("this is not json\n")
        fh.write(json.dumps({"topic": "espresense/devices/a/kitchen", "payload": "{}"}) + "\n")
        fh.write(json.dumps({"tst": T0.isoformat(), "topic": "espresense/rooms/kitchen/status", "payload": "online"})
                 + "\n")
    return site, site_path, cap


def test_tst_times_with_offsets():
    assert parse_tst("2026-12-20T18:00:00.500000+0100") == pytest.approx(
        datetime(2026, 12, 20, 17, 0, 0, 500000, tzinfo=timezone.utc).timestamp())
    assert parse_tst("2026-12-20T17:00:00Z") == datetime(2026, 12, 20, 17, tzinfo=timezone.utc).timestamp()
    with pytest.raises(ValueError):
        parse_tst("2026-12-20T17:00:00")  # no offset: ambiguous


def test_capture_becomes_a_recording_and_counts_every_bad_line(files, tmp_path, capsys):
    site, site_path, cap = files
    out = tmp_path / "rec.jsonl.gz"
    assert datasets_cli.main(["espresense-capture", str(cap), "--site", str(site_path), "--out", str(out),
                              "--truth", "2.0,3.0"]) == 0
    text = capsys.readouterr().out
    want = Counter(e for *_, e in _lines())
    rec = read_recording(out)
    assert len(rec.scans) == want["ok"] == 240
    for reason in ("malformed", "schema", "out_of_range", "unknown_anchor"):
        extra = {"malformed": 1, "schema": 1}.get(reason, 0)  # the two broken lines added to the capture
        assert f"{reason} {want[reason] + extra}" in text, text
    assert "other_topic 1" in text
    ok = [(t, topic, p) for _, t, topic, p, e in _lines() if e == "ok"]
    assert [s.t_s for s in rec.scans] == pytest.approx(sorted(t for t, _, _ in ok))
    assert set(rec.truth) == {r.id for s in rec.scans for r in s.readings}
    assert np.allclose(rec.truth_at("watch:darrell", rec.scans[0].t_s + 0.05), [2.0, 3.0])


@pytest.mark.parametrize("reference", espresense.REFERENCES)
def test_live_mqtt_path_and_capture_give_the_same_readings(files, tmp_path, reference):
    site, site_path, cap = files
    out = tmp_path / "rec.jsonl.gz"
    assert datasets_cli.main(["espresense-capture", str(cap), "--site", str(site_path), "--out", str(out),
                              "--reference", reference]) == 0
    keys = Keys(site.site_id)
    offline, _ = ingest_offline(read_recording(out), site, keys)
    live = IngestHandler(site, keys, IngestSettings(max_future_s=None, espresense_reference=reference))
    outs = []
    for _, t, topic, payload, _ in _lines():  # what the MQTT input hands ingest, at the capture's times
        outs += live.handle([Incoming(topic, payload, espresense.ENCODING, t)], t)
    outs += live.tick(float("inf"))
    mqtt = [o.message for o in outs if isinstance(o.message, Observations)]

    def readings(obs):
        return sorted((o.target_id, round(o.t_s, 6), a, r) for o in obs for a, r in zip(o.anchor_ids, o.rssi_dbm))

    assert readings(mqtt) == readings(offline) and len(mqtt) > 0
