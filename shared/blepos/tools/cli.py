"""The `blepos` command: one entry point, a sub-command per tool or service.

Each sub-command lives in its own module and is imported only when used, so
`blepos --help` stays fast and a service never loads plotting code.
"""

from __future__ import annotations

import importlib
import sys


# name -> (module, function taking argv, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("blepos.tools.demo", "main", "the whole system on a bundled real recording: `blepos demo [--speed 10]` (0: as fast as possible)"),
    "router": ("blepos.services.router.__main__", "main", "service: an embedded Zenoh router for local use (tcp/127.0.0.1:7447)"),
    "ingest": ("blepos.services.ingest.__main__", "main", "service: scans in, per-target obs out (validate, de-duplicate, re-order, median, range)"),
    "classifier": ("blepos.services.classifier.__main__", "main", "service: obs in, los out (per-reading LOS curves from the GP model)"),
    "localizer": ("blepos.services.localizer.__main__", "main", "service: los/obs in, poses out (one particle filter per target)"),
    "homeassistant": ("blepos.services.homeassistant.__main__", "main",
                      "service: each target's room and x/y/z to Home Assistant over MQTT, with discovery"),
    "dashboard": ("blepos.services.dashboard.__main__", "main", "service: live map in the browser, http://127.0.0.1:8080/"),
    "train": ("blepos.tools.train", "main", "learn a site's filter and classifier, spec by cross-validation: `blepos train --data F --site S --out M`"),
    "eval": ("blepos.tools.eval", "main", "score a recording offline against the baselines: `blepos eval REC [--model M] [--seeds 5]`"),
    "replay": ("blepos.tools.replay", "replay_main", "publish a recording's scans: `blepos replay REC [--speed X] [--loop]`"),
    "tail": ("blepos.tools.replay", "tail_main", "print live messages: `blepos tail pose|obs|los|scan|truth|calib|errors|model|selfcal|alive`"),
    "record": ("blepos.tools.record", "record_main", "the live bus into a recording: `blepos record --site S --out REC`"),
    "mark": ("blepos.tools.record", "mark_main", "publish where a target is now: `blepos mark X,Y --target T --site S`"),
    "sim": ("blepos.tools.sim.scenario", "main", "simulate the ICRA 2018 office set-up: `blepos sim --out DIR [--seed S]`"),
    "import": ("blepos.tools.datasets.cli", "main", "convert a data set, a config or a captured MQTT stream: "
               "`blepos import kolakowski|espresense|espresense-capture|theengs-capture ...`"),
    "experiment": ("blepos.tools.experiments", "main", "reproduce a study: `blepos experiment paper|kolakowski|espresense|selfcal|effort [--out DIR]`"),
    "credentials": ("blepos.runtime.security", "main", "access control: a password per role, the router's ACL config: "
                    "`blepos credentials --out DIR`"),
    "bench": ("blepos.tools.bench", "main", "benchmarks: `blepos bench core` (and more, see --help)"),
}


def usage(head: list[str], table: dict[str, tuple[str, str, str]], title: str, more: str) -> str:
    width = max(len(n) for n in table)
    return "\n".join(head + ["", f"{title}:"] + [f"  {n.ljust(width)}  {h}" for n, (_, _, h) in table.items()]
                     + ["", more])


def dispatch(prog: str, table: dict[str, tuple[str, str, str]], argv: list[str], text: str) -> int:
    """Run ``table[argv[0]]`` (module, function, help) lazily with the remaining arguments."""
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(text)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in table:
        print(f"{prog}: unknown command {name!r}\n\n{text}", file=sys.stderr)
        return 2
    module, func, _ = table[name]
    return int(getattr(importlib.import_module(module), func)(rest) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-V", "--version"):
        from blepos import __version__

        print(f"blepos {__version__}")
        return 0
    text = usage(
        ["usage: blepos COMMAND [options]", "",
         "BLE indoor positioning with a Gaussian-process LOS/NLOS classifier and particle",
         "filters (Ghaffari Jadidi, Patel, Valls Miro, ICRA 2018), over Eclipse Zenoh."],
        COMMANDS, "commands", "`blepos COMMAND --help` explains each command.")
    return dispatch("blepos", COMMANDS, argv, text)


if __name__ == "__main__":
    raise SystemExit(main())
