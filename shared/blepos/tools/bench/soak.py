"""`blepos bench soak`: one sustained load for a long time, watching loss, latency and memory.

The same live system as `blepos bench pipeline` (router + ingest + classifier
+ localizer as real processes, a publisher process playing ``--targets``
phones, a pose subscriber here), at one offered rate for ``--seconds``.
Reported: achieved throughput, scan-to-pose latency p50/p99/max, messages lost
at every stage (scans without pose, obs and los lost between services, queue
overflows, rejections), and the resident memory of every process at the start
of the measured window and at its end. The soak passes when nothing is lost and
no process's memory grew by more than ``--max-growth-pct`` (default 10 %).

The run is ``--settle-s`` (default 10 s) at the full rate, then ``--seconds``
measured. Memory is judged from the end of the settling: the first seconds at
full rate raise every process's working set to its level at that load (bigger
batches and their numpy temporaries, queues at their usual depth, malloc's
arenas), which is not growth; growth after that is. The report shows the
whole series, settling included, so both can be read.

Before and after the run the three handlers also process ``--speed-scans``
scans of the same workload in this process, without Zenoh: on a shared VM
whose speed changes from one minute to the next, those figures tell a slow
machine from a slow pipeline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

TARGET_RATE = 2000.0
TARGET_TARGETS = 1000
MAX_GROWTH_PCT = 10.0


def growth_pct(start: float, end: float) -> float:
    return 100.0 * (end - start) / start if start > 0 else float("nan")


def rebase_memory(res, settle_s: float) -> None:
    """Judge memory from the end of the settling: "start" becomes the RSS sampled ``settle_s`` into
    the run (the sampler reads once a second from the start), the RSS at the start of the run is kept
    as "at_go"."""
    k = int(round(settle_s))
    for m in res.rss_mb.values():
        series = m.get("series") or []
        m["at_go"] = m["start"]
        if 0 < k < len(series):
            m["start"] = series[k]


def verdict(res, max_growth_pct: float) -> tuple[bool, list[str]]:
    """(passed, reasons it did not): the pipeline's sustained test plus flat memory."""
    why = [res.why_not] if res.why_not else []
    for name, m in res.rss_mb.items():
        g = growth_pct(m["start"], m["end"])
        if not g <= max_growth_pct:
            why.append(f"{name} memory grew {g:.1f} % ({m['start']:.1f} -> {m['end']:.1f} MB)")
    return not why, why


def _costs(c: dict) -> str:
    return ", ".join(f"{k} {v:g}" for k, v in c.items())


def format_report(res, args, passed: bool, why: list[str]) -> str:
    lines = [
        f"blepos bench soak: {args.settle_s:g} s settling + {args.seconds:g} s measured at {args.rate:,.0f} "
        f"scans/s offered, {args.targets} targets, {args.spec}, the phones publishing every {args.tick_ms:g} ms; "
        f"load average at start {res.load_1min:.2f}",
        "",
        "| measure | value |",
        "|---|---|",
        f"| scans published (whole run, settling included, as every row below) | {res.scans:,} |",
        f"| throughput achieved | {res.achieved_rate:,.0f} scans/s |",
        f"| poses matched | {res.poses:,} |",
        f"| scans without pose | {res.lost} |",
        f"| obs lost ingest->classifier | {res.obs_lost} |",
        f"| los lost classifier->localizer | {res.los_lost} |",
        f"| queue overflows | {res.overflow} |",
        f"| rejected | {res.rejected} |",
        f"| latency p50 / p99 / max | {res.p50_ms:.1f} / {res.p99_ms:.1f} / {res.max_ms:.1f} ms |",
        f"| drain after last publish | {res.drain_s:.2f} s |",
        f"| CPU per scan, live (us) | {_costs(res.cpu_us_per_scan)} |",
        *(f"| handlers in one process {when} the run (us per scan: machine speed) | {_costs(c)} |"
          for when, c in res.handler_us_per_scan.items()),
        "",
        "| process | RSS at go MB | RSS after settling MB | RSS end MB | max MB | growth after settling |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, m in res.rss_mb.items():
        lines.append(f"| {name} | {m.get('at_go', m['start']):.1f} | {m['start']:.1f} | {m['end']:.1f} | "
                     f"{m['max']:.1f} | {growth_pct(m['start'], m['end']):+.1f} % |")
    every = max(1, int(round((args.settle_s + args.seconds) / 7)))
    lines += ["", f"Resident memory every {every} s from the go (settling included), MB:", ""]
    for name, m in res.rss_mb.items():
        lines.append(f"- {name}: " + " ".join(f"{v:.0f}" for v in m.get("series", [])[::every]))
    lines += ["", ("PASSED" if passed else "FAILED: " + "; ".join(why))]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from blepos.tools.bench.pipeline import add_tick_argument

    p = argparse.ArgumentParser(prog="blepos bench soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="measured run length, s")
    p.add_argument("--settle-s", type=float, default=10.0,
                   help="full-rate seconds before the measured run, whose end is the memory baseline")
    p.add_argument("--rate", type=float, default=TARGET_RATE, help="offered scans/s")
    p.add_argument("--targets", type=int, default=TARGET_TARGETS, help="phones (targets), scanning round robin")
    p.add_argument("--spec", default="PFG-C", help="the localizer's filter spec")
    p.add_argument("--max-growth-pct", type=float, default=MAX_GROWTH_PCT,
                   help="largest allowed growth of any process's resident memory, %%")
    p.add_argument("--max-drain-s", type=float, default=1.0)
    p.add_argument("--drain-timeout-s", type=float, default=10.0)
    p.add_argument("--reorder-s", type=float, default=0.0)
    p.add_argument("--warm-rate", type=float, default=1000.0)
    p.add_argument("--seed", type=int, default=0)
    add_tick_argument(p)
    p.add_argument("--speed-scans", type=int, default=4000,
                   help="scans through the handlers in this process before and after the run, to tell "
                        "the machine's speed at the time (0: skip)")
    p.add_argument("--json", type=Path, help="write the result to this file")
    args = p.parse_args(argv)
    args.stages = False

    from blepos.tools.demo import bundled
    from blepos.wire.site import save_site

    from blepos.tools.bench.handlers import handler_costs
    from blepos.tools.bench.pipeline import bench_site, run_rate

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    log_root = Path(tempfile.mkdtemp(prefix="blepos-bench-soak-"))
    site_path = log_root / "site.json"
    save_site(bench_site(), site_path)
    say(f"[soak] {args.targets} targets at {args.rate:g}/s for {args.seconds:g} s; logs in {log_root}; "
        f"load average {os.getloadavg()[0]:.2f}")
    speed = {}
    if args.speed_scans:
        speed["before"] = handler_costs(args.speed_scans, seed=args.seed)
        say(f"[soak] handlers in process now (us per scan): {speed['before']}")
    measured_s = args.seconds
    args.seconds = args.settle_s + measured_s
    res = run_rate(args.rate, args, site_path, bundled("model"), log_root, say)
    args.seconds = measured_s
    if args.speed_scans:
        speed["after"] = handler_costs(args.speed_scans, seed=args.seed)
    res.handler_us_per_scan = speed
    rebase_memory(res, args.settle_s)
    passed, why = verdict(res, args.max_growth_pct)
    print(format_report(res, args, passed, why))
    if args.json:
        args.json.write_text(json.dumps({"passed": passed, "why_not": why, "args": vars(args) | {"json": str(args.json)},
                                         "result": asdict(res)}, indent=2, default=str) + "\n")
    return 0 if passed else 1
