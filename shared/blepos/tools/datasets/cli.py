"""`blepos import NAME ...`: convert a public data set into blepos files. One importer module per NAME."""

from __future__ import annotations

import sys

# name -> (module, function taking argv, one-line help)
IMPORTERS: dict[str, tuple[str, str, str]] = {
    "kolakowski": (
        "blepos.tools.datasets.kolakowski",
        "main",
        "BLE RSS in a furnished flat, 6 gateways, robot tag (Kolakowski 2021, CC BY 4.0): DIR --out OUT",
    ),
    "espresense": (
        "blepos.tools.datasets.espresense",
        "main",
        "an ESPresense-companion config.yaml (floors, rooms, nodes) as a gateway site: CONFIG --out site.json",
    ),
    "espresense-capture": (
        "blepos.tools.datasets.espresense_capture",
        "main",
        "a captured ESPresense MQTT stream (mosquitto_sub -v -F %j) as a recording: CAPTURE --site S --out REC",
    ),
    "theengs-capture": (
        "blepos.tools.datasets.theengs_capture",
        "main",
        "a captured OpenMQTTGateway / Theengs Gateway stream (home/+/BTtoMQTT/+) as a recording: "
        "CAPTURE --site S --out REC",
    ),
}


def main(argv: list[str] | None = None) -> int:
    from blepos.tools.cli import dispatch, usage

    argv = list(sys.argv[1:] if argv is None else argv)
    text = usage(["usage: blepos import NAME INPUT --out OUT [options]"], IMPORTERS, "importers",
                 "`blepos import NAME --help` explains each importer.")
    return dispatch("blepos import", IMPORTERS, argv, text)


if __name__ == "__main__":
    raise SystemExit(main())
