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


def experiment_parser(name: str, doc: str, contents: str):
    """The argument parser of `blepos experiment NAME`: its description the first paragraph of ``doc``,
    with ``--out`` (default reports/NAME), the report folder holding ``contents``."""
    import argparse

    from blepos.runtime.helpfmt import DefaultsHelpFormatter

    ap = argparse.ArgumentParser(prog=f"blepos experiment {name}", description=doc.split("\n\n")[0],
                                 formatter_class=DefaultsHelpFormatter)
    ap.add_argument("--out", default=f"reports/{name}", help=f"report folder ({contents})")
    return ap


def main(argv: list[str]) -> int:
    text = usage(["usage: blepos experiment NAME [options]"], EXPERIMENTS, "experiments",
                 "`blepos experiment NAME --help` explains each experiment.")
    return dispatch("blepos experiment", EXPERIMENTS, argv, text)
