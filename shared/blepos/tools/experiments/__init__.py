"""Reproducible experiments: `blepos experiment NAME`.

Each experiment is one module with a ``main(argv)``: it builds its data,
runs every method, and writes a report folder (table.md, results.json,
results.csv where useful, and PNG figures when the `plots` extra is
installed).
"""

from __future__ import annotations

from blepos.tools.cli import dispatch, usage

EXPERIMENTS: dict[str, tuple[str, str, str]] = {
    "paper": ("blepos.tools.experiments.paper", "main",
              "the ICRA 2018 experiment on simulated data: Table II, ROC, figures"),
    "kolakowski": ("blepos.tools.experiments.kolakowski", "main",
                   "the Kolakowski 2021 flat: four filters vs multilateration and nearest-anchor"),
    "espresense": ("blepos.tools.experiments.espresense", "main",
                   "ESPresense readings on a simulated two-floor house: rssi@1m, the nodes' distance or raw RSSI"),
    "selfcal": ("blepos.tools.experiments.selfcal", "main",
                "self-calibration on simulated houses and offices whose radio the site file gets wrong"),
    "effort": ("blepos.tools.experiments.effort", "main",
               "calibration effort on a simulated office: none, a walk or a static survey, then the test walks"),
}


def main(argv: list[str]) -> int:
    text = usage(["usage: blepos experiment NAME [options]"], EXPERIMENTS, "experiments",
                 "`blepos experiment NAME --help` explains each experiment.")
    return dispatch("blepos experiment", EXPERIMENTS, argv, text)
