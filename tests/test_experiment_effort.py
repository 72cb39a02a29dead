"""`blepos experiment effort` runs the user's commands on the recordings it writes (a small run)."""

from __future__ import annotations

import json

import numpy as np

from blepos.engine.model import Model
from blepos.tools.experiments import effort
from blepos.wire.recording import read_recording


def test_a_small_effort_run_writes_the_recordings_trains_and_evaluates_them(tmp_path):
    out = tmp_path / "effort"
    assert effort.main(["--out", str(out), "--walk-min", "1.5", "--spacing-m", "12", "--hold-s", "5",
                        "--test-walks", "1", "--test-min", "1", "--seeds", "1", "--conditions", "1", "--workers", "1",
                        "--specs", "PFL+per-anchor+tuned,PFL+wall-loss+walls+tuned"]) == 0
    res = json.loads((out / "results.json").read_text())["results"]
    assert len(res) == 1
    rows, c = res[0]["rows"], out / "condition1"
    assert set(rows) == {"none", "walk", "survey"}
    # the survey is marked only while standing: hold_s poses a point, none on the walks between
    survey = read_recording(c / "survey.jsonl.gz")
    (truth,) = survey.truth.values()
    assert len(truth.t_s) == 5 * res[0]["survey_points"]
    assert len(survey.scans) == rows["survey"]["scans"] > len(truth.t_s)
    for label in ("walk", "survey"):
        model = Model.load(c / f"model_{label}.npz")
        assert rows[label]["spec"] == model.spec  # eval ran the model train wrote
        assert rows[label]["train_said"].startswith("calibration ")
    ev = json.loads((c / "eval_none_1.json").read_text())
    (spec, s), = ev["specs"].items()
    assert rows["none"]["spec"] == spec and rows["none"]["rmse_m"] == round(s["rmse_m_mean"], 3)
    assert all(np.isfinite(r["rmse_m"]) and 0 <= r["coverage_2sigma"] <= 1 for r in rows.values())
    table = (out / "table.md").read_text()
    assert f"{rows['survey']['rmse_m']:.2f}" in table and "static survey of" in table
