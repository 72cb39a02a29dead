"""Benchmarks: `blepos bench NAME`. Speed is measured here, never asserted in tests."""

from __future__ import annotations

import importlib
import sys

BENCHES = {
    "core": ("blepos.tools.bench.core", "GPC training vs GPy/scikit-learn, surface lookup vs kd-tree, PF throughput"),
    "pipeline": ("blepos.tools.bench.pipeline", "router + 3 services + publisher: max sustained zero-loss scan rate, "
                 "scan-to-pose latency"),
    "gpc-sparse": ("blepos.tools.bench.gpc_sparse", "sparse FITC-EP vs dense EP classifier on 1,000 and 30,000 "
                   "points: time and AUC"),
    "fuzz": ("blepos.tools.bench.fuzz", "random and mutated input against the real ingest process: nothing valid lost, "
             "every rejection counted"),
    "handlers": ("blepos.tools.bench.handlers", "each service's handler alone, us per scan, on the soak's workload; "
                 "--against DIR compares another checkout, interleaved"),
    "soak": ("blepos.tools.bench.soak", "one rate for a long time (default 2,000 scans/s, 1,000 targets, 60 s): "
             "loss, latency, memory growth"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: blepos bench NAME [options]\n\nbenchmarks:")
        for name, (_, doc) in BENCHES.items():
            print(f"  {name:10s} {doc}")
        return 0
    if argv[0] not in BENCHES:
        print(f"blepos bench: unknown benchmark {argv[0]!r}; choose from {', '.join(BENCHES)}", file=sys.stderr)
        return 2
    return int(importlib.import_module(BENCHES[argv[0]][0]).main(argv[1:]) or 0)
